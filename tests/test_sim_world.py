"""The world and its export: determinism, SceneGeometry completeness and conventions, input validation.

The variety of worlds (kinds, lane counts, curves, light changes, situations) is checked in test_sim_expert.py
on the scenes it already generates."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from vega_hf.sim import INTENT_LABELS, INTENTS, SceneGeometry, SimConfig, generate_scene, labels_agree
from vega_hf.sim.checks import collision_free, drivable_ok
from vega_hf.sim.paths import signed_area

SEEDS = [0, 1, 2, 3, 4, 5, 6, 7]


@pytest.fixture(scope="module")
def scenes():
    return {s: generate_scene(s) for s in SEEDS}


def _digest(scene):
    return json.dumps({"geometry": scene.geometry.to_dict(), "intents": scene.intents,
                       "futures": {k: v.tolist() for k, v in scene.futures.items()},
                       "history": scene.history_poses.tolist(), "default": scene.default_intent})


def test_same_seed_same_scene_different_seed_different_scene(scenes):
    for s in SEEDS[:3]:
        assert _digest(generate_scene(s)) == _digest(scenes[s])
    digests = {_digest(sc) for sc in scenes.values()}
    assert len(digests) == len(SEEDS)
    assert len({sc.token for sc in scenes.values()}) == len(SEEDS)


def test_determinism_across_processes_and_hash_seeds(scenes):
    # The sim is numpy-only (vega_hf.utils.poses falls back to numpy when torch cannot be imported), so the
    # child blocks the torch import: ~1.3 s instead of ~3.1 s CPU for the same scene. A sim that came to need
    # torch would fail here loudly (ImportError), not pass silently.
    code = ("import sys; sys.modules['torch'] = None; import hashlib, json; from vega_hf.sim import generate_scene; "
            "print(hashlib.sha256(json.dumps(generate_scene(3).geometry.to_dict()).encode()).hexdigest())")
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    import hashlib

    assert out.stdout.strip() == hashlib.sha256(json.dumps(scenes[3].geometry.to_dict()).encode()).hexdigest()


def test_geometry_json_round_trip_and_conventions(scenes):
    for scene in scenes.values():
        g = scene.geometry
        text = g.to_json()
        assert SceneGeometry.from_json(text).to_json() == text
        area_ids = {a.area_id for a in g.areas}
        for poly in [a.polygon for a in g.areas] + [ln.polygon for ln in g.lanes]:
            assert poly.ndim == 2 and poly.shape[1] == 2 and signed_area(poly) > 0  # counter-clockwise
        for ln in g.lanes:
            assert ln.area_id in area_ids and ln.centerline.shape[1] == 3
        assert set(g.routes) == set(scene.intents) | {"default"}
        assert g.routes["default"].lane_ids == g.routes[scene.default_intent].lane_ids
        for name, route in g.routes.items():
            assert route.reference_plan.shape == (8, 3)
            assert set(route.area_ids) <= area_ids and route.lane_ids
        for obj in g.objects:
            assert obj.poses.shape == (41, 3) and obj.velocities.shape == (41, 2)
        for tl in g.traffic_lights:
            assert tl.is_red.shape == (41,)
        assert np.allclose(g.ego.history_poses, scene.history_poses, atol=1e-3)
        assert np.allclose(scene.history_poses[3], 0.0)
        assert scene.kind in ("road", "intersection", "t_junction")
        # the ego's own box at t0 is on the road and clear of every object
        assert drivable_ok(g, np.zeros((1, 3))) and collision_free(g, np.zeros((1, 3)))


def test_oncoming_lanes_are_identifiable(scenes):
    """On two-way roads some lane is off the route's areas and points against the route's direction."""
    found = 0
    for scene in scenes.values():
        g = scene.geometry
        route = g.routes["default"]
        on_route = set(route.area_ids)
        for ln in g.lanes:
            if ln.is_connector or ln.area_id in on_route:
                continue
            c = ln.centerline
            near = np.linalg.norm(c[:, :2], axis=-1).argmin()
            if np.linalg.norm(c[near, :2]) < 15 and np.cos(c[near, 2]) < -0.9:
                found += 1
                break
    assert found >= len(SEEDS) // 2


def test_history_matches_ego_state(scenes):
    for scene in scenes.values():
        h = scene.history_poses
        v0, a0 = scene.ego_velocity[0], scene.ego_acceleration[0]
        if v0 > 1.5 * max(a0, 0) + 0.5:  # constant acceleration over the whole history (no start from rest)
            # backward difference over [-0.5, 0] = speed at t = -0.25 s = v0 - 0.25 a0
            assert np.linalg.norm(h[3, :2] - h[2, :2]) / 0.5 == pytest.approx(v0 - 0.25 * a0, abs=0.05)


def test_intent_label_table_and_validation():
    assert set(INTENT_LABELS) == set(INTENTS)
    assert labels_agree("turn_left", {"speed": "decelerate", "turn": "left", "lane_change": "none"})
    assert not labels_agree("overtake", {"speed": "keep_speed", "turn": "straight", "lane_change": "left"})
    with pytest.raises(ValueError, match="intent"):
        labels_agree("fly", {"speed": "stop", "turn": "left", "lane_change": "none"})
    with pytest.raises(ValueError, match="seed"):
        generate_scene(-1)
    with pytest.raises(ValueError, match="seed"):
        generate_scene("3")
    with pytest.raises(ValueError, match="config"):
        generate_scene(1, {"image_width": 64})
    with pytest.raises(ValueError, match="image_width"):
        SimConfig(image_width=4)
    with pytest.raises(ValueError, match="instruction_mix"):
        SimConfig(instruction_mix={"vlm": 1.0})
    with pytest.raises(ValueError, match="intents"):
        SimConfig(intents=("stop",))


def test_restricted_intents_config():
    cfg = SimConfig(intents=("keep_lane", "stop"))
    scene = generate_scene(5, cfg)
    assert set(scene.intents) <= {"keep_lane", "stop"}
