"""Score the hand-made scenes with the OFFICIAL NAVSIM scorer and record every sub-metric and simulated state.

Run with a devkit virtualenv's python (navsim v1.1 or navsim main + nuplan-devkit v1.2, see README.md):

    $VENV/bin/python tools/navsim_oracle/run_oracle.py --scenes tests/fixtures/navsim_oracle/scenes.json \
        --out tests/fixtures/navsim_oracle/results_main.json
    $VENV/bin/python tools/navsim_oracle/run_oracle.py --bench --plans-file /tmp/plans.npz --bench-out /tmp/b.json

Scoring (nothing re-implemented): v1.1 ``navsim.evaluate.pdm_score.pdm_score`` once per plan (the plan with
PDM-Closed's reference in one scorer call, as ``run_pdm_score`` does). main: ``pdm_score`` with the
non-reactive ``LogReplayTrafficAgents`` and ``PDMScorerConfig(human_penalty_filter=False / True)``; EC from
the devkit's ``SceneAggregator`` on this frame's and the previous frame's simulated plans, EPDMS from
``run_pdm_score.compute_final_scores``. The previous frame (t0 - 0.5 s, ego state = history row 2) is
simulated with the devkit's ``transform_trajectory`` / ``get_trajectory_as_array`` / ``PDMSimulator`` (its
simulated plan depends on nothing else).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"  # one core, set before numpy loads its BLAS

import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
warnings.filterwarnings("ignore")

import devkit_scene as ds
from navsim.common.dataclasses import Trajectory
from navsim.evaluate import pdm_score as pdm_score_module
from navsim.planning.metric_caching.metric_cache_processor import MetricCacheProcessor
from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer, PDMScorerConfig
from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

try:  # navsim main (2.x)
    from navsim.traffic_agents_policies.log_replay_traffic_agents import LogReplayTrafficAgents
    VERSION = "main"
except ImportError:  # navsim v1.1
    LogReplayTrafficAgents = None
    VERSION = "v1.1"

SAMPLING = TrajectorySampling(num_poses=40, interval_length=0.1)
PLAN_SAMPLING = TrajectorySampling(time_horizon=4.0, interval_length=0.5)


class RecordingSimulator(PDMSimulator):
    """The devkit's simulator, keeping what each ``simulate_proposals`` call returned."""

    def __init__(self, sampling):
        super().__init__(sampling)
        self.calls = []

    def simulate_proposals(self, states, initial_ego_state):
        out = super().simulate_proposals(states, initial_ego_state)
        self.calls.append(out.copy())
        return out


def trajectory(poses):
    """8 poses at 0.5 s (ego frame) as the devkit's ``Trajectory``."""
    return Trajectory(poses=np.asarray(poses, dtype=np.float64), trajectory_sampling=PLAN_SAMPLING)


def _v11_observation(scenario):
    """v1.1's observation (51 steps) and the 10 Hz tracks it was built from (v1.1 keeps no copy of them)."""
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_observation import PDMObservation

    proc = MetricCacheProcessor(cache_path=None, force_feature_computation=False)
    captured = []
    original = PDMObservation.update_detections_tracks

    def capture(self, detection_tracks, *a, **kw):  # only records the argument, then runs the devkit's code
        captured.append(detection_tracks)
        return original(self, detection_tracks, *a, **kw)

    PDMObservation.update_detections_tracks = capture
    try:
        observation = proc._interpolate_gt_observation(scenario)
    finally:
        PDMObservation.update_detections_tracks = original
    return observation, captured[0]


def build_metric_cache(scene):
    """(metric cache, observation, 10 Hz tracks) of one scene for the installed navsim version."""
    from navsim.planning.metric_caching.metric_cache import MetricCache

    ds.check_sample_times(scene)
    ego = ds.initial_ego_state(scene)
    scenario = ds.StandInScenario(scene)
    common = {"trajectory": ds.pdm_closed_trajectory(scene, ego), "ego_state": ego,
              "centerline": ds.centerline_path(scene), "route_lane_ids": list(scene["route_lane_ids"]),
              "drivable_area_map": ds.drivable_map(scene, ego)}
    if VERSION == "v1.1":
        observation, tracks = _v11_observation(scenario)
        return MetricCache(file_path=None, observation=observation, **common), observation, tracks
    from navsim.common.enums import SceneFrameType
    from navsim.planning.metric_caching.metric_cache import MapParameters

    proc = MetricCacheProcessor(cache_path=None, force_feature_computation=False, proposal_sampling=SAMPLING)
    tracks = proc._interpolate_gt_observation(scenario)
    lights = proc._interpolate_traffic_light_status(scenario)
    observation = proc._build_pdm_observation(tracks, lights, ds.red_light_lane_dict(scene))
    cache = MetricCache(
        file_path=None, log_name="oracle", timepoint=ego.time_point, scene_type=SceneFrameType.ORIGINAL,
        human_trajectory=trajectory(scene["human_plan"]), past_human_trajectory=ds.history_trajectory(scene),
        observation=observation, past_detections_tracks=[],
        current_tracked_objects=[scenario.get_tracked_objects_at_iteration(0)],
        future_tracked_objects=tracks[1:], map_parameters=MapParameters("", "", "oracle-stand-in"), **common)
    return cache, observation, tracks


