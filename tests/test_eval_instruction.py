"""Instruction-following, diversity and open-loop metrics."""

import math

import numpy as np
import pytest

from vega_hf.eval.instruction import (
    instructed_axes,
    instruction_accuracy,
    label_matches,
    open_loop_errors,
    plan_diversity,
    plan_labels,
    scene_diversity,
)
from vega_hf.eval.testing import accelerating_plan, constant_speed_plan, history_at_speed


def turn_plan(speed, yaw_rate):
    t = np.arange(1, 9) * 0.5
    r = speed / yaw_rate
    return np.stack([r * np.sin(yaw_rate * t), r * (1 - np.cos(yaw_rate * t)), yaw_rate * t], -1)


def test_plan_labels_follow_the_annotator():
    hist = history_at_speed(10.0)
    assert plan_labels(constant_speed_plan(10.0), hist, (10.0, 0.0)) == {
        "speed": "keep_speed", "turn": "straight", "lane_change": "none"}
    assert plan_labels(accelerating_plan(10.0, -3.0), hist, (10.0, 0.0))["speed"] == "stop"
    assert plan_labels(accelerating_plan(5.0, 1.5), history_at_speed(5.0), (5.0, 0.0))["speed"] == "accelerate"
    assert plan_labels(turn_plan(6.0, 0.3), history_at_speed(6.0), (6.0, 0.0))["turn"] == "left"
    assert plan_labels(turn_plan(6.0, -0.3), history_at_speed(6.0), (6.0, 0.0))["turn"] == "right"
    assert plan_labels(np.zeros((8, 3)), np.zeros((4, 3)), (0.0, 0.0))["speed"] == "stay_stopped"
    with pytest.raises(ValueError, match="plan"):
        plan_labels(np.zeros((6, 3)))


def test_accuracy_per_axis_overall_and_per_intent():
    a = {"speed": "keep_speed", "turn": "straight", "lane_change": "none"}
    b = {"speed": "accelerate", "turn": "straight", "lane_change": "none"}
    c = {"speed": "keep_speed", "turn": "left", "lane_change": "none"}
    assert label_matches(a, b) == {"speed": 0.0, "turn": 1.0, "lane_change": 1.0, "all": 0.0}
    acc = instruction_accuracy([a, a, c, a], [a, b, c, c], ["keep_lane", "accelerate", "turn_left", "turn_left"])
    assert acc["all"] == 0.5 and acc["speed"] == 0.75 and acc["turn"] == 0.75 and acc["lane_change"] == 1.0
    assert acc["followed"] == acc["all"] and acc["n_followed"] == 4  # no axes given: every axis counts
    assert acc["per_intent"]["turn_left"] == {"followed": 0.5, "all": 0.5, "n": 2}
    assert acc["per_intent"]["accelerate"] == {"followed": 0.0, "all": 0.0, "n": 1}
    with pytest.raises(ValueError, match="equal lengths"):
        instruction_accuracy([a], [])
    with pytest.raises(ValueError, match="instructed"):
        instruction_accuracy([a], [a], instructed=[])


def test_instruction_following_counts_only_the_axes_asked_for():
    assert instructed_axes("rule_based") == ("speed", "turn", "lane_change")
    assert instructed_axes("vlm") == ("speed", "turn", "lane_change")
    assert instructed_axes("default") == ()
    assert instructed_axes("sim", "keep_lane") == ("lane_change",)  # "Keep driving in your lane." has no speed
    assert instructed_axes("sim", "stop") == ("speed", "lane_change")
    assert instructed_axes("sim", "turn_left") == ("turn",)
    assert instructed_axes("sim", "overtake") == ("speed", "lane_change")
    a = {"speed": "keep_speed", "turn": "straight", "lane_change": "none"}
    b = {"speed": "accelerate", "turn": "straight", "lane_change": "none"}
    c = {"speed": "accelerate", "turn": "left", "lane_change": "none"}
    # Example 1 missed the speed it was not asked about; 2 missed the turn it was asked for; 3 asked nothing.
    acc = instruction_accuracy([a, b, a], [b, c, b], ["keep_lane", "turn_left", ""],
                               [instructed_axes("sim", "keep_lane"), instructed_axes("sim", "turn_left"), ()])
    assert acc["followed"] == 0.5 and acc["n_followed"] == 2
    assert acc["all"] == 0.0  # every axis of every example: none agrees fully
    assert acc["per_intent"]["keep_lane"]["followed"] == 1.0 and math.isnan(acc["per_intent"]["(none)"]["followed"])


def test_open_loop_errors_hand_computed():
    gt = constant_speed_plan(10.0)
    pred = gt.copy()
    pred[:, 1] += np.arange(1, 9) * 0.1  # lateral drift of 0.1 m per pose
    err = open_loop_errors(pred, gt)
    np.testing.assert_allclose([err["l2_1s"][0], err["l2_2s"][0], err["l2_3s"][0], err["l2_4s"][0]],
                               [0.2, 0.4, 0.6, 0.8])
    np.testing.assert_allclose(err["ade"][0], 0.45)
    np.testing.assert_allclose(err["fde"][0], 0.8)
    with pytest.raises(ValueError, match="shapes"):
        open_loop_errors(pred[:4], gt)


def test_diversity_of_plans_for_different_instructions():
    a, b = constant_speed_plan(10.0), constant_speed_plan(10.0, y=2.0)
    assert plan_diversity(np.stack([a, b])) == {"pairwise_ade": 2.0, "pairwise_fde": 2.0}
    labels = [{"speed": "keep_speed", "turn": "straight", "lane_change": "none"}] * 3
    div = scene_diversity(["s1", "s1", "s2"], np.stack([a, b, a]), labels)
    assert div["scenes"] == 1 and div["pairwise_ade"] == 2.0 and div["distinct_label_fraction"] == 0.5
    assert scene_diversity(["s1"], a[None], labels[:1])["scenes"] == 0
