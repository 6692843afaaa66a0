"""Timing of the OFFICIAL scorer on the oracle scenes (imported by run_oracle.py --bench, devkit venv only).

Two figures per navsim version, one thread (run_oracle.py sets OMP / MKL / OPENBLAS threads to 1):
- one call: the devkit's ``pdm_score`` per plan (what ``run_pdm_score`` does per token: PDM-Closed's
  reference and the plan simulated and scored together); on main with the non-reactive
  ``LogReplayTrafficAgents``, with and without ``human_penalty_filter`` (the filter simulates and scores the
  human plan in every call).
- batch: every plan of a scene in ONE ``PDMSimulator.simulate_proposals`` + ``PDMScorer.score_proposals``
  call next to the reference (how PDM-Closed scores its proposals). The devkit has no batched human filter;
  "batch + filter" adds one human simulation + scoring per scene, the filter's own cost in a batch.
Metric-cache building is excluded from both (it is done once per scene in the devkit, by metric caching).
"""

from __future__ import annotations

import json
import os
import time

import numpy as np


def _loadavg():
    try:
        with open("/proc/loadavg") as f:
            return f.read().strip()
    except OSError:
        return "n/a"


class _Clock:
    """Wall-clock and process-CPU seconds since construction (CPU time is less disturbed by other jobs)."""

    def __init__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def stop(self):
        return np.array([time.perf_counter() - self.wall, time.process_time() - self.cpu])


def _one_call(runner, scene, plans, human_filter):
    """(wall, CPU) seconds for scoring ``plans`` one pdm_score call each (metric cache built beforehand)."""
    ro = runner
    cache = ro.build_metric_cache(scene)[0]  # reusable: main's pdm_score re-sets the same replayed tracks
    sim = ro.PDMSimulator(ro.SAMPLING)
    if ro.VERSION == "v1.1":
        scorer = ro.PDMScorer(ro.SAMPLING)
        clock = _Clock()
        for poses in plans:
            ro.pdm_score_module.pdm_score(cache, ro.trajectory(poses), ro.SAMPLING, sim, scorer)
        return clock.stop()
    scorer = ro.PDMScorer(ro.SAMPLING, ro.PDMScorerConfig(human_penalty_filter=human_filter))
    policy = ro.LogReplayTrafficAgents(ro.SAMPLING)
    clock = _Clock()
    for poses in plans:
        ro.pdm_score_module.pdm_score(cache, ro.trajectory(poses), ro.SAMPLING, sim, scorer, policy)
    return clock.stop()


def _batch(runner, scene, plans, human_filter):
    """(wall, CPU) seconds for scoring all ``plans`` in one simulate + score call (plus the human's, with the filter)."""
    ro, pm = runner, runner.pdm_score_module
    cache = ro.build_metric_cache(scene)[0]
    sim = ro.PDMSimulator(ro.SAMPLING)
    ego = cache.ego_state
    clock = _Clock()
    ref = pm.get_trajectory_as_array(cache.trajectory, ro.SAMPLING, ego.time_point)
    states = [ref] + [pm.get_trajectory_as_array(pm.transform_trajectory(ro.trajectory(p), ego), ro.SAMPLING,
                                                 ego.time_point) for p in plans]
    simulated = sim.simulate_proposals(np.stack(states), ego)
    if ro.VERSION == "v1.1":
        scorer = ro.PDMScorer(ro.SAMPLING)
        scorer.score_proposals(simulated, cache.observation, cache.centerline, cache.route_lane_ids,
                               cache.drivable_area_map)
        return clock.stop()
    scorer = ro.PDMScorer(ro.SAMPLING, ro.PDMScorerConfig(human_penalty_filter=human_filter))
    policy = ro.LogReplayTrafficAgents(ro.SAMPLING)
    tracks = policy.simulate_environment(simulated[1], cache)  # log replay: the same for every plan
    scorer.score_proposals(simulated, cache.observation, cache.centerline, cache.route_lane_ids,
                           cache.drivable_area_map, cache.map_parameters, tracks, cache.past_human_trajectory)
    if human_filter:
        human = pm.transform_trajectory(cache.human_trajectory, ego)
        human_states = sim.simulate_proposals(
            pm.get_trajectory_as_array(human, ro.SAMPLING, ego.time_point)[None], ego)
        human_tracks = policy.simulate_environment(human_states[0], cache)
        scorer.score_proposals(human_states, cache.observation, cache.centerline, cache.route_lane_ids,
                               cache.drivable_area_map, cache.map_parameters, human_tracks)
    return clock.stop()


def run(scenes, args, runner):
    """Time the official scorer on the scenes named in ``args.plans_file`` and write ``args.bench_out``."""
    data = np.load(args.plans_file, allow_pickle=False)
    names = [str(n) for n in data["scenes"]]
    plans = data["plans"]  # (S, N, 8, 3)
    n_single = int(data["n_single"]) if "n_single" in data else min(50, plans.shape[1])
    by_name = {s["name"]: s for s in scenes}
    filters = (False,) if runner.VERSION == "v1.1" else (False, True)
    out = {"version": runner.versions(), "loadavg_before": _loadavg(), "threads": os.environ.get("OMP_NUM_THREADS"),
           "scenes": names, "plans_per_scene": int(plans.shape[1]), "single_plans_per_scene": n_single,
           "rows": []}
    for human_filter in filters:
        single_s, batch_s = np.zeros(2), np.zeros(2)
        for name, scene_plans in zip(names, plans):
            single_s += _one_call(runner, by_name[name], scene_plans[:n_single], human_filter)
            runs = [_batch(runner, by_name[name], scene_plans, human_filter) for _ in range(2)]
            batch_s += np.min(runs, axis=0)  # best wall and best CPU of the repeats
        one, batch = n_single * len(names) / single_s, plans.shape[1] * len(names) / batch_s
        row = {"navsim": runner.VERSION, "human_filter": human_filter,
               "one_call_plans_per_s": one[0], "batch_plans_per_s": batch[0],
               "one_call_plans_per_cpu_s": one[1], "batch_plans_per_cpu_s": batch[1]}
        out["rows"].append(row)
        print(json.dumps(row), flush=True)
    out["loadavg_after"] = _loadavg()
    if args.bench_out:
        with open(args.bench_out, "w") as f:
            json.dump(out, f, indent=2)
            f.write("\n")
