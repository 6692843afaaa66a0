"""Choose a pipeline's planning settings on a validation split of InstructScene-Sim, never on its test split.

    python recipes/tune_sampling.py --pipeline src/vega_hf/assets/vega-sim --out outputs/vega-sim/tune [--jobs 2]

The validation scenes are sim seeds 20,000,000 + i (``--scenes`` of them, default 300). That range is disjoint
from the train seeds (0 + i) and the test seeds (10,000,000 + i), so the numbers here say nothing about test.
Each grid point (a dict of VegaPipeline call settings over the paper's, see ``GRID`` or ``--grid FILE.json``)
is scored with the runner behind ``vega-hf evaluate``, with the same metrics and the same seed for every point. The table is
printed sorted by instruction following and written to ``results.json``. The pipeline itself is left as it
is: put the chosen settings into the recipe's ``export.sampling``, which is stored in the folder's
model_index.json at export.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from vega_hf.utils.io import atomic_dir, atomic_write_text
from vega_hf.pipelines.vega.input_checks import PAPER_SAMPLING

VALIDATION_SEED_START = 20_000_000
# The paper's settings first; then the guidance scales, the grid, and N plans with the consensus (medoid) choice.
GRID = [
    {},
    {"text_guidance_scale": 1.0}, {"text_guidance_scale": 2.0}, {"text_guidance_scale": 3.0},
    {"text_guidance_scale": 6.0}, {"image_guidance_scale": 1.0},
    {"text_guidance_scale": 1.0, "image_guidance_scale": 1.0}, {"text_guidance_scale": 2.0, "image_guidance_scale": 1.0},
    {"text_guidance_scale": 2.0, "num_inference_steps": 40}, {"text_guidance_scale": 2.0, "timestep_shift": 1.0},
    {"num_trajectories": 5, "select": "medoid"},
    {"num_trajectories": 5, "select": "medoid", "text_guidance_scale": 2.0},
    {"num_trajectories": 5, "select": "medoid", "text_guidance_scale": 3.0},
    {"num_trajectories": 5, "select": "medoid", "text_guidance_scale": 2.0, "image_guidance_scale": 1.0},
    {"num_trajectories": 9, "select": "medoid", "text_guidance_scale": 2.0},
    {"num_trajectories": 9, "select": "medoid", "text_guidance_scale": 3.0},
]


def validation_split(scenes: int, out: Path, sim_config: str, num_proc: int):
    """The validation scenes as a saved Dataset at ``out`` (built once, then reused)."""
    import datasets

    from vega_hf.sim.dataset import InstructSceneSim

    if (out / "dataset_info.json").is_file():
        return datasets.load_from_disk(str(out))
    builder = InstructSceneSim(config_name=sim_config, cache_dir=str(out.parent / "cache"), num_train_scenes=0,
                               num_test_scenes=scenes, test_seed_start=VALIDATION_SEED_START)
    builder.download_and_prepare(num_proc=num_proc)
    ds = builder.as_dataset(split="test")  # the builder's "test" range is moved to the validation seeds
    with atomic_dir(out) as tmp:  # never a half-written split at ``out``
        ds.save_to_disk(str(tmp))
    return datasets.load_from_disk(str(out))


def first_plan(scene, plans) -> int:
    """``select`` that keeps plan 0 (N plans and no choice), whatever the folder's own ``select``."""
    return 0


def score(job: tuple) -> dict:
    """One grid point -> {"settings", "followed", "all", "speed", "turn", "lane_change", "pdms", "l2_4s"}.

    The point's settings are applied over the paper's (PAPER_SAMPLING), never over the folder's own defaults,
    so a row means the same whichever folder is tuned."""
    pipeline, data, settings, seed, threads = job
    import torch

    if threads is not None:  # a pool worker's share of the cores; None: the caller's own setting, left as it is
        torch.set_num_threads(threads)
    import datasets

    from vega_hf.eval.baselines import PipelinePlanner
    from vega_hf.eval.runner import EvalConfig, Method, evaluate
    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    pipe = VegaPipeline.from_pretrained(pipeline)
    pipe.set_progress_bar_config(disable=True)
    kwargs = {**PAPER_SAMPLING, **settings}
    n = kwargs.pop("num_trajectories")
    kwargs["select"] = kwargs["select"] or first_plan  # None would mean "the folder's select"
    method = Method("vega", PipelinePlanner(pipe, seed=seed, **kwargs), "given", n, "validation")
    summary = evaluate(datasets.load_from_disk(data), [method], EvalConfig(progress=False)).summary["vega"]
    ins = summary["instruction"]
    return {"settings": settings, **{k: ins[k] for k in ("followed", "all", "speed", "turn", "lane_change")},
            "n_followed": ins["n_followed"], "pdms": summary["pdm"]["pdms"], "l2_4s": summary["open_loop"]["l2_4s"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pipeline", required=True, help="VegaPipeline folder")
    parser.add_argument("--out", required=True, help="work folder (validation split, results.json)")
    parser.add_argument("--scenes", type=int, default=300, help="validation scenes (default 300)")
    parser.add_argument("--sim-config", default="default", help="InstructScene-Sim builder config (image size)")
    parser.add_argument("--grid", default=None, help="JSON file: a list of settings dicts (default: GRID)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed, the same for every grid point")
    parser.add_argument("--jobs", type=int, default=1, help="grid points scored at once (one process each)")
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.jobs < 1:
        parser.error("--scenes and --jobs must be >= 1")
    grid = json.loads(Path(args.grid).read_text()) if args.grid else GRID
    if not isinstance(grid, list) or not all(isinstance(g, dict) for g in grid):
        parser.error("--grid: expected a JSON list of settings dicts")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    val = validation_split(args.scenes, out / "validation", args.sim_config, num_proc=args.jobs)
    print(f"validation split: {len(val)} examples from {args.scenes} scenes (seeds {VALIDATION_SEED_START}+)")
    threads = max(1, (os.cpu_count() or 1) // args.jobs) if args.jobs > 1 else None
    jobs = [(args.pipeline, str(out / "validation"), g, args.seed, threads) for g in grid]
    if args.jobs == 1:
        results = [score(job) for job in jobs]
    else:
        with ProcessPoolExecutor(args.jobs) as pool:
            results = list(pool.map(score, jobs))
    atomic_write_text(out / "results.json", json.dumps({
        "pipeline": args.pipeline, "scenes": args.scenes, "examples": len(val), "seed_start": VALIDATION_SEED_START,
        "results": results}, indent=2) + "\n")
    print("| settings | followed | all axes | speed | turn | lane change | PDMS | L2 @ 4 s |\n|---|---|---|---|---|---|---|---|")
    for r in sorted(results, key=lambda r: -r["followed"]):
        print(f"| {json.dumps(r['settings']) if r['settings'] else 'the paper'} | {100 * r['followed']:.1f} | "
              f"{100 * r['all']:.1f} | {100 * r['speed']:.1f} | {100 * r['turn']:.1f} | {100 * r['lane_change']:.1f} | "
              f"{100 * r['pdms']:.1f} | {r['l2_4s']:.2f} |")
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
