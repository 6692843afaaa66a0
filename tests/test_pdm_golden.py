"""Golden tests: ``vega_hf.eval.score_plans`` against the OFFICIAL NAVSIM scorer (issue 17).

The fixtures (tests/fixtures/navsim_oracle/) hold hand-made scenes and what the official devkit computed on
them (navsim v1.1 ``pdm_score``; navsim main's scorer with the non-reactive log replay, without and with the
human filter, EC from its ``SceneAggregator``), recorded by tools/navsim_oracle/run_oracle.py. No devkit is
needed here. Discrete sub-metrics must match exactly, EP and the totals within 1e-6, the 41 simulated states
(every StateIndex channel) within 1e-6. The negative controls reintroduce each of the issue's causes 1-5
alone and check that the golden comparison then fails.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_pdm_golden_adapter import (Frame, load_results, load_scenes, previous_states, scene_geometry, t0_frame,
                                     wrap)

from vega_hf.eval import keyframes as keyframes_module
from vega_hf.eval.pdm import PDMConfig, score_plans
from vega_hf.eval.tracking import LQRConfig

TOL = 1e-6
CONTINUOUS = {"ep", "score"}
# devkit column -> our column, per version (v2: after the human filter when it runs)
V11 = {"nc": "nc", "dac": "dac", "ddc": "ddc_v1", "ep": "ep", "ttc": "ttc", "c": "c", "score": "pdms"}
V2 = {"nc": "nc_v2", "dac": "dac_v2", "ddc": "ddc", "tlc": "tlc", "ep": "ep_v2", "ttc": "ttc_v2", "lk": "lk",
      "hc": "hc", "ec": "ec", "score": "epdms"}
CASES = [("v1.1", "metrics"), ("main", "metrics"), ("main", "metrics_human_filter")]
# Documented deviations, excluded from the golden comparison and pinned by their own test below.
# s37: an object exactly on the ego's line. nuPlan's get_agent_relative_angle is arccos(dot(ego heading,
# unit vector to the object)); the dot product rounds to 1 + 1 ulp at one TTC check (step 22, offset 0.9 s),
# arccos gives NaN, NaN < 30 deg is False: the object counts as "not ahead", is ignored from then on and the
# devkit's TTC is 1. The scorer clips the cosine (TTC 0). The rounding depends on the last bits of the global
# coordinates, which an ego-frame scorer does not have.
KNOWN_DEVIATIONS = {"s37_dead_ahead_arccos": {"ttc", "score"}}


def score_scene(name, config=None, human_filter=False, geometry=None):
    """Our result for every plan of scene ``name`` (plans in the scene's order); default config by default."""
    config = config or PDMConfig()
    scene = load_scenes()[name]
    geometry = geometry or scene_geometry(scene)
    plans = np.asarray(list(scene["plans"].values()), dtype=np.float64)
    return score_plans(plans, geometry, config=config, previous_states=previous_states(scene, config),
                       human_plan=np.asarray(scene["human_plan"]) if human_filter else None)


def _state_errors(ours, theirs_global, frame: Frame):
    """Largest |difference| of (x, y), heading (wrapped) and the other channels, ours in ``frame``."""
    theirs = frame.states(theirs_global)
    ours = np.asarray(ours)
    return (np.abs(ours[..., :2] - theirs[..., :2]).max(), np.abs(wrap(ours[..., 2] - theirs[..., 2])).max(),
            np.abs(ours[..., 3:] - theirs[..., 3:]).max())


def mismatches(name, version, key, config=None, geometry=None):
    """[(plan, what, ours, official)] for one scene; empty when everything agrees."""
    scene = load_scenes()[name]
    official = load_results(version)["scenes"][name]
    res = score_scene(name, config, human_filter=key == "metrics_human_filter", geometry=geometry)
    columns = V11 if version == "v1.1" else V2
    out = []
    for i, plan in enumerate(scene["plans"]):
        for theirs_name, ours_name in columns.items():
            ours, theirs = float(getattr(res, ours_name)[i]), official["plans"][plan][key][theirs_name]
            bad = abs(ours - theirs) > TOL if theirs_name in CONTINUOUS else ours != theirs
            if bad:
                out.append((plan, theirs_name, ours, theirs))
        errs = _state_errors(res.states[i], official["plans"][plan]["states"], t0_frame(scene))
        if max(errs) > TOL:
            out.append((plan, "states", errs, 0.0))
    return out


@pytest.mark.parametrize("version,key", CASES)
@pytest.mark.parametrize("name", sorted(load_scenes()))
def test_golden_sub_metrics_and_states(name, version, key):
    """Every sub-metric of every plan and its 41 simulated states match the official scorer."""
    skip = KNOWN_DEVIATIONS.get(name, set())
    assert [m for m in mismatches(name, version, key) if m[1] not in skip] == []


@pytest.mark.parametrize("version,key", [("v1.1", "metrics"), ("main", "metrics")])
def test_known_deviation_dead_ahead_arccos(version, key):
    """s37 differs from the devkit in TTC (and so the total) only, as documented in KNOWN_DEVIATIONS."""
    found = mismatches("s37_dead_ahead_arccos", version, key)
    assert {m[1] for m in found} == KNOWN_DEVIATIONS["s37_dead_ahead_arccos"], found
    assert [(m[2], m[3]) for m in found if m[1] == "ttc"] == [(0.0, 1.0)]


@pytest.mark.parametrize("name", sorted(load_scenes()))
def test_golden_reference_and_previous_states(name):
    """PDM-Closed's simulated reference (sampled from its 0.1 s poses) and the previous frame's simulated
    plan (EC's input) match the devkit's."""
    scene = load_scenes()[name]
    official = load_results("main")["scenes"][name]
    res = score_scene(name)
    assert max(_state_errors(res.reference_states, official["reference_states"], t0_frame(scene))) <= TOL
    assert np.allclose(load_results("v1.1")["scenes"][name]["reference_states"], official["reference_states"],
                       atol=TOL, rtol=0)
    prev = scene["ego_history"][2]
    prev_frame = Frame((prev["x"], prev["y"], prev["heading"]))
    assert max(_state_errors(previous_states(scene), official["previous_states"], prev_frame)) <= TOL


def test_fixtures_cover_every_sub_metric_at_0_and_1():
    """The scenes drive every official sub-metric of both versions to 0 somewhere and to 1 somewhere."""
    for version, key in CASES:
        plans = [p[key] for s in load_results(version)["scenes"].values() for p in s["plans"].values()]
        for column in (V11 if version == "v1.1" else V2):
            values = {p[column] for p in plans}
            assert {0.0, 1.0} <= values, (version, key, column, sorted(values))
    assert len(load_scenes()) >= 25


# -- negative controls: each cause of issue 17 reintroduced alone makes a golden comparison fail -------------

def _naive_keyframe_tracks(keyframes, horizon_s=5.0):
    """The helper with a one-keyframe object present only at its own keyframe step (not at every step)."""
    tracks = keyframes_module.tracks_from_keyframes(keyframes, horizon_s)
    seen = {}
    for j, frame in enumerate(keyframes[: int(horizon_s / 0.5) + 1]):
        for obj in frame:
            seen.setdefault(obj.track_id, []).append(j)
    for t in tracks:
        if len(seen[t.track_id]) == 1:
            keep = np.zeros(len(t.poses), dtype=bool)
            keep[5 * seen[t.track_id][0]] = True
            t.poses[~keep] = np.nan
            t.velocities[~keep] = np.nan
    return tracks


def _heading_not_unwrapped(keyframes, horizon_s=5.0):
    """The helper with headings interpolated on their raw [-pi, pi] values (no unwrap)."""
    tracks = keyframes_module.tracks_from_keyframes(keyframes, horizon_s)
    rows = {}
    for j, frame in enumerate(keyframes[: int(horizon_s / 0.5) + 1]):
        for obj in frame:
            rows.setdefault(obj.track_id, []).append((0.5 * j, obj.heading))
    for t in tracks:
        kt, kh = np.asarray(rows[t.track_id]).T
        if len(kt) > 1:
            present = np.isfinite(t.poses[:, 2])
            t.poses[present, 2] = np.interp(np.arange(len(t.poses))[present] * 0.1, kt, kh)
    return tracks


def _size_from_last_keyframe(keyframes, horizon_s=5.0):
    """The helper with each box sized by the track's last keyframe instead of its first."""
    tracks = keyframes_module.tracks_from_keyframes(keyframes, horizon_s)
    last = {obj.track_id: obj for frame in keyframes[: int(horizon_s / 0.5) + 1] for obj in frame}
    return [dataclasses.replace(t, size=(last[t.track_id].length, last[t.track_id].width, last[t.track_id].height))
            for t in tracks]


def _geometry_with(name, tracks_fn):
    import test_pdm_golden_adapter as adapter

    original = adapter.tracks_from_keyframes
    adapter.tracks_from_keyframes = tracks_fn
    try:
        return scene_geometry(load_scenes()[name])
    finally:
        adapter.tracks_from_keyframes = original


def _without_history_states(name):
    g = scene_geometry(load_scenes()[name])
    return dataclasses.replace(g, ego=dataclasses.replace(g.ego, history_states=None))


def _yaw_rate_from_bicycle(name):
    g = scene_geometry(load_scenes()[name])
    return dataclasses.replace(g, ego=dataclasses.replace(g.ego, yaw_rate=None))


def _without_time_us(name):
    g = scene_geometry(load_scenes()[name])
    return dataclasses.replace(g, ego=dataclasses.replace(g.ego, time_us=None))


CONTROLS = {
    # cause: (scenes that must then disagree, version, key, config, geometry builder or None)
    "1 LQR textbook difference matrix": (["s01_follow_lane", "s15_hard_brake"], "v1.1", "metrics",
                                        PDMConfig(lqr=LQRConfig(jerk_regularizer="difference")), None),
    "2 v1 EP rule on v2": (["s03_hit_stopped_car", "s04_hit_cone"], "main", "metrics",
                          PDMConfig(ep_v2_rule="v1"), None),
    "3 human filter waives EP": (["s23_human_off_road", "s25_human_hits_car"], "main", "metrics_human_filter",
                                 PDMConfig(human_filter="legacy"), None),
    "4 v2 keeps tracks on the ego at t0": (["s21_cone_on_ego_t0", "s22_car_on_ego_t0"], "main", "metrics",
                                           PDMConfig(v2_drop_t0_overlaps=False), None),
    "5a reference at 8 poses": (["s01_follow_lane"], "main", "metrics", PDMConfig(reference_from_trajectory=False),
                                None),
    "5b history re-estimated from poses": (["s16_history_accel"], "main", "metrics", PDMConfig(), _without_history_states),
    "5b initial yaw rate from the bicycle model": (["s17_history_yaw"], "main", "metrics", PDMConfig(),
                                                   _yaw_rate_from_bicycle),
    "5b exact sample times instead of the devkit's int(t * 1e6)": (["s39_log_timestamp"], "main", "metrics",
                                                                  PDMConfig(), _without_time_us),
    "5c red lights on route_lane_ids": (["s10_light_off_tl_route", "s11_light_on_tl_route_only"], "main", "metrics",
                                        PDMConfig(use_tl_lane_ids=False), None),
    "5d DDC counts intersections": (["s08_ddc_in_intersection"], "main", "metrics",
                                    PDMConfig(ddc_exclude_intersections=False), None),
    "5e one-keyframe object at its keyframe only": (
        ["s27_single_keyframe"], "v1.1", "metrics", PDMConfig(),
        lambda name: _geometry_with(name, _naive_keyframe_tracks)),
    "5e heading interpolated without unwrap": (["s26_heading_wrap"], "v1.1", "metrics", PDMConfig(),
                                               lambda name: _geometry_with(name, _heading_not_unwrapped)),
    "5e box size from the last keyframe": (["s28_late_object"], "main", "metrics", PDMConfig(),
                                           lambda name: _geometry_with(name, _size_from_last_keyframe)),
}


@pytest.mark.parametrize("cause", sorted(CONTROLS))
def test_negative_control_reintroducing_a_cause_fails(cause):
    """Each deviation of issue 17, reintroduced alone, breaks the golden comparison on its scenes."""
    names, version, key, config, build = CONTROLS[cause]
    for name in names:
        assert mismatches(name, version, key) == [], f"{name} must pass before the control means anything"
        geometry = build(name) if build is not None else None
        assert mismatches(name, version, key, config=config, geometry=geometry), (cause, name)
