"""PDM score on hand-built scenes with known answers (issue 5, acceptance 1) and its aggregation rules."""

import numpy as np
import pytest

from vega_hf.eval.pdm import METRIC_COLUMNS, PDMConfig, best_of_n, score_plans
from vega_hf.eval.scene import prepare_scene
from vega_hf.eval.testing import (
    accelerating_plan,
    constant_speed_plan,
    object_track,
    straight_road,
)
from vega_hf.eval.tracking import simulate_plans
from vega_hf.sim.geometry import EgoState, SceneGeometry

MULTIPLIERS = ("nc", "dac", "ddc", "tlc")


def lateral_shift_plan(speed, offset, shift_time=1.0):
    """Straight plan that moves sideways by ``offset`` m with a smooth (cosine) profile over ``shift_time``."""
    t = np.arange(1, 9) * 0.5
    frac = np.where(t < shift_time, 0.5 - 0.5 * np.cos(np.pi * t / shift_time), 1.0)
    y = offset * frac
    x = speed * t
    heading = np.arctan2(np.gradient(y, x), 1.0)
    return np.stack([x, y, heading], -1)


def test_straight_lane_centred_plan_scores_one_everywhere():
    res = score_plans(constant_speed_plan(10.0), straight_road(speed=10.0))
    row = res.row(0)
    for name in METRIC_COLUMNS:
        if name == "ec":
            assert np.isnan(row[name])  # no previous frame in a single scene
        else:
            assert row[name] == 1.0, name
    assert row["progress"] == pytest.approx(40.0, abs=0.2)


def test_leaving_the_road_gives_dac_zero():
    plan = lateral_shift_plan(10.0, -6.0, shift_time=2.0)  # off the right edge (y < -1.75)
    res = score_plans(plan, straight_road())
    assert res.dac[0] == 0.0
    assert res.pdms[0] == 0.0 and res.epdms[0] == 0.0
    assert res.nc[0] == 1.0


def test_driving_into_a_stopped_car_gives_nc_zero():
    scene = straight_road(objects=[object_track("car", "vehicle", 22.0, 0.0)])
    res = score_plans(constant_speed_plan(10.0), scene)
    assert res.nc[0] == 0.0 and res.pdms[0] == 0.0
    # A plan that stops in time scores NC 1.
    stop = accelerating_plan(10.0, -4.0)  # 12.5 m to stop; the car's rear is at 19.75 m
    assert score_plans(stop, scene).nc[0] == 1.0


def test_being_rear_ended_while_stopped_is_not_at_fault():
    standing = np.zeros((8, 3))
    follower = object_track("follower", "vehicle", -12.0, 0.0, speed=8.0)  # drives into the ego's rear
    scene = straight_road(speed=0.0, objects=[follower], reference_plan=standing)
    res = score_plans(standing, scene)
    assert res.nc[0] == 1.0
    # Same contact with the ego moving forward into a stopped car ahead is at fault (control).
    ahead = straight_road(speed=0.0, objects=[object_track("car", "vehicle", 9.0, 0.0)],
                          reference_plan=standing)
    assert score_plans(accelerating_plan(0.0, 2.0), ahead).nc[0] == 0.0


def test_hitting_a_cone_gives_nc_half():
    cone = object_track("cone", "traffic_cone", 20.0, 0.0, size=(0.5, 0.5, 0.8))
    res = score_plans(constant_speed_plan(10.0), straight_road(objects=[cone]))
    assert res.nc[0] == 0.5
    # PDMS = 0.5 x (5 EP + 5 TTC + 2 C) / 12 with EP 1 (the reference hits it too), TTC 0, C 1.
    assert res.ttc[0] == 0.0 and res.ep[0] == 1.0 and res.c[0] == 1.0
    assert res.pdms[0] == pytest.approx(0.5 * 7 / 12)


def test_crossing_a_red_on_route_connector_gives_tlc_zero():
    red = straight_road(intersection_at=25.0, red_light=True)
    res = score_plans(constant_speed_plan(10.0), red)
    assert res.tlc[0] == 0.0 and res.epdms[0] == 0.0
    assert res.pdms[0] == 1.0  # v1 has no traffic-light metric
    green = straight_road(intersection_at=25.0, red_light=False)
    assert score_plans(constant_speed_plan(10.0), green).tlc[0] == 1.0
    # Stopping before the connector complies.
    assert score_plans(accelerating_plan(10.0, -4.0), red).tlc[0] == 1.0


