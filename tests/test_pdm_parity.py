"""The devkit behaviours of issue 17, fixes 1-4, against hand-computed numbers (fast, no devkit needed).

Each test names the fix it guards; reintroducing that fix's old behaviour makes it fail.
"""

import dataclasses

import numpy as np
import pytest

from vega_hf.eval.pdm import PDMConfig, _ep_v1, _ep_v2, score_plans
from vega_hf.eval.testing import (
    accelerating_plan,
    constant_speed_plan,
    object_track,
    straight_road,
)
from vega_hf.eval.tracking import (
    LQRConfig,
    fit_velocity_curvature_profiles,
    jerk_regularizer_matrix,
)


# -- 1. LQR velocity fit -------------------------------------------------------------------------------------
def test_default_regulariser_is_the_devkits_overwritten_band():
    # m = 5 displacements, unknowns (v0, a0 .. a3). The devkit writes +1 at (i, i + 1) of its (3, 4) band, then
    # -1 at (i, i) over columns 0..2, which erases the +1 of rows 0 and 1; then a zero column is prepended.
    devkit = np.array([[0, -1, 0, 0, 0], [0, 0, -1, 0, 0], [0, 0, 0, -1, 1]], dtype=float)
    textbook = np.array([[0, -1, 1, 0, 0], [0, 0, -1, 1, 0], [0, 0, 0, -1, 1]], dtype=float)
    np.testing.assert_array_equal(jerk_regularizer_matrix(5, LQRConfig().jerk_regularizer), devkit)
    np.testing.assert_array_equal(jerk_regularizer_matrix(5, "difference"), textbook)


def _explicit_velocity_fit(poses, dt, penalty, reg):
    """The regularised least squares written out row by row: min |A x - y|^2 + penalty |R x|^2."""
    m = len(poses) - 1
    a_rows, y = [], []
    for k in range(m):
        c, s = np.cos(poses[k, 2]), np.sin(poses[k, 2])
        coef = np.array([dt] + [dt * dt if j < k else 0.0 for j in range(m - 1)])
        a_rows += [c * coef, s * coef]
        y += [poses[k + 1, 0] - poses[k, 0], poses[k + 1, 1] - poses[k, 1]]
    stacked = np.vstack([np.array(a_rows), np.sqrt(penalty) * reg])
    rhs = np.concatenate([y, np.zeros(len(reg))])
    return np.linalg.lstsq(stacked, rhs, rcond=None)[0]


def test_velocity_fit_is_the_devkit_minimiser():
    rng = np.random.default_rng(4)
    t = np.arange(12) * 0.1
    poses = np.stack([6 * t + 0.8 * t ** 2, 0.3 * t ** 2, 0.1 * t], -1) + rng.normal(0, 0.01, (12, 3))
    m = len(poses) - 1
    v, a, _, _ = fit_velocity_curvature_profiles(poses[None], 0.1)  # default config
    expected = _explicit_velocity_fit(poses, 0.1, 1e-4, jerk_regularizer_matrix(m, "devkit"))
    np.testing.assert_allclose(v[0, 0], expected[0], atol=1e-9)
    np.testing.assert_allclose(a[0], expected[1:], atol=1e-7)
    textbook = _explicit_velocity_fit(poses, 0.1, 1e-4, jerk_regularizer_matrix(m, "difference"))
    assert np.abs(textbook[1:] - expected[1:]).max() > 1e-2  # the two fits really differ


def test_devkit_fit_pulls_early_accelerations_towards_zero():
    t = np.arange(41) * 0.1
    poses = np.stack([5.0 * t + 0.75 * t ** 2, 0 * t, 0 * t], -1)[None]  # a = 1.5 m/s^2
    _, a, _, _ = fit_velocity_curvature_profiles(poses, 0.1)
    assert a[0, 0] < 1.0 and abs(a[0, 20] - 1.5) < 1e-3  # penalised size at the start, exact in the middle


# -- 2. v2 ego progress ------------------------------------------------------------------------------------
def test_v2_progress_rule_hand_numbers():
    progress = np.array([30.0, 50.0, 3.0, 20.0])
    multiplier = np.array([0.0, 1.0, 0.0, 0.5])
    # v2: raw / max(masked plan, masked reference = 40), clipped to [0, 1]; never zeroed.
    np.testing.assert_allclose(_ep_v2(progress, multiplier, 40.0, 5.0), [0.75, 1.0, 0.075, 0.5])
    # v1.1: masked / max(masked, 40); 0 where the multiplier is 0.
    np.testing.assert_allclose(_ep_v1(progress, multiplier, 40.0, 5.0), [0.0, 1.0, 0.0, 0.25])
    # Below the 5 m threshold: 1 in v2 whatever the multiplier; v1.1 zeroes failed plans.
    np.testing.assert_allclose(_ep_v2(np.array([3.0]), np.array([0.0]), 4.0, 5.0), [1.0])
    np.testing.assert_allclose(_ep_v1(np.array([3.0]), np.array([0.0]), 4.0, 5.0), [0.0])


def test_v2_progress_of_an_off_road_plan_is_not_zeroed():
    off_road = _off_road(10.0)
    res = score_plans(off_road, straight_road(speed=10.0))
    assert res.dac[0] == 0.0 and res.ep[0] == 0.0
    assert res.ep_v2[0] == pytest.approx(min(1.0, res.progress[0] / res.reference_progress), rel=1e-12)
    assert res.ep_v2[0] > 0.9
    old = score_plans(off_road, straight_road(speed=10.0), config=PDMConfig(ep_v2_rule="v1"))
    assert old.ep_v2[0] == 0.0


