"""The scorer's new inputs (issue 17, fix 5) against hand-computed numbers: the PDM-Closed reference at
0.1 s, ego history states, the red-light lane set, DDC without intersections, 2 Hz -> 10 Hz tracks."""

import numpy as np
import pytest

from vega_hf.eval.comfort import history_states
from vega_hf.eval.keyframes import (
    KeyframeObject,
    tracks_from_keyframes,
    traffic_light_from_keyframes,
)
from vega_hf.eval.pdm import PDMConfig, score_plans
from vega_hf.eval.scene import prepare_scene
from vega_hf.eval.testing import constant_speed_plan, history_at_speed, straight_road
from vega_hf.eval.tracking import (
    AX,
    STEER_RATE,
    VX,
    YAW_ACC,
    YAW_RATE,
    devkit_times,
    initial_state,
    sample_reference_trajectory,
)
from vega_hf.sim.geometry import EgoState, SceneGeometry


# -- 5a. PDM-Closed's trajectory at its own 0.1 s sampling ----------------------------------------------------
def _quadratic_trajectory(end=4.0):
    t = np.arange(round(end / 0.1) + 1) * 0.1
    return np.stack([t, t ** 2, np.zeros_like(t), np.zeros_like(t)], -1)  # x = t^2


def test_reference_trajectory_is_sampled_at_its_own_rate():
    scene = straight_road()
    scene.routes["default"].reference_trajectory = _quadratic_trajectory()
    poses = prepare_scene(scene).reference_poses
    np.testing.assert_allclose(poses[:, 0], (np.arange(41) * 0.1) ** 2, atol=1e-12)
    # The old input: 8 poses at 0.5 s, linear in between: x(0.1 s) = 0.2 * x(0.5 s) = 0.05 (not 0.01).
    old = prepare_scene(scene, reference_from_trajectory=False).reference_poses
    assert old[1, 0] == pytest.approx(0.05) and old[5, 0] == pytest.approx(0.25)
    # A trajectory that ends at 3 s holds its last pose (x = 9).
    held = sample_reference_trajectory(_quadratic_trajectory(3.0))
    np.testing.assert_allclose(held[30:, 0], 9.0, atol=1e-12)
    res = score_plans(constant_speed_plan(10.0), scene)
    assert res.reference_states.shape == (41, 11)
    np.testing.assert_array_equal(res.reference_states, score_plans(constant_speed_plan(10.0),
                                                                    prepare_scene(scene)).reference_states)
    cut = score_plans(constant_speed_plan(10.0), scene, config=PDMConfig(reference_from_trajectory=False))
    assert np.abs(cut.reference_states[:, 0] - res.reference_states[:, 0]).max() > 0.01
    with pytest.raises(ValueError, match="reference_trajectory"):
        sample_reference_trajectory(np.zeros((5, 3)))


def test_devkit_times_truncate_to_microseconds():
    # (1.0 + 3.1) * 1e6 is 4099999.9999999995 in float64: the devkit's int() makes step 31 fall at 3.099999 s.
    times = devkit_times(1_000_000, 0.1, 41)
    assert times[31] == pytest.approx(3.099999, abs=1e-12)
    np.testing.assert_allclose(np.delete(times, 31), np.delete(np.arange(41) * 0.1, 31), atol=1e-12)
    np.testing.assert_array_equal(devkit_times(None, 0.1, 41), np.arange(41) * 0.1)


# -- 5b. ego history as states --------------------------------------------------------------------------------
def _braking_history():
    """Logged states at t = -1.5, -1.0, -0.5, 0 s: vx 13, 11.5, 10, 8.5 (ax = -3), then at -1.5 s ax = -5."""
    t = np.array([-1.5, -1.0, -0.5, 0.0])
    states = np.zeros((4, 11))
    states[:, 0] = 10.0 * t
    states[:, VX] = 8.5 - 3.0 * t
    states[:, AX] = [-5.0, -5.0, -5.0, -5.0]
    states[:, YAW_RATE] = 0.3  # dropped by nuPlan's interpolation of ego states
    return states