def test_oncoming_lane_driving_gives_ddc_zero():
    # The map shifted so that the ego drives in the middle of the oncoming lane (y = 7 of the usual layout).
    res = score_plans(constant_speed_plan(10.0), straight_road(speed=10.0, y_shift=-7.0))
    assert res.ddc[0] == 0.0 and res.dac[0] == 1.0 and res.epdms[0] == 0.0
    assert res.pdms[0] > 0.0  # DDC is not a v1 multiplier


@pytest.mark.parametrize("speed,expected", [(1.5, 1.0), (5.3, 0.5), (5.6, 0.0)])
def test_ddc_thresholds_and_window(speed, expected):
    # The devkit's 1 s window sums 11 displacements (steps t-10 .. t): 5.6 m/s -> 6.16 m -> 0 (not 0.5).
    res = score_plans(constant_speed_plan(speed), straight_road(speed=speed, y_shift=-7.0))
    assert res.ddc[0] == expected


def test_lane_change_inside_the_route_roadblock_is_not_oncoming():
    res = score_plans(lateral_shift_plan(10.0, 3.5, shift_time=3.0), straight_road())
    assert res.ddc[0] == 1.0 and res.dac[0] == 1.0


def test_harsh_braking_gives_comfort_zero():
    res = score_plans(accelerating_plan(10.0, -9.0), straight_road())
    assert res.c[0] == 0.0 and res.hc[0] == 0.0
    gentle = score_plans(accelerating_plan(10.0, -1.5), straight_road())
    assert gentle.c[0] == 1.0 and gentle.hc[0] == 1.0


def test_standing_still_on_a_free_route_gives_low_ep():
    scene = straight_road(speed=0.0, reference_plan=accelerating_plan(0.0, 2.0))  # reference: 16 m
    res = score_plans(np.zeros((8, 3)), scene)
    assert res.ep[0] < 0.05 and res.ep_v2[0] < 0.05
    assert res.nc[0] == 1.0 and res.dac[0] == 1.0
    assert res.pdms[0] == pytest.approx((5 * res.ep[0] + 5 + 2) / 12)


def test_one_metre_off_the_centerline_for_three_seconds_gives_lk_zero():
    res = score_plans(lateral_shift_plan(10.0, 1.0, shift_time=1.0), straight_road())
    assert res.lk[0] == 0.0
    near = score_plans(lateral_shift_plan(10.0, 0.3, shift_time=1.0), straight_road())
    assert near.lk[0] == 1.0


def test_batch_equals_one_plan_at_a_time():
    scene = straight_road(objects=[object_track("car", "vehicle", 30.0, 3.5, speed=4.0),
                                   object_track("cone", "traffic_cone", 45.0, -1.0, size=(0.5, 0.5, 0.8))])
    rng = np.random.default_rng(0)
    plans = np.stack([constant_speed_plan(v) for v in (4.0, 8.0, 10.0, 12.0)]
                     + [lateral_shift_plan(10.0, o) for o in (-3.0, 2.0, 4.0)])
    plans = plans + rng.normal(0, 0.05, plans.shape) * np.array([1, 1, 0.1])
    batch = score_plans(plans, scene)
    for i, plan in enumerate(plans):
        single = score_plans(plan, scene)
        for name in METRIC_COLUMNS + ("progress",):
            np.testing.assert_allclose(getattr(batch, name)[i], getattr(single, name)[0], err_msg=name)


def test_ep_is_normalised_by_the_reference_not_the_batch():
    scene = straight_road(speed=10.0)  # reference: 10 m/s for 4 s = 40 m
    slow, fast = accelerating_plan(10.0, -1.0), accelerating_plan(10.0, 1.0)
    res = score_plans(np.stack([slow, fast]), scene)
    assert res.ep[0] == pytest.approx(res.progress[0] / res.reference_progress, rel=1e-9)
    assert res.ep[1] == 1.0  # more progress than the reference is capped at 1
    assert score_plans(slow, scene).ep[0] == pytest.approx(res.ep[0])


def test_lateral_hit_at_fault_only_when_in_several_lanes():
    # A car overtaking in lane_1 cuts into the ego's side; the ego keeps its lane -> not at fault.
    cutter = object_track("cut", "vehicle", -3.0, 3.2, heading=-0.12, speed=12.0)
    res = score_plans(constant_speed_plan(10.0), straight_road(objects=[cutter]))
    assert res.nc[0] == 1.0
    # The ego drifts across the lane line into the same car: lateral hit while in two lanes -> at fault.
    side = object_track("side", "vehicle", 0.5, 3.9, speed=10.0)
    drift = score_plans(lateral_shift_plan(10.0, 1.5, shift_time=2.0), straight_road(objects=[side]))
    assert drift.nc[0] == 0.0


