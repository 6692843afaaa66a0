"""Our PDM scorer next to the OFFICIAL NAVSIM scorer on the same oracle scenes and plans, one core each.

    python benchmarks/bench_pdm_official.py \\
        --devkit-python /work/oracle/env-v1.1/venv/bin/python --devkit-python /work/oracle/env-main/venv/bin/python

Plans: ``--plans`` (default 1,000) perturbations of each bench scene's agent plan (speed x 0.3-1.5, lateral
drift up to +-3 m, pose noise; seeded), the same arrays for both scorers. Figures (plans/s on one thread):
- one call: one plan per call (ours: ``score_plans(plan, prepared_scene)``; official: ``pdm_score`` per plan);
- batch: all plans of a scene in one call (ours: one ``score_plans``; official: one
  ``simulate_proposals`` + ``score_proposals`` call, see tools/navsim_oracle/bench.py).
"with filter" gives the human plan (v2 human filter). Our one call computes v1.1 and v2 together, so our rows
are the same for both versions. Scene preparation (``prepare_scene``; the devkit's metric cache) is excluded.
Without ``--devkit-python`` only our figures are printed. Target (issue 17): ours >= 4x the official batch.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # one core: set before numpy loads its BLAS

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RUNNER = ROOT / "tools" / "navsim_oracle" / "run_oracle.py"
SCENES = ROOT / "tests" / "fixtures" / "navsim_oracle" / "scenes.json"
BENCH_SCENES = ("s01_follow_lane", "s03_hit_stopped_car", "s09_red_light_run", "s33_utm_coords")


def loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().strip()
    except OSError:
        return "n/a"


def make_plans(plan: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 8, 3) plans around ``plan`` (8, 3): speed scaled 0.3-1.5x, lateral drift up to +-3 m, noise."""
    plans = np.repeat(np.asarray(plan, dtype=np.float64)[None], n, 0)
    plans[..., :2] *= rng.uniform(0.3, 1.5, (n, 1, 1))
    plans[..., 1] += rng.uniform(-3, 3, (n, 1)) * (np.arange(1, 9) / 8.0)
    return plans + rng.normal(0, 0.05, plans.shape) * np.array([1.0, 1.0, 0.01])


def ours(scenes, names, plans, n_single, repeats):
    """Our plans/s rows: one call and batch, without and with the human filter."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_pdm_golden_adapter import previous_states, scene_geometry

    from vega_hf.eval.pdm import score_plans
    from vega_hf.eval.scene import prepare_scene

    prepared = []
    for name in names:
        scene = scenes[name]
        prepared.append((prepare_scene(scene_geometry(scene)), previous_states(scene), np.asarray(scene["human_plan"])))
    def clock():
        return np.array([time.perf_counter(), time.process_time()])

    rows = []
    for human_filter in (False, True):
        single, batch = np.zeros(2), np.zeros(2)  # (wall, CPU) seconds
        for (prim, prev, human), scene_plans in zip(prepared, plans):
            kw = {"previous_states": prev, "human_plan": human if human_filter else None}
            score_plans(scene_plans[:4], prim, **kw)  # warm-up
            start = clock()
            for p in scene_plans[:n_single]:
                score_plans(p[None], prim, **kw)
            single += clock() - start
            runs = []
            for _ in range(repeats):
                start = clock()
                score_plans(scene_plans, prim, **kw)
                runs.append(clock() - start)
            batch += np.min(runs, axis=0)
        one, many = n_single * len(names) / single, plans.shape[1] * len(names) / batch
        rows.append({"scorer": "vega_hf (v1.1 + v2)", "human_filter": human_filter,
                     "one_call_plans_per_s": one[0], "batch_plans_per_s": many[0],
                     "one_call_plans_per_cpu_s": one[1], "batch_plans_per_cpu_s": many[1]})
    return rows


def official(python: str, names, plans, n_single, workdir: Path, index: int):
    """The runner's rows for one devkit interpreter (its navsim version is detected there)."""
    plans_file, out = workdir / f"plans{index}.npz", workdir / f"official{index}.json"
    np.savez(plans_file, plans=plans, scenes=np.asarray(names), n_single=n_single)
    cmd = [python, str(RUNNER), "--bench", "--scenes", str(SCENES), "--plans-file", str(plans_file),
           "--bench-out", str(out), "--only", *names]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    data = json.loads(out.read_text())
    keys = ("human_filter", "one_call_plans_per_s", "batch_plans_per_s", "one_call_plans_per_cpu_s",
            "batch_plans_per_cpu_s")
    return [{"scorer": f"official navsim {r['navsim']}", **{k: r[k] for k in keys}} for r in data["rows"]], data


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devkit-python", action="append", default=[], help="a devkit venv's python (repeat)")
    parser.add_argument("--plans", type=int, default=1000, help="plans per scene for the batch figure")
    parser.add_argument("--single", type=int, default=50, help="plans per scene scored one per call")
    parser.add_argument("--scenes", nargs="*", default=list(BENCH_SCENES))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="also write the rows here")
    args = parser.parse_args()
    if args.plans < 1 or not 1 <= args.single <= args.plans:
        parser.error("--plans must be >= 1 and 1 <= --single <= --plans")
    with open(SCENES) as f:
        scenes = {s["name"]: s for s in json.load(f)["scenes"]}
    unknown = [n for n in args.scenes if n not in scenes]
    if unknown:
        parser.error(f"--scenes: unknown {unknown}")
    rng = np.random.default_rng(0)
    plans = np.stack([make_plans(next(iter(scenes[n]["plans"].values())), args.plans, rng) for n in args.scenes])
    print(f"scenes {', '.join(args.scenes)}; {args.plans} plans each (batch), {args.single} one per call")
    print(f"loadavg before: {loadavg()}")
    rows = ours(scenes, args.scenes, plans, args.single, args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        for i, python in enumerate(args.devkit_python):
            rows += official(python, args.scenes, plans, args.single, Path(tmp), i)[0]
    print(f"loadavg after:  {loadavg()}")
    print(f"{'':35s} {'plans/s (wall, one thread)':>21s} {'plans per CPU second':>21s}")
    print(f"{'scorer':28s} {'filter':6s} {'one call':>10s} {'batch':>10s} {'one call':>10s} {'batch':>10s}")
    for r in rows:
        print(f"{r['scorer']:28s} {r['human_filter']!s:6s} {r['one_call_plans_per_s']:10.1f} "
              f"{r['batch_plans_per_s']:10.1f} {r['one_call_plans_per_cpu_s']:10.1f} "
              f"{r['batch_plans_per_cpu_s']:10.1f}")
    for r in rows:
        if r["scorer"].startswith("vega_hf"):
            for o in rows:
                if o["scorer"].startswith("official") and o["human_filter"] == r["human_filter"]:
                    print(f"batch speed-up vs {o['scorer']} (filter={r['human_filter']}): "
                          f"{r['batch_plans_per_s'] / o['batch_plans_per_s']:.1f}x wall, "
                          f"{r['batch_plans_per_cpu_s'] / o['batch_plans_per_cpu_s']:.1f}x CPU (target >= 4x)")
    if args.json:
        Path(args.json).write_text(json.dumps({"loadavg": loadavg(), "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