def red_lights_record(observation, steps):
    """Per 10 Hz step, the red-light tokens of the observation (main)."""
    out = []
    for k in range(steps):
        out.append(sorted(t for t in observation[k].tokens if t.startswith(observation.red_light_token)))
    return out


def score_v11(scene, poses):
    """v1.1's ``pdm_score`` of one plan: (sub-metrics, simulated plan, simulated reference)."""
    cache, _, _ = build_metric_cache(scene)
    sim, scorer = RecordingSimulator(SAMPLING), PDMScorer(SAMPLING)
    res = pdm_score_module.pdm_score(cache, trajectory(poses), SAMPLING, sim, scorer)
    states = sim.calls[-1]
    row = {"nc": res.no_at_fault_collisions, "dac": res.drivable_area_compliance, "ddc": res.driving_direction_compliance,
           "ep": res.ego_progress, "ttc": res.time_to_collision_within_bound, "c": res.comfort, "score": res.score}
    row = {k: float(v) for k, v in row.items()}
    row["progress_raw"] = float(scorer._progress_raw[1])
    row["reference_progress_raw"] = float(scorer._progress_raw[0])
    return row, states[1], states[0]


COLUMNS_V2 = {"nc": "no_at_fault_collisions", "dac": "drivable_area_compliance",
              "ddc": "driving_direction_compliance", "tlc": "traffic_light_compliance", "ep": "ego_progress",
              "ttc": "time_to_collision_within_bound", "lk": "lane_keeping", "hc": "history_comfort"}


def previous_states(scene, sim):
    """The previous frame's simulated plan (t0 - 0.5 s, from ego-history row 2)."""
    prev_ego = ds.ego_state(scene["ego_history"][2], ds.time_point(scene, -0.5))
    traj = pdm_score_module.transform_trajectory(trajectory(scene["previous_plan"]), prev_ego)
    states = pdm_score_module.get_trajectory_as_array(traj, SAMPLING, prev_ego.time_point)
    return sim.simulate_proposals(states[None], prev_ego)[0]


def score_main(scene, poses, human_filter, prev):
    """main's ``pdm_score`` of one plan (log replay), EC against ``prev`` and the final EPDMS."""
    import pandas as pd
    from navsim.planning.script.run_pdm_score import compute_final_scores
    from navsim.planning.simulation.planner.pdm_planner.scoring.scene_aggregator import SceneAggregator

    cache, _, _ = build_metric_cache(scene)
    sim = RecordingSimulator(SAMPLING)
    scorer = PDMScorer(SAMPLING, PDMScorerConfig(human_penalty_filter=human_filter))
    row, states = pdm_score_module.pdm_score(cache, trajectory(poses), SAMPLING, sim, scorer,
                                             LogReplayTrafficAgents(SAMPLING))
    out = {k: float(row[c].iloc[0]) for k, c in COLUMNS_V2.items()}
    out["score_without_ec"] = float(row["pdm_score"].iloc[0])
    frames = pd.DataFrame({"token": ["now", "previous"], "ego_simulated_states": [states, prev],
                           "start_time": [cache.timepoint.time_s, cache.timepoint.time_s - 0.5]}).set_index("token")
    agg = SceneAggregator(now_frame="now", previous_frame="previous", score_df=frames, proposal_sampling=SAMPLING)
    ec = float(agg.aggregate_scores(one_stage_only=True)["two_frame_extended_comfort"].iloc[0])
    row = row.copy()
    row["two_frame_extended_comfort"] = ec
    row["token"] = "now"
    final = compute_final_scores(row)
    out["ec"] = ec
    out["score"] = float(final["score"].iloc[0])
    if not human_filter:  # with the filter, the scorer's last call was the human's
        out["progress_raw"] = float(scorer._progress_raw[1])
        out["reference_progress_raw"] = float(scorer._progress_raw[0])
    extra = {"reference": sim.calls[0][0]}
    if human_filter:
        extra["human"] = sim.calls[1][0]
    return out, states, extra