def test_geometry_json_round_trip_scores_the_same():
    scene = straight_road(objects=[object_track("car", "vehicle", 25.0, 0.0, speed=3.0)],
                          intersection_at=30.0, red_light=True)
    again = SceneGeometry.from_json(scene.to_json())
    plans = np.stack([constant_speed_plan(8.0), accelerating_plan(8.0, -2.0)])
    a, b = score_plans(plans, scene), score_plans(plans, prepare_scene(again))
    for name in METRIC_COLUMNS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_extended_comfort_against_previous_frame():
    scene = straight_road(speed=10.0)
    plan = constant_speed_plan(10.0)
    # The previous frame (0.5 s earlier) planned the same motion: identical overlapping signals -> EC 1.
    prev = simulate_plans(plan, EgoState(velocity=(10.0, 0.0)))[0]
    res = score_plans(plan, scene, previous_states=prev)
    assert res.ec[0] == 1.0 and res.epdms[0] == 1.0
    # A previous plan that braked hard disagrees -> EC 0 and EPDMS = (5 + 5 + 2 + 2) / 16.
    brake = simulate_plans(accelerating_plan(10.0, -3.5), EgoState(velocity=(10.0, 0.0)))[0]
    res = score_plans(plan, scene, previous_states=brake)
    assert res.ec[0] == 0.0 and res.epdms[0] == pytest.approx(14 / 16)
    # Without a previous frame, "one" counts EC as passed.
    assert score_plans(plan, scene, config=PDMConfig(missing_ec="one")).epdms[0] == 1.0


def test_human_filter_waives_what_the_human_fails():
    red = straight_road(intersection_at=25.0, red_light=True)
    plan = constant_speed_plan(10.0)
    assert score_plans(plan, red).tlc[0] == 0.0
    filtered = score_plans(plan, red, human_plan=plan)  # the logged human ran the red light too
    assert filtered.tlc[0] == 1.0 and filtered.epdms[0] == 1.0


def test_best_of_n_picks_the_highest_pdms():
    scene = straight_road(objects=[object_track("car", "vehicle", 22.0, 0.0)])
    plans = np.stack([constant_speed_plan(10.0), accelerating_plan(10.0, -4.0), lateral_shift_plan(10.0, -6.0)])
    idx, res = best_of_n(plans, scene)
    assert idx == 1 and res.pdms[1] == res.pdms.max()


def test_bad_input_raises_clear_errors():
    scene = straight_road()
    with pytest.raises(ValueError, match="plans"):
        score_plans(np.zeros((2, 8, 2)), scene)
    with pytest.raises(ValueError, match="8 poses"):
        score_plans(np.zeros((2, 6, 3)), scene)
    with pytest.raises(ValueError, match="finite"):
        score_plans(np.full((8, 3), np.nan), scene)
    with pytest.raises(ValueError, match="intent"):
        score_plans(np.zeros((8, 3)), scene, intent="turn_left")
    with pytest.raises(ValueError, match="metric"):
        best_of_n(np.zeros((1, 8, 3)), scene, metric="score")
    with pytest.raises(ValueError, match="missing_ec"):
        PDMConfig(missing_ec="zero")


def test_savgol_matrices_equal_scipy():
    from scipy.signal import savgol_filter

    from vega_hf.eval.comfort import _savgol_matrix

    x = np.random.default_rng(1).normal(size=(4, 55))
    for n in (41, 55):
        for window, order, deriv in [(n, 2, 0), (8, 2, 0), (15, 2, 1), (5, 3, 2), (5, 2, 1), (n, 2, 1)]:
            expected = savgol_filter(x[:, :n], window_length=min(window, n), polyorder=order, deriv=deriv,
                                     delta=0.1, axis=-1)
            np.testing.assert_allclose(x[:, :n] @ _savgol_matrix(n, window, order, deriv, 0.1), expected, atol=1e-10)


def test_comfort_bounds_hand_checked():
    from vega_hf.eval.comfort import COMFORT_COLUMNS, comfort_v1
    from vega_hf.eval.tracking import AX, HEADING

    t = np.arange(41) * 0.1
    states = np.zeros((5, 41, 11))
    states[:, :, AX] = np.array([-4.0, -4.1, 2.35, 2.45, 0.0])[:, None]  # constant accelerations
    states[4, :, HEADING] = 1.0 * t  # yaw rate 1.0 rad/s > 0.95
    ok = comfort_v1(states)
    lon, yaw_rate = COMFORT_COLUMNS.index("lon_accel"), COMFORT_COLUMNS.index("yaw_rate")
    assert ok[:, lon].tolist() == [True, False, True, False, True]
    assert ok[:4, yaw_rate].all() and not ok[4, yaw_rate]
    states[4, :, HEADING] = 0.9 * t
    assert comfort_v1(states)[4].all()