# -- 3. human filter ---------------------------------------------------------------------------------------
def _off_road(speed):
    t = np.arange(1, 9) * 0.5
    return np.stack([speed * t, -6.0 * np.minimum(t / 2.0, 1.0), np.zeros(8)], -1)


def test_human_filter_waives_what_the_human_fails_but_not_progress():
    scene = straight_road(speed=10.0)  # the reference drives 40 m on the road
    slow = _off_road(8.0)  # leaves the road (DAC 0) at 8 m/s
    human = _off_road(10.0)  # the logged human left the road too: its DAC (a multiplier) is 0
    res = score_plans(slow, scene, human_plan=human)
    assert res.dac[0] == 0.0 and res.dac_v2[0] == 1.0  # waived in v2 only
    expected_ep = res.progress[0] / res.reference_progress  # v2: raw / max(0, reference's 40 m)
    assert res.ep_v2[0] == pytest.approx(expected_ep, rel=1e-12) and res.ep_v2[0] < 0.9  # not waived
    weighted = 5 * expected_ep + 5 * res.ttc_v2[0] + 2 * res.lk[0] + 2 * res.hc[0]
    assert res.epdms[0] == pytest.approx(res.nc_v2[0] * res.ddc[0] * res.tlc[0] * weighted / 14)
    legacy = score_plans(slow, scene, human_plan=human, config=PDMConfig(human_filter="legacy"))
    assert legacy.ep_v2[0] == 1.0


def test_red_light_run_by_everyone_is_waived():
    red = straight_road(intersection_at=25.0, red_light=True)
    plan = constant_speed_plan(10.0)
    res = score_plans(plan, red, human_plan=plan)
    # The reference runs it too, so every masked progress is 0 < 5 m and EP is 1 without any waiver.
    assert res.tlc[0] == 1.0 and res.ep_v2[0] == 1.0 and res.epdms[0] == pytest.approx(1.0)


def test_human_filter_never_waives_history_comfort():
    scene = straight_road()
    brake = accelerating_plan(10.0, -9.0)  # fails HC; the human braked as hard
    res = score_plans(brake, scene, human_plan=brake)
    assert res.hc[0] == 0.0  # the devkit scores the human without its history: its HC is always 1
    assert score_plans(brake, scene, human_plan=brake, config=PDMConfig(human_filter="legacy")).hc[0] == 1.0


def test_human_filter_waives_v2_nc_and_dac_only():
    scene = straight_road(objects=[object_track("car", "vehicle", 22.0, 0.0)])
    plan = constant_speed_plan(10.0)  # hits the stopped car; so does the human
    res = score_plans(plan, scene, human_plan=plan)
    assert res.nc[0] == 0.0 and res.pdms[0] == 0.0  # v1.1 has no filter
    assert res.nc_v2[0] == 1.0 and res.epdms[0] > 0.0


# -- 4. tracks overlapping the ego at t0 -------------------------------------------------------------------
def test_v2_drops_tracks_overlapping_the_ego_at_t0():
    # A stopped car whose box (x in [0.75, 5.25]) overlaps the ego box (x in [-1.127, 4.049]) at t0.
    scene = straight_road(objects=[object_track("stuck", "vehicle", 3.0, 0.0)])
    res = score_plans(constant_speed_plan(10.0), scene)
    assert res.nc[0] == 0.0 and res.ttc[0] == 0.0  # v1.1: an at-fault hit of a stopped track at t = 0
    assert res.nc_v2[0] == 1.0 and res.ttc_v2[0] == 1.0  # v2's log replay removed the track
    assert res.epdms[0] == pytest.approx(1.0)
    kept = score_plans(constant_speed_plan(10.0), scene, config=PDMConfig(v2_drop_t0_overlaps=False))
    assert kept.nc_v2[0] == 0.0 and kept.ttc_v2[0] == 0.0


def test_a_track_clear_of_the_ego_at_t0_is_kept_in_v2():
    scene = straight_road(objects=[object_track("ahead", "vehicle", 6.0, 0.0)])  # rear at 3.75 < 4.049: overlap
    clear = straight_road(objects=[object_track("ahead", "vehicle", 6.4, 0.0)])  # rear at 4.15: clear
    plan = constant_speed_plan(10.0)
    assert score_plans(plan, scene).nc_v2[0] == 1.0
    assert score_plans(plan, clear).nc_v2[0] == 0.0


def test_bad_human_plan_and_previous_states_are_named():
    scene = straight_road()
    with pytest.raises(ValueError, match="human_plan"):
        score_plans(constant_speed_plan(10.0), scene, human_plan=np.zeros((6, 3)))
    with pytest.raises(ValueError, match="previous_states"):
        score_plans(constant_speed_plan(10.0), scene, previous_states=np.zeros((40, 11)))


def test_config_rejects_unknown_rules():
    for kwargs in ({"ep_v2_rule": "x"}, {"human_filter": "x"}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            PDMConfig(**kwargs)
    with pytest.raises(ValueError, match="jerk_regularizer"):
        LQRConfig(jerk_regularizer="x")
    assert dataclasses.replace(PDMConfig(), ep_v2_rule="v1").ep_v2_rule == "v1"