def test_history_states_are_the_devkits_interpolation():
    ego = EgoState(velocity=(8.5, 0.0), history_poses=history_at_speed(10.0), history_states=_braking_history())
    hist = history_states(ego)
    assert hist.shape == (14, 11)  # -1.5 ... -0.2 s: end excluded, last sample dropped
    assert hist[1, VX] == pytest.approx(12.7) and hist[1, 0] == pytest.approx(-14.0)
    assert hist[13, VX] == pytest.approx(8.5 + 3.0 * 0.2)
    np.testing.assert_array_equal(hist[:, YAW_RATE], 0.0)
    np.testing.assert_array_equal(hist[:, AX], -5.0)
    # From the poses alone (constant 10 m/s, also at t0) the estimate has no deceleration.
    ego.velocity = (10.0, 0.0)
    assert np.abs(history_states(ego, from_states=False)[:, AX]).max() < 1e-9


def test_history_comfort_uses_the_logged_states():
    scene = straight_road(speed=8.5)
    scene.ego.history_states = _braking_history()  # ax = -5 < -4.05 for 1.5 s: uncomfortable history
    plan = constant_speed_plan(8.5)
    assert score_plans(plan, scene).hc[0] == 0.0
    assert score_plans(plan, scene, config=PDMConfig(history_from_states=False)).hc[0] == 1.0
    with pytest.raises(ValueError, match="history_states"):
        scene.ego.history_states = np.zeros((4, 3))
        score_plans(plan, scene)


def test_initial_state_takes_the_logged_yaw_rate():
    ego = EgoState(velocity=(10.0, 0.0), steering_angle=0.05, yaw_rate=0.02, yaw_acceleration=-0.1, steering_rate=0.3)
    start = initial_state(ego)
    assert start[YAW_RATE] == 0.02 and start[YAW_ACC] == -0.1 and start[STEER_RATE] == 0.3
    ego.yaw_rate = None  # sim scenes: the bicycle model's own value v tan(steer) / wheelbase
    assert initial_state(ego)[YAW_RATE] == pytest.approx(10.0 * np.tan(0.05) / 3.089)


# -- 5c / 5e. red-light lane set, DDC without intersections ---------------------------------------------------
def _connector_off_route():
    """The ego crosses the intersection on conn_0, which is a red-light lane but not in ``lane_ids``."""
    scene = straight_road(intersection_at=25.0, red_light=True)
    route = scene.routes["default"]
    route.tl_lane_ids = list(route.lane_ids)
    route.lane_ids = ["lane_0", "lane_2"]
    return scene


def test_red_lights_count_on_the_tl_lane_set():
    scene = _connector_off_route()
    plan = constant_speed_plan(10.0)
    assert score_plans(plan, scene).tlc[0] == 0.0
    assert score_plans(plan, scene, config=PDMConfig(use_tl_lane_ids=False)).tlc[0] == 1.0


def test_v2_ddc_skips_intersections():
    scene = _connector_off_route()
    res = score_plans(constant_speed_plan(10.0), scene)
    # 20 m of "oncoming" driving inside the intersection: any 1 s window sums 11 steps x 1 m = 11 m >= 6 m.
    assert res.ddc_v1[0] == 0.0
    assert res.ddc[0] == 1.0  # navsim main does not count steps with the box centre in an intersection
    assert score_plans(constant_speed_plan(10.0), scene,
                       config=PDMConfig(ddc_exclude_intersections=False)).ddc[0] == 0.0


# -- 5f. 2 Hz keyframes -> 10 Hz tracks -----------------------------------------------------------------------
def _kf(track, category="vehicle", x=0.0, y=0.0, heading=0.0, size=(4.0, 2.0), vx=0.0):
    return KeyframeObject(track, category, x, y, heading, size[0], size[1], 1.5, vx, 0.0)


