"""``vega-hf evaluate``: plan and score a dataset split, write per-example CSV + summary JSON / Markdown.

    vega-hf evaluate --pipeline DIR --dataset sim --split test [--num-trajectories N --select pdm]

Methods in the table: ``expert`` (the ground-truth future, the upper bound), ``constant_velocity``, and with
``--pipeline``: ``vega`` (the example's instruction) and ``vega_default_instruction`` (the default
instruction instead, to show what the instruction adds). ``--select pdm`` picks the best of N plans by the
PDM scorer (an oracle that reads the scene geometry; reported as best-of-N).

``--dataset`` is ``sim`` (InstructScene-Sim, generated locally; ``--sim-config`` picks its size) or a local
folder written by ``datasets.save_to_disk`` / holding data files of the example schema.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from ..eval.baselines import PipelinePlanner, constant_velocity_planner, expert_planner
from ..eval.pdm import METRIC_COLUMNS, PDMConfig
from ..eval.runner import SELECTIONS, EvalConfig, Method, evaluate
from ..eval.tables import summary_to_markdown, write_results

logger = logging.getLogger(__name__)
BASELINES = ("expert", "constant_velocity", "default_instruction")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pipeline", default=None, help="VegaPipeline folder (omit to run the baselines only)")
    parser.add_argument("--dataset", default="sim", help="'sim' or a local dataset folder")
    parser.add_argument("--split", default="test")
    parser.add_argument("--sim-config", default="small", help="InstructScene-Sim builder config for --dataset sim")
    parser.add_argument("--max-examples", type=int, default=None)
    parser.add_argument("--num-trajectories", type=int, default=None,
                        help="plans sampled per example (N; default: the pipeline's own setting, else 1)")
    parser.add_argument("--select", choices=SELECTIONS, default="first",
                        help="'first': the pipeline's choice or plan 0; 'pdm': best of N by the PDM scorer")
    parser.add_argument("--select-metric", choices=METRIC_COLUMNS, default="pdms")
    parser.add_argument("--baselines", default=",".join(BASELINES),
                        help=f"comma-separated subset of {BASELINES} ('' for none)")
    parser.add_argument("--missing-ec", choices=("exclude", "one"), default="exclude",
                        help="EPDMS without a previous frame: drop EC (/14) or count it as 1")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default=None, help="torch device for the pipeline (default: cuda if available)")
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16", "float16"))
    parser.add_argument("--output", default="outputs/evaluate", help="folder for per_example.csv / summary.*")
    parser.add_argument("--no-progress", action="store_true")


def load_examples(dataset: str, split: str, sim_config: str = "small", max_examples: int | None = None):
    """Rows of the example schema: the sim's split, or a local ``save_to_disk`` / data-files folder."""
    if dataset == "sim":
        try:
            from ..sim.dataset import InstructSceneSim
        except ImportError as err:  # pragma: no cover - depends on the sim package being present
            raise ValueError(f"dataset: 'sim' needs vega_hf.sim.dataset.InstructSceneSim ({err})") from err
        builder = InstructSceneSim(config_name=sim_config)
        builder.download_and_prepare()
        ds = builder.as_dataset(split=split)
    else:
        import datasets

        path = Path(dataset)
        if not path.exists():
            raise ValueError(f"dataset: expected 'sim' or an existing folder, got {dataset!r}")
        try:
            ds = datasets.load_from_disk(str(path))
            if isinstance(ds, datasets.DatasetDict):
                if split not in ds:
                    raise ValueError(f"split: {dataset!r} has splits {sorted(ds)}, got {split!r}")
                ds = ds[split]
        except FileNotFoundError:
            ds = datasets.load_dataset(str(path), split=split)
    if max_examples is not None:
        ds = ds.select(range(min(max_examples, len(ds))))
    return ds


def build_methods(args, pipe=None) -> list[Method]:
    wanted = [b for b in args.baselines.split(",") if b]
    unknown = [b for b in wanted if b not in BASELINES]
    if unknown:
        raise ValueError(f"baselines: expected a subset of {BASELINES}, got {unknown}")
    methods = []
    if "expert" in wanted:
        methods.append(Method("expert", expert_planner, description="ground-truth future (upper bound)"))
    if "constant_velocity" in wanted:
        methods.append(Method("constant_velocity", constant_velocity_planner,
                              description="current speed, straight ahead"))
    if pipe is not None:
        planner = PipelinePlanner(pipe, seed=args.seed)
        methods.append(Method("vega", planner, "given", args.num_trajectories, "the example's instruction"))
        if "default_instruction" in wanted:
            methods.append(Method("vega_default_instruction", planner, "default", args.num_trajectories,
                                  "the default instruction in place of the real one"))
    return methods


def _load_pipeline(path: str, device: str | None, dtype: str):
    import torch

    from ..pipelines.vega.pipeline_vega import VegaPipeline

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    pipe = VegaPipeline.from_pretrained(path, dtype=getattr(torch, dtype))
    return pipe.to(device)


def main(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.num_trajectories is not None and args.num_trajectories < 1:
        raise ValueError(f"--num-trajectories: expected >= 1, got {args.num_trajectories}")
    pipe = _load_pipeline(args.pipeline, args.device, args.dtype) if args.pipeline else None
    if args.num_trajectories is None:  # the folder's planning setting (e.g. N plans and a consensus choice)
        args.num_trajectories = pipe.sampling_defaults["num_trajectories"] if pipe is not None else 1
    if pipe is not None and args.no_progress:
        pipe.set_progress_bar_config(disable=True)  # the per-call denoising bars too
    methods = build_methods(args, pipe)
    if not methods:
        raise ValueError("nothing to evaluate: give --pipeline or at least one of --baselines")
    examples = load_examples(args.dataset, args.split, args.sim_config, args.max_examples)
    config = EvalConfig(select=args.select, select_metric=args.select_metric, batch_size=args.batch_size,
                        pdm=PDMConfig(missing_ec=args.missing_ec), progress=not args.no_progress)
    start = time.perf_counter()
    result = evaluate(examples, methods, config)
    meta = {"dataset": args.dataset, "split": args.split, "sim_config": args.sim_config if args.dataset == "sim"
            else None, "pipeline": args.pipeline, "examples": len(examples), "num_trajectories":
            args.num_trajectories, "select": args.select, "sampling": None if pipe is None else
            {**pipe.sampling_defaults, "num_trajectories": args.num_trajectories},
            "seconds": round(time.perf_counter() - start, 1)}
    paths = write_results(args.output, result.rows, result.summary, meta)
    print(summary_to_markdown(result.summary, meta))
    print(f"wrote {paths['csv']}, {paths['json']}, {paths['markdown']}")
    return 0
