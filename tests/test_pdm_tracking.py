"""Interpolation, the LQR tracker and the bicycle model (issue 5, acceptance 2)."""

import numpy as np
import pytest

from vega_hf.eval.testing import accelerating_plan, constant_speed_plan
from vega_hf.eval.tracking import (
    HEADING,
    VX,
    LQRConfig,
    fit_velocity_curvature_profiles,
    interpolate_plan,
    simulate,
    simulate_plans,
)
from vega_hf.sim.geometry import EgoState

WHEELBASE = 3.089


def arc_plan(speed, yaw_rate):
    t = np.arange(1, 9) * 0.5
    r = speed / yaw_rate
    return np.stack([r * np.sin(yaw_rate * t), r * (1 - np.cos(yaw_rate * t)), yaw_rate * t], -1)


def max_position_error(plan, ego):
    states = simulate_plans(plan, ego)[0]
    return float(np.abs(states[5::5, :2] - plan[:, :2]).max())  # states at t = 0.5 ... 4.0 s


def test_interpolation_hits_the_knots_and_holds_the_last_pose():
    plan = arc_plan(8.0, 0.2)
    ref = interpolate_plan(plan)
    assert ref.shape == (1, 41, 3)
    np.testing.assert_allclose(ref[0, 0], 0.0)
    np.testing.assert_allclose(ref[0, 5::5], plan, atol=1e-12)
    np.testing.assert_allclose(ref[0, 13], 0.4 * plan[1] + 0.6 * plan[2], atol=1e-12)  # t = 1.3 s
    short = interpolate_plan(plan[:4])  # 2 s of poses: held from t = 2 s on
    np.testing.assert_allclose(short[0, 20:], np.repeat(plan[3:4], 21, axis=0), atol=1e-12)


def test_interpolation_takes_the_short_way_across_pi():
    plan = np.zeros((8, 3))
    plan[:, 2] = np.where(np.arange(8) % 2 == 0, 3.1, -3.1)  # +-3.1 rad: 0.083 rad apart across pi
    ref = interpolate_plan(plan)[0]
    jumps = np.abs(np.angle(np.exp(1j * np.diff(ref[5:, 2]))))
    assert jumps.max() < 0.02


def test_velocity_fit_recovers_constant_acceleration():
    # The textbook fit (a true jerk penalty) recovers a constant acceleration; the devkit's default fit
    # penalises the acceleration itself (tests/test_pdm_parity.py).
    t = np.arange(41) * 0.1
    poses = np.stack([5.0 * t + 0.5 * 1.5 * t ** 2, 0 * t, 0 * t], -1)[None]
    v, a, k, _ = fit_velocity_curvature_profiles(poses, 0.1, LQRConfig(jerk_regularizer="difference"))
    assert v.shape == (1, 40) and a.shape == (1, 39) and k.shape == (1, 40)
    np.testing.assert_allclose(a[0, 2:-2], 1.5, atol=0.05)
    np.testing.assert_allclose(v[0, 1:-1], 5.0 + 1.5 * (t[1:-2] + 0.05), atol=0.05)
    np.testing.assert_allclose(k, 0.0, atol=1e-9)


@pytest.mark.parametrize("speed,yaw_rate", [(5.0, 0.3), (10.0, 0.1), (15.0, -0.05)])
def test_tracker_follows_feasible_arcs_closely(speed, yaw_rate):
    ego = EgoState(velocity=(speed, 0.0), steering_angle=float(np.arctan(yaw_rate * WHEELBASE / speed)))
    assert max_position_error(arc_plan(speed, yaw_rate), ego) < 0.3


@pytest.mark.parametrize("v0,accel,bound", [(10.0, -1.5, 0.8), (5.0, 1.0, 0.55), (12.0, 0.0, 1e-9)])
def test_tracker_follows_feasible_speed_profiles(v0, accel, bound):
    # The devkit's longitudinal LQR aims at the reference speed 1 s ahead with gain 10 / 11, so it lags a
    # constant acceleration by ~0.1 * |a| m/s; over 4 s that is ~0.5-0.7 m (the devkit tracks the same way).
    err = max_position_error(accelerating_plan(v0, accel), EgoState(velocity=(v0, 0.0), acceleration=(accel, 0.0)))
    assert err < bound


def test_standstill_stays_put_and_stopping_controller_holds():
    states = simulate_plans(np.zeros((8, 3)), EgoState())[0]
    np.testing.assert_allclose(states[:, :3], 0.0, atol=1e-12)
    assert np.abs(states[:, VX]).max() < 1e-12


def test_steering_is_clipped_and_heading_wrapped():
    # A plan that asks for a U-turn on the spot saturates steering at pi / 3.
    plan = np.zeros((8, 3))
    plan[:, 0] = np.linspace(0.5, 2.0, 8)
    plan[:, 1] = np.linspace(1.0, 8.0, 8)
    plan[:, 2] = np.pi * 0.999
    states = simulate_plans(plan, EgoState(velocity=(3.0, 0.0)))[0]
    assert np.abs(states[:, 7]).max() <= np.pi / 3 + 1e-12
    assert (np.abs(states[:, HEADING]) <= np.pi).all()


def test_batched_simulation_equals_one_by_one():
    plans = np.stack([arc_plan(8.0, 0.15), accelerating_plan(8.0, -2.0), constant_speed_plan(8.0)])
    batch = simulate_plans(plans, EgoState(velocity=(8.0, 0.0)))
    for i, plan in enumerate(plans):
        np.testing.assert_allclose(batch[i], simulate_plans(plan, EgoState(velocity=(8.0, 0.0)))[0], atol=1e-10)


def test_simulate_starts_from_the_given_state():
    ref = interpolate_plan(constant_speed_plan(5.0))
    start = np.zeros(11)
    start[VX] = 5.0
    states = simulate(ref, start)
    np.testing.assert_array_equal(states[0, 0], start)