def test_keyframe_interpolation_hand_numbers():
    frames = [[] for _ in range(11)]
    frames[0] = [_kf("a", x=0.0, heading=3.0, vx=10.0), _kf("c", x=20.0, size=(4.0, 2.0))]
    frames[1] = [_kf("a", x=5.0, heading=-3.0, vx=12.0)]
    frames[3] = [_kf("b", "traffic_cone", x=7.0, y=1.0, vx=3.0)]
    for j in range(1, 8):
        frames[j].append(_kf("c", x=20.0 + j, size=(9.0, 3.0)))  # c: seen at 0 ... 3.5 s, later sizes ignored
    frames[7].append(_kf("d", x=40.0))
    frames[9].append(_kf("d", x=44.0))
    v1 = {t.track_id: t for t in tracks_from_keyframes(frames, horizon_s=5.0)}
    a = v1["a"]
    assert a.poses.shape == (51, 3)
    assert a.poses[1, 0] == pytest.approx(1.0) and a.velocities[1, 0] == pytest.approx(10.4)
    # Heading unwrapped across pi: 3.0 -> -3.0 is +0.2832 rad, so at 0.1 s 3.0 + 0.2 x 0.2832, wrapped.
    assert a.poses[1, 2] == pytest.approx(3.0 + 0.2 * (2 * np.pi - 6.0))
    assert np.isnan(a.poses[6:]).all()  # gone after its last keyframe (0.5 s)
    b = v1["b"]  # one keyframe only: present with that box at every step; static -> velocity 0
    np.testing.assert_allclose(b.poses, np.tile([7.0, 1.0, 0.0], (51, 1)))
    np.testing.assert_array_equal(b.velocities, 0.0)
    c = v1["c"]
    assert c.size[:2] == (4.0, 2.0)  # first occurrence
    assert c.poses[35, 0] == pytest.approx(27.0) and np.isnan(c.poses[36:, 0]).all()  # last seen at 3.5 s
    d1 = v1["d"]  # 3.5 s and 4.5 s: interpolated in v1.1
    assert np.isnan(d1.poses[:35, 0]).all() and d1.poses[35, 0] == 40.0 and d1.poses[40, 0] == pytest.approx(42.0)
    v2 = {t.track_id: t for t in tracks_from_keyframes(frames, horizon_s=4.0)}
    assert v2["a"].poses.shape == (41, 3)
    np.testing.assert_allclose(v2["d"].poses[:, 0], 40.0)  # v2 reads 0 ... 4 s: d is a one-keyframe track


def test_keyframe_tracks_score_and_round_trip():
    frames = [[_kf("car", x=30.0 - 2.0 * j)] for j in range(11)]  # oncoming at 4 m/s in the ego lane
    scene = straight_road(objects=tracks_from_keyframes(frames, 5.0))
    scene.objects_v2 = tracks_from_keyframes(frames, 4.0)
    res = score_plans(constant_speed_plan(10.0), scene)
    assert res.nc[0] == 0.0 and res.nc_v2[0] == 0.0
    again = SceneGeometry.from_json(scene.to_json())
    assert len(again.objects_v2) == 1 and again.objects_v2[0].poses.shape == (41, 3)
    with pytest.raises(ValueError, match="keyframes"):
        tracks_from_keyframes([[("car", 1.0)]])


def test_traffic_light_keyframes():
    light = traffic_light_from_keyframes("conn_0", [False, True, False, False, False, False, False, False, True])
    assert light.is_red.shape == (41,)
    assert np.flatnonzero(light.is_red).tolist() == [5, 6, 7, 8, 9, 40]
    with pytest.raises(ValueError, match="is_red"):
        traffic_light_from_keyframes("conn_0", [True] * 8)


def test_new_geometry_fields_round_trip():
    scene = _connector_off_route()
    scene.ego.history_states = _braking_history()
    scene.ego.yaw_rate, scene.ego.time_us = 0.0, 1_000_000
    scene.routes["default"].reference_trajectory = _quadratic_trajectory()
    again = SceneGeometry.from_json(scene.to_json())
    assert again.ego.yaw_rate == 0.0 and again.ego.time_us == 1_000_000
    assert again.routes["default"].tl_lane_ids == scene.routes["default"].tl_lane_ids
    plans = np.stack([constant_speed_plan(8.0), constant_speed_plan(10.0)])
    a, b = score_plans(plans, scene), score_plans(plans, again)
    for name in ("pdms", "epdms", "tlc", "hc", "ddc", "ep_v2"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
