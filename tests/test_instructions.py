"""The rule-based annotator: hand-built trajectories with known answers, thresholds, frames, rendering."""

import numpy as np
import pytest

from vega_hf.data import instructions as ins
from vega_hf.data.instructions import (DEFAULT_INSTRUCTION, InstructionLabels, annotate, classify_trajectory,
                                       render_instruction)
from vega_hf.data.schema import LANE_CHANGE_LABELS, SPEED_LABELS, TURN_LABELS
from vega_hf.utils.poses import local_to_global


def trajectory(speed, curvature=lambda s: 0.0, lateral=lambda t: 0.0, dt=0.01):
    """14 poses at 2 Hz (t = -1.5 ... 5.0) of a car with speed(t) along a road of curvature(s), displaced
    sideways by lateral(t) (a lane change); the t0 pose is then moved to the origin."""
    t = np.arange(-1.5, 5.0 + dt / 2, dt)
    v = np.array([speed(x) for x in t])
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    k = np.array([curvature(x) for x in s])
    th = np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * np.diff(s))])
    x = np.concatenate([[0.0], np.cumsum(np.cos(th[:-1]) * np.diff(s))])
    y = np.concatenate([[0.0], np.cumsum(np.sin(th[:-1]) * np.diff(s))])
    d = np.array([lateral(q) for q in t])
    x, y = x - np.sin(th) * d, y + np.cos(th) * d
    heading = np.arctan2(np.gradient(y), np.gradient(x))
    idx = np.round((np.arange(-1.5, 5.01, 0.5) + 1.5) / dt).astype(int)
    poses = np.stack([x[idx], y[idx], heading[idx]], -1)
    from vega_hf.utils.poses import global_to_local

    return global_to_local(poses, poses[3].copy())


def smoothstep(t, t0, dur):
    u = np.clip((t - t0) / dur, 0, 1)
    return 10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5


def test_constant_speed_straight_is_keep_speed():
    lab = classify_trajectory(trajectory(lambda t: 10.0))
    assert (lab.speed, lab.turn, lab.lane_change) == ("keep_speed", "straight", "none")
    assert lab.v0 == pytest.approx(10.0, abs=1e-6) and lab.v_end == pytest.approx(10.0, abs=1e-6)


@pytest.mark.parametrize("v_end, expected", [(12.5, "accelerate"), (11.5, "keep_speed"), (7.5, "decelerate"),
                                             (8.5, "keep_speed")])
def test_speed_thresholds_hand_computed(v_end, expected):
    # v0 = 10: threshold = max(2.0, 0.2 * 10) = 2.0 m/s; the speed ramps over t in [0, 3] and then holds.
    traj = trajectory(lambda t: 10.0 + (v_end - 10.0) * min(max(t, 0.0), 3.0) / 3.0)
    assert classify_trajectory(traj).speed == expected


def test_relative_threshold_at_high_speed():
    # v0 = 20: threshold = 0.2 * 20 = 4 m/s, so +3 m/s is still "keep_speed" and +5 m/s accelerates.
    assert classify_trajectory(trajectory(lambda t: 20.0 + min(max(t, 0), 3) * 1.0)).speed == "keep_speed"
    assert classify_trajectory(trajectory(lambda t: 20.0 + min(max(t, 0), 3) * 5 / 3)).speed == "accelerate"


def test_stop_and_stay_stopped():
    braking = trajectory(lambda t: max(8.0 - 2.5 * max(t, 0.0), 0.0))  # stops at t = 3.2 s
    assert classify_trajectory(braking).speed == "stop"
    assert classify_trajectory(trajectory(lambda t: 0.0)).speed == "stay_stopped"
    pulling_away = trajectory(lambda t: 0.0 if t < 0 else min(1.5 * t, 6.0))
    assert classify_trajectory(pulling_away).speed == "accelerate"


@pytest.mark.parametrize("sign, label", [(1, "left"), (-1, "right")])
def test_turns(sign, label):
    # 5 m/s, 8 m straight then a quarter circle of radius 10: heading change pi/2 > TURN_HEADING.
    traj = trajectory(lambda t: 5.0, lambda s: sign * 0.1 if 8.0 <= s <= 8.0 + 5 * np.pi else 0.0)
    lab = classify_trajectory(traj)
    assert lab.turn == label and lab.lane_change == "none"
    assert lab.heading_change == pytest.approx(sign * np.pi / 2, abs=0.05)


