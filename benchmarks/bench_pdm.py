"""Throughput of the standalone PDM scorer on one core: 1,000 plans of one sim scene in one call, and one plan
per call, without and with the v2 human filter.

    python benchmarks/bench_pdm.py [--plans 1000] [--seed 3] [--repeats 3] [--single 50]

One ``score_plans`` call computes every v1.1 and v2 sub-metric at once, so "v1.1" and "v2" share a timing;
"with filter" adds the human plan (the expert's), which costs one more simulated and scored plan per call.
Prints plans/s (best of the repeats, one thread), the time per stage, and ``cat /proc/loadavg``.
``measure(geometry, intent, plans, human_plan)`` is the reusable part (the official side lives with the
oracle runner, tools/navsim_oracle/). For scale, the official devkit scores about 35-42 plans/s/core one plan
per call and 150-270 with all plans in one simulator call (v1.1).
Falls back to the hand-built straight-road scene (with traffic) when vega_hf.sim is not available.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # one core: set before numpy loads its BLAS

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def sim_scene(seed: int):
    """(geometry, intent, description) of one sim scene, or the hand-built fallback."""
    try:
        try:
            from vega_hf.sim import generate_scene
        except ImportError:
            from vega_hf.sim.scene import generate_scene

        scene = generate_scene(seed)
        return scene.geometry, "default", f"sim scene seed={seed} ({len(scene.geometry.objects)} objects)"
    except ImportError:
        from vega_hf.eval.testing import object_track, straight_road

        objs = [object_track(f"car{i}", "vehicle", 12.0 + 9.0 * i, 3.5 * (i % 3), speed=6.0) for i in range(10)]
        objs.append(object_track("cone", "traffic_cone", 70.0, -1.4, size=(0.5, 0.5, 0.8)))
        return (straight_road(objects=objs, intersection_at=45.0, red_light=True), "default",
                "hand-built straight road (vega_hf.sim not available)")


def make_plans(reference: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Plans around the reference: speed scaled 0.3-1.5x, lateral offsets up to +-3 m, pose noise."""
    scale = rng.uniform(0.3, 1.5, (n, 1, 1))
    plans = np.repeat(reference[None], n, 0).copy()
    plans[..., :2] *= scale
    t = np.arange(1, 9) / 8.0
    plans[..., 1] += rng.uniform(-3, 3, (n, 1)) * t
    plans += rng.normal(0, 0.05, plans.shape) * np.array([1.0, 1.0, 0.01])
    return plans


def measure(geometry, intent: str, plans: np.ndarray, human_plan=None, repeats: int = 3, single: int = 50) -> dict:
    """plans/s of our scorer: ``batch`` (all plans in one call, best of ``repeats``) and ``single`` (one plan
    per call over the first ``single`` plans), by wall clock and by process CPU time (``*_cpu``: plans per
    CPU second, which a machine shared with other jobs disturbs less)."""
    from vega_hf.eval.pdm import score_plans
    from vega_hf.eval.scene import prepare_scene

    prim = prepare_scene(geometry, intent)
    score_plans(plans[:8], prim, human_plan=human_plan)  # warm-up
    best, best_cpu = float("inf"), float("inf")
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        res = score_plans(plans, prim, human_plan=human_plan)
        best = min(best, time.perf_counter() - start)
        best_cpu = min(best_cpu, time.process_time() - start_cpu)
    n_single = max(1, min(single, len(plans)))
    start, start_cpu = time.perf_counter(), time.process_time()
    for plan in plans[:n_single]:
        score_plans(plan, prim, human_plan=human_plan)
    wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    return {"batch": len(plans) / best, "batch_cpu": len(plans) / best_cpu, "single": n_single / wall,
            "single_cpu": n_single / cpu, "result": res}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plans", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--single", type=int, default=50, help="plans scored one per call for comparison")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from vega_hf.eval.metrics import EgoGeometry, ego_areas, no_at_fault_collision, time_to_collision
    from vega_hf.eval.scene import prepare_scene
    from vega_hf.eval.tracking import simulate_plans

    geometry, intent, what = sim_scene(args.seed)
    prim = prepare_scene(geometry, intent)
    reference = prim.reference_plan if prim.reference_plan is not None else np.zeros((8, 3))
    plans = make_plans(reference, args.plans, np.random.default_rng(0))
    rows = {"no filter": measure(geometry, intent, plans, None, args.repeats, args.single),
            "with filter": measure(geometry, intent, plans, reference, args.repeats, args.single)}
    # Stage split (one run): simulation, ego areas, NC + TTC, the rest.
    t0 = time.perf_counter()
    states = simulate_plans(plans, geometry.ego, geometry.ego_parameters)
    t1 = time.perf_counter()
    ego = EgoGeometry.from_states(states, geometry.ego_parameters)
    areas = ego_areas(ego, prim)
    t2 = time.perf_counter()
    no_at_fault_collision(ego, areas, prim)
    time_to_collision(ego, areas, prim, (40, 31), geometry.dt)
    t3 = time.perf_counter()

    print(f"scene: {what}")
    print(f"| scorer (v1.1 and v2 in one call) | batch of {args.plans:,}: plans/s (per CPU s) "
          "| one plan per call: plans/s (per CPU s) |")
    print("|---|---|---|")
    for name, row in rows.items():
        print(f"| ours, {name} | {row['batch']:.0f} ({row['batch_cpu']:.0f}) "
              f"| {row['single']:.0f} ({row['single_cpu']:.0f}) |")
    print(f"stages (a separate run): simulate {t1 - t0:.3f} s, ego areas {t2 - t1:.3f} s, "
          f"NC + TTC {t3 - t2:.3f} s (the rest: DAC, DDC, TLC, EP, LK, comfort)")
    res = rows["no filter"]["result"]
    print(f"mean PDMS {res.pdms.mean():.3f}, EPDMS {res.epdms.mean():.3f}, NC==0: {(res.nc == 0).mean():.1%}, "
          f"DAC==0: {(res.dac == 0).mean():.1%}")
    try:
        with open("/proc/loadavg") as f:
            print(f"load average: {f.read().strip()}")
    except OSError:
        pass


if __name__ == "__main__":
    main()
