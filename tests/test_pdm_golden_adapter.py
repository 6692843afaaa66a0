"""Adapter from the oracle scene JSON (tests/fixtures/navsim_oracle/scenes.json) to the scorer's inputs.

The scenes are in global coordinates like a NAVSIM metric cache (format: tools/navsim_oracle/README.md); the
scorer works in the ego frame at t0, so everything is moved there (float64). The devkit builds its drivable
map from roadblock, intersection and car-park polygons (``PDMDrivableMap.from_simulation``: a roadblock
*connector*'s own polygon is not drivable area, only its lane connectors are lanes), so connectors become
lanes only. Used by tests/test_pdm_golden.py and benchmarks/bench_pdm_official.py; the tests at the end
check the public keyframe helper against the devkit's recorded 10 Hz observations.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from vega_hf.eval.keyframes import KeyframeObject, tracks_from_keyframes, traffic_light_from_keyframes
from vega_hf.sim.geometry import EgoParameters, EgoState, Lane, MapArea, Route, SceneGeometry

FIXTURES = Path(__file__).parent / "fixtures" / "navsim_oracle"
HISTORY_TIMES = (-1.5, -1.0, -0.5, 0.0)


@cache
def load_scenes() -> dict:
    with open(FIXTURES / "scenes.json") as f:
        return {s["name"]: s for s in json.load(f)["scenes"]}


@cache
def load_results(version: str) -> dict:
    """The official results for ``version`` in ("v1.1", "main")."""
    with open(FIXTURES / f"results_{version}.json") as f:
        return json.load(f)


def wrap(a):
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


class Frame:
    """Global <-> an ego frame given by a global rear-axle pose (x, y, heading)."""

    def __init__(self, pose):
        self.x, self.y, self.h = (float(v) for v in pose)
        self.c, self.s = np.cos(self.h), np.sin(self.h)

    def xy(self, pts):
        p = np.asarray(pts, dtype=np.float64)
        dx, dy = p[..., 0] - self.x, p[..., 1] - self.y
        return np.stack([self.c * dx + self.s * dy, -self.s * dx + self.c * dy], -1)

    def vec(self, v):
        v = np.asarray(v, dtype=np.float64)
        return np.stack([self.c * v[..., 0] + self.s * v[..., 1], -self.s * v[..., 0] + self.c * v[..., 1]], -1)

    def poses(self, p):
        p = np.asarray(p, dtype=np.float64)
        return np.concatenate([self.xy(p[..., :2]), wrap(p[..., 2:3] - self.h)], -1)

    def states(self, states):
        """Devkit states (global x, y, heading; dynamics in the body frame) -> this frame."""
        out = np.array(states, dtype=np.float64)
        out[..., :3] = self.poses(out[..., :3])
        return out


def t0_frame(scene) -> Frame:
    h = scene["ego_history"][-1]
    return Frame((h["x"], h["y"], h["heading"]))


def _state_row(row, frame: Frame) -> np.ndarray:
    """One ego-history row as an (11,) state (the devkit's ``ego_state_to_state_array``) in ``frame``."""
    pose = frame.poses([row["x"], row["y"], row["heading"]])
    return np.array([pose[0], pose[1], pose[2], row["vx"], row["vy"], row["ax"], row["ay"], row["steering_angle"],
                     0.0, row["yaw_rate"], row["yaw_acceleration"]])


def ego_state(scene, index: int = -1) -> EgoState:
    """``EgoState`` of ego-history row ``index`` (-1: t0) in that row's own frame, history up to it."""
    rows = scene["ego_history"]
    row = rows[index]
    frame = Frame((row["x"], row["y"], row["heading"]))
    hist = np.stack([_state_row(r, frame) for r in rows])
    t0_us = int(scene["t0_us"]) + round(HISTORY_TIMES[index] * 1e6)
    return EgoState(velocity=(row["vx"], row["vy"]), acceleration=(row["ax"], row["ay"]),
                    steering_angle=row["steering_angle"], history_poses=hist[:, :3], yaw_rate=row["yaw_rate"],
                    yaw_acceleration=row["yaw_acceleration"], steering_rate=0.0, history_states=hist,
                    time_us=t0_us)


def _keyframes(scene, frame: Frame):
    out = []
    for objs in scene["keyframes"]:
        frame_objs = []
        for o in objs:
            x, y = frame.xy([o["x"], o["y"]])
            vx, vy = frame.vec([o["vx"], o["vy"]])
            frame_objs.append(KeyframeObject(o["token"], o["type"], float(x), float(y),
                                             float(wrap(o["heading"] - frame.h)), o["length"], o["width"],
                                             o["height"], float(vx), float(vy)))
        out.append(frame_objs)
    return out


def _map(scene, frame: Frame):
    m = scene["map"]
    areas, lanes = [], []
    for kind, key in (("roadblock", "roadblocks"), ("intersection", "intersections"), ("carpark", "carparks")):
        areas += [MapArea(a["id"], kind, frame.xy(a["polygon"])) for a in m[key]]
    for key, connector in (("roadblocks", False), ("roadblock_connectors", True)):
        for rb in m[key]:
            for ln in rb["lanes"]:
                poly = frame.xy(ln["polygon"])
                # The scorer never reads lane centerlines (only the route centerline); a stub keeps the type.
                stub = np.concatenate([poly[:2], np.zeros((2, 1))], -1)
                lanes.append(Lane(ln["id"], rb["id"], poly, stub, is_connector=connector))
    return areas, lanes


def _lights(scene):
    lane_ids = sorted({lt["lane_id"] for frame in scene["traffic_lights"] for lt in frame})
    out = []
    for lane_id in lane_ids:
        red = [any(lt["lane_id"] == lane_id and lt["red"] for lt in frame) for frame in scene["traffic_lights"]]
        out.append(traffic_light_from_keyframes(lane_id, red))
    return out


def scene_geometry(scene) -> SceneGeometry:
    """The scorer's ``SceneGeometry`` of one oracle scene (ego frame at t0)."""
    frame = t0_frame(scene)
    kf = _keyframes(scene, frame)
    areas, lanes = _map(scene, frame)
    ref = frame.poses(scene["pdm_closed"])
    ref_t = np.concatenate([np.zeros((1, 4)), np.concatenate([(np.arange(1, len(ref) + 1) * 0.1)[:, None], ref], -1)])
    route = Route(area_ids=[], lane_ids=list(scene["route_lane_ids"]), centerline=frame.poses(scene["centerline"]),
                  reference_trajectory=ref_t, tl_lane_ids=list(scene["tl_lane_ids"]))
    return SceneGeometry(token=scene["name"], ego=ego_state(scene), objects=tracks_from_keyframes(kf, 5.0),
                         objects_v2=tracks_from_keyframes(kf, 4.0), areas=areas, lanes=lanes,
                         traffic_lights=_lights(scene), routes={"default": route}, ego_parameters=EgoParameters())


def previous_states(scene, config=None) -> np.ndarray:
    """The previous frame's plan (t0 - 0.5 s) simulated by our tracker, (41, 11) in that frame.

    ``simulate_plans`` interpolates with that frame's ``time_us`` (the devkit's integer-microsecond sample
    times; s39 fails without it), then tracks.
    """
    from vega_hf.eval.pdm import PDMConfig
    from vega_hf.eval.tracking import simulate_plans

    config = config or PDMConfig()
    ego = ego_state(scene, 2)
    return simulate_plans(np.asarray(scene["previous_plan"])[None], ego, EgoParameters(), lqr=config.lqr,
                          bicycle=config.bicycle)[0]


# -- the keyframe helper against the devkit's own 10 Hz observation ----------------------------------------

@pytest.mark.parametrize("version,horizon", [("v1.1", 5.0), ("main", 4.0)])
def test_keyframe_tracks_match_devkit_observation(version, horizon):
    """``tracks_from_keyframes`` reproduces the devkit's interpolated boxes (pose, velocity, size, presence)."""
    results = load_results(version)["scenes"]
    for name, scene in load_scenes().items():
        frame = t0_frame(scene)
        ours = {t.track_id: t for t in tracks_from_keyframes(_keyframes(scene, frame), horizon)}
        theirs = results[name]["observation"]
        assert set(ours) == set(theirs), name
        for token, rows in theirs.items():
            track = ours[token]
            present = np.array([r is not None for r in rows])
            assert np.array_equal(np.isfinite(track.poses[:, 0]), present), (name, token)
            dev = np.array([r for r in rows if r is not None])
            np.testing.assert_allclose(track.poses[present, :2], frame.xy(dev[:, :2]), atol=1e-6)
            assert np.abs(wrap(track.poses[present, 2] - wrap(dev[:, 2] - frame.h))).max() < 1e-6, (name, token)
            np.testing.assert_allclose(track.velocities[present], frame.vec(dev[:, 3:5]), atol=1e-6)
            assert np.allclose(track.size[:2], dev[0, 5:7]), (name, token)  # the first occurrence's box


def test_traffic_light_steps_match_devkit():
    """Red-light steps of the adapter's lights (on the red-light lane set) equal the devkit's observation."""
    results = load_results("main")["scenes"]
    for name, scene in load_scenes().items():
        tl_set = set(scene["tl_lane_ids"])
        ours = [sorted(f"red_light_{lt.lane_id}" for lt in _lights(scene) if lt.lane_id in tl_set and lt.is_red[k])
                for k in range(41)]
        assert ours == results[name]["red_lights"], name