def test_gentle_curve_is_straight_without_lane_change():
    # Constant curvature 1/300 at 12 m/s: heading change 60 / 300 = 0.2 rad < TURN_HEADING; on an arc the
    # chord angle is half the heading change, so the lateral residual is 0.
    lab = classify_trajectory(trajectory(lambda t: 12.0, lambda s: 1 / 300))
    assert lab.turn == "straight" and lab.lane_change == "none"
    assert abs(lab.lateral_residual) < 0.05


@pytest.mark.parametrize("width, label", [(3.5, "left"), (-3.5, "right"), (1.0, "none")])
def test_lane_changes_on_straight_and_curved_roads(width, label):
    for kappa in (0.0, 1 / 400):
        traj = trajectory(lambda t: 10.0, lambda s: kappa, lambda t: width * smoothstep(t, 0.3, 3.5))
        lab = classify_trajectory(traj)
        assert lab.lane_change == label, (kappa, lab)
        assert lab.turn == "straight"


@pytest.mark.parametrize("sign", [1, -1])
def test_a_turn_starting_in_the_last_second_of_the_plan_is_no_lane_change(sign):
    """Issue 20: at a junction the path runs straight and enters the turn at +3.6 s. Over the 4 s plan horizon
    (12 poses) the heading change (0.275 rad) is not yet a turn and the end lies 2-4 m to the other side of
    the constant-curvature arc, which the residual alone read as a lane change; the heading never points
    that way, so it is none. A lane change on a curve toward the same side still is one."""
    turn = trajectory(lambda t: 7.5, lambda s: sign * 0.1 if s >= 38.5 else 0.0)[: 4 + ins.PLAN_POSES]  # s=0 at -1.5 s
    lab = classify_trajectory(turn)
    assert lab.turn == "straight" and abs(lab.heading_change) > 0.2
    assert -sign * lab.lateral_residual > ins.LANE_CHANGE_OFFSET  # the other side of the arc
    assert lab.lane_change == "none", lab
    change = trajectory(lambda t: 10.0, lambda s: sign / 400, lambda t: -sign * 3.5 * smoothstep(t, 0.0, 3.5))
    assert classify_trajectory(change[: 4 + ins.PLAN_POSES]).lane_change == ("right" if sign > 0 else "left")


def test_frame_invariance_and_velocity_argument():
    traj = trajectory(lambda t: 10.0, lambda s: 0.0, lambda t: 3.5 * smoothstep(t, 0.5, 3.0))
    glob = local_to_global(traj, np.array([4.3e5, 2.1e6, 2.2]))  # NAVSIM-like global coordinates
    a, b = classify_trajectory(traj), classify_trajectory(glob)
    assert a.as_dict() == b.as_dict()
    assert a.lateral_residual == pytest.approx(b.lateral_residual, abs=1e-6)
    # A measured velocity replaces the pose-difference estimate of v0.
    assert classify_trajectory(traj, velocity=(5.0, 0.0)).speed == "accelerate"


def test_invalid_input():
    with pytest.raises(ValueError, match="poses"):
        classify_trajectory(np.zeros((14, 2)))
    with pytest.raises(ValueError, match="finite"):
        classify_trajectory(np.full((14, 3), np.nan))
    with pytest.raises(ValueError, match="velocity"):
        classify_trajectory(np.zeros((14, 3)), velocity=(1.0,))
    with pytest.raises(ValueError, match="speed"):
        InstructionLabels("fast", "left", "none")
    with pytest.raises(ValueError, match="rng"):
        render_instruction({"speed": "stop", "turn": "left", "lane_change": "none"}, rng="seed")


def test_render_is_seeded_and_covers_every_label():
    labels = {"speed": "decelerate", "turn": "left", "lane_change": "none"}
    assert render_instruction(labels, 3) == render_instruction(labels, 3)
    assert len({render_instruction(labels, s) for s in range(20)}) >= 3
    for speed in SPEED_LABELS:
        for turn in TURN_LABELS:
            for lane in LANE_CHANGE_LABELS:
                text = render_instruction({"speed": speed, "turn": turn, "lane_change": lane}, 0)
                assert text[0].isupper() and text.endswith(".")
                if lane != "none" and speed != "stay_stopped":
                    assert lane in text
    rng = np.random.default_rng(0)
    texts = [render_instruction(labels, rng) for _ in range(5)]  # a Generator advances between calls
    assert len(set(texts)) > 1


def test_annotate_and_default_instruction():
    labels, text = annotate(trajectory(lambda t: 10.0), rng=1)
    assert labels.as_dict() == {"speed": "keep_speed", "turn": "straight", "lane_change": "none"}
    assert text == render_instruction(labels, 1)
    assert DEFAULT_INSTRUCTION == "Drive smoothly and safely according to the observations."
    assert ins.TURN_HEADING / 5.0 == pytest.approx(0.12)