def score_scene(scene):
    """Every plan of one scene: sub-metrics and simulated states (global frame, devkit StateIndex layout)."""
    rec = {"plans": {}}
    _, observation, tracks = build_metric_cache(scene)
    if VERSION == "v1.1":
        rec["observation"] = ds.observation_record(tracks)
        for name, poses in scene["plans"].items():
            row, states, ref_states = score_v11(scene, poses)
            rec["plans"][name] = {"metrics": row, "states": states.tolist()}
            rec["reference_states"] = ref_states.tolist()
        return rec
    sim = RecordingSimulator(SAMPLING)
    prev = previous_states(scene, sim)
    rec["previous_states"] = prev.tolist()
    rec["observation"] = ds.observation_record(tracks)
    rec["red_lights"] = red_lights_record(observation, len(tracks))
    for name, poses in scene["plans"].items():
        plain, states, extra = score_main(scene, poses, False, prev)
        filtered, states_f, extra_f = score_main(scene, poses, True, prev)
        assert np.array_equal(states, states_f)
        rec["plans"][name] = {"metrics": plain, "metrics_human_filter": filtered, "states": states.tolist()}
        rec["reference_states"] = extra["reference"].tolist()
        rec["human_states"] = extra_f["human"].tolist()
    return rec


def rounded(obj, digits=9):
    """Floats rounded to ``digits`` decimals (far below the tests' 1e-6), NaN / inf kept."""
    if isinstance(obj, float):
        return obj if not np.isfinite(obj) else round(obj, digits) + 0.0
    if isinstance(obj, list):
        return [rounded(v, digits) for v in obj]
    if isinstance(obj, dict):
        return {k: rounded(v, digits) for k, v in obj.items()}
    return obj


def versions():
    import importlib.metadata as md

    out = {"navsim": VERSION}
    for dist in ("navsim", "nuplan-devkit", "numpy", "shapely", "scipy"):
        try:
            out[dist + "_version"] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="tests/fixtures/navsim_oracle/scenes.json")
    ap.add_argument("--out", help="results JSON (default: print a summary only)")
    ap.add_argument("--only", nargs="*", help="scene names to run")
    ap.add_argument("--bench", action="store_true", help="time the official scorer (see bench.py)")
    ap.add_argument("--plans-file", help="--bench: npz with 'plans' (N, 8, 3) and 'scenes' (names)")
    ap.add_argument("--bench-out", help="--bench: timings JSON")
    ap.add_argument("--commit", default="", help="navsim commit, recorded in the results")
    ap.add_argument("--nuplan-commit", default="", help="nuplan-devkit commit, recorded in the results")
    args = ap.parse_args()
    with open(args.scenes) as f:
        scenes = json.load(f)["scenes"]
    if args.only:
        scenes = [s for s in scenes if s["name"] in args.only]
    if args.bench:
        import bench

        bench.run(scenes, args, sys.modules[__name__])
        return
    results = {"version": versions(), "navsim_commit": args.commit, "nuplan_devkit_commit": args.nuplan_commit,
               "recorded_by": "tools/navsim_oracle/run_oracle.py", "scenes": {}}
    start = time.perf_counter()
    for scene in scenes:
        rec = score_scene(scene)
        results["scenes"][scene["name"]] = rec
        summary = {n: {k: round(v, 4) for k, v in p["metrics"].items() if k in ("nc", "dac", "ddc", "tlc", "ep",
                                                                                 "ttc", "c", "lk", "hc", "ec",
                                                                                 "score")}
                   for n, p in rec["plans"].items()}
        print(scene["name"], json.dumps(summary), flush=True)
    print(f"{len(scenes)} scenes in {time.perf_counter() - start:.1f} s ({VERSION})")
    if args.out:
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:  # 9 decimals: far below the tests' 1e-6 tolerance, half the file size
            json.dump(rounded(results), f, separators=(",", ":"))
            f.write("\n")
        os.replace(tmp, args.out)
        print(f"-> {args.out} ({os.path.getsize(args.out) / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
