"""Acceptance of the expert on >= 500 held-out scenes, checked only through the exported SceneGeometry.

One module fixture generates the scenes (geometry only, no rendering) and every test reads its records:
world variety, feasible-intent diversity, drivable area, collisions, red lights, 2 Hz comfort, annotator
agreement and the constant-velocity baseline. Scene generation is ~90% of the cost (~65 ms a scene), so the default run
checks the first 80 of the held-out scenes (~5 s); the acceptance run on all 500 (~32 s) is marked slow and
makes the same assertions with the acceptance bounds.
"""

import numpy as np
import pytest

from vega_hf.sim import INTENTS, generate_scene, labels_agree
from vega_hf.sim.checks import (COMFORT_LIMITS, collision_free, drivable_ok, interpolate_plan, kinematics_2hz,
                                red_light_ok)
from vega_hf.sim.dataset import TEST_SEED_START

NUM_SCENES = 500  # the acceptance sample (slow)
FAST_SCENES = 80  # its first 80 scenes (default run)
# Lower bounds for the constant-velocity baseline's failure rates per sample size. 500 scenes: the acceptance
# bounds (measured: any failure 13.8%, off road 7.4%, collides 5.6%, far 73.4%). 80 scenes: measured any
# failure 8.8%, off road 5.0%, collides 5.0%, far 68.8%; the bounds keep a scene or two of slack.
CV_BOUNDS = {NUM_SCENES: {"fails": 0.12, "offroad": 0.04, "collides": 0.04, "far": 0.5},
             FAST_SCENES: {"fails": 0.06, "offroad": 0.03, "collides": 0.03, "far": 0.5}}


def _record(seed):
    scene = generate_scene(seed)
    g = scene.geometry
    rec = {"seed": seed, "kind": scene.kind, "intents": list(scene.intents), "plans": [],
           "situation": scene.situation, "ego_lanes": len(scene._internal["world"].ego_lanes),
           "curved": scene.kind == "road"
           and bool(np.abs(scene._internal["routes"]["default"].path.curvature).max() > 1e-3),
           "red_changes": any(tl.is_red.any() and not tl.is_red.all() for tl in g.traffic_lights)}
    ends = [scene.futures[i][7, :2] for i in scene.intents]  # +4 s
    rec["diverse"] = any(np.linalg.norm(a - b) > 2.0 for k, a in enumerate(ends) for b in ends[k + 1:])
    for intent in scene.intents:
        states = interpolate_plan(scene.futures[intent], num_steps=51)
        rec["plans"].append({
            "intent": intent,
            "drivable": drivable_ok(g, states),
            "collision_free": collision_free(g, states),
            "red_light_ok": red_light_ok(g, states, intent),
            "agree": labels_agree(intent, scene.labels(intent).as_dict()),
            "kin": kinematics_2hz(scene.poses(intent)),
            "ref_plan_ok": np.allclose(g.routes[intent].reference_plan, scene.futures[intent][:8], atol=2e-3),
        })
    # Constant-velocity extrapolation of the history (speed from the last history step, heading kept).
    v = np.linalg.norm(scene.history_poses[3, :2] - scene.history_poses[2, :2]) / 0.5
    t = np.arange(1, 11) * 0.5
    cv = np.stack([v * t, np.zeros_like(t), np.zeros_like(t)], -1)
    cv_states = interpolate_plan(cv, num_steps=51)
    rec["cv_offroad"] = not drivable_ok(g, cv_states)
    rec["cv_collides"] = not collision_free(g, cv_states)
    rec["cv_red"] = not red_light_ok(g, cv_states, "default")
    rec["cv_far"] = bool(np.linalg.norm(cv[7, :2] - scene.default_future[7, :2]) > 2.0)
    return rec


@pytest.fixture(scope="module", params=[FAST_SCENES, pytest.param(NUM_SCENES, marks=pytest.mark.slow)],
                ids=lambda n: f"{n}scenes")
def records(request):
    """Records of the first ``request.param`` held-out scenes (80 by default, 500 in the slow run)."""
    return [_record(TEST_SEED_START + 500_000 + i) for i in range(request.param)]


def _plans(records):
    return [p for r in records for p in r["plans"]]


def test_world_variety(records):
    """Every world kind, 1-3 ego lanes, curved roads, lights that change, and the light/junction situations
    (measured on the 80 default scenes: all present by the 13th scene)."""
    assert {r["kind"] for r in records} == {"road", "intersection", "t_junction"}
    assert {r["ego_lanes"] for r in records} == {1, 2, 3}
    assert any(r["curved"] for r in records) and any(r["red_changes"] for r in records)
    situations = {r["situation"] for r in records}
    assert {"in_junction", "waiting_at_line", "braking_for_light", "pulling_away"} <= situations, situations


def test_most_scenes_admit_several_different_futures(records):
    diverse = np.mean([r["diverse"] for r in records])
    assert diverse >= 0.6, diverse
    seen = {p["intent"] for p in _plans(records)}
    assert seen == set(INTENTS), set(INTENTS) - seen  # every intent occurs somewhere
    assert {r["kind"] for r in records} == {"road", "intersection", "t_junction"}


def test_expert_futures_drivable_collision_free_and_legal(records):
    plans = _plans(records)
    assert len(plans) >= 2 * len(records)
    bad = [(r["seed"], p["intent"], k) for r in records for p in r["plans"]
           for k in ("drivable", "collision_free", "red_light_ok", "ref_plan_ok") if not p[k]]
    assert not bad, bad[:10]


def test_expert_futures_are_kinematically_plausible(records):
    lim = COMFORT_LIMITS
    for r in records:
        for p in r["plans"]:
            k = p["kin"]
            assert lim["lon_acc_min"] < k["lon_acc_min"] and k["lon_acc_max"] < lim["lon_acc_max"], (r["seed"], p)
            for name in ("lat_acc", "lon_jerk", "yaw_rate", "yaw_acc"):
                assert k[name] < lim[name], (r["seed"], p["intent"], name, k[name])


def test_rule_based_labels_agree_with_intents(records):
    plans = _plans(records)
    agreement = np.mean([p["agree"] for p in plans])
    assert agreement >= 0.95, agreement
    for intent in INTENTS:  # no intent is systematically mislabelled
        own = [p["agree"] for p in plans if p["intent"] == intent]
        assert np.mean(own) >= 0.8, (intent, np.mean(own), len(own))


def test_constant_velocity_is_a_poor_plan(records, capsys):
    offroad = np.mean([r["cv_offroad"] for r in records])
    collides = np.mean([r["cv_collides"] for r in records])
    red = np.mean([r["cv_red"] for r in records])
    fails = np.mean([r["cv_offroad"] or r["cv_collides"] or r["cv_red"] for r in records])
    far = np.mean([r["cv_far"] for r in records])
    with capsys.disabled():
        print(f"\nconstant velocity over {len(records)} scenes: off road {offroad:.1%}, collides {collides:.1%}, "
              f"runs a red light {red:.1%}, any of these {fails:.1%} (expert: 0%); more than 2 m from the "
              f"default expert future at +4 s: {far:.1%}")
    bound = CV_BOUNDS[len(records)]
    assert fails >= bound["fails"] and offroad >= bound["offroad"] and collides >= bound["collides"], bound
    assert far >= bound["far"], (far, bound)
