"""``vega-hf evaluate``: plan and score a dataset split, write per-example CSV + summary JSON / Markdown.

    vega-hf evaluate --pipeline DIR --dataset sim --split test [--num-trajectories N --select pdm]

Methods in the table: ``expert`` (the ground-truth future, the upper bound), ``constant_velocity``, and with
``--pipeline``: ``vega`` (the example's instruction) and ``vega_default_instruction`` (the default
instruction instead, to show what the instruction adds). ``--select pdm`` picks the best of N plans by the
PDM scorer (an oracle that reads the scene geometry; reported as best-of-N).

``--dataset`` is ``sim`` (InstructScene-Sim, generated locally; ``--sim-config`` picks its size) or a local
folder written by ``datasets.save_to_disk`` / holding data files of the example schema.

Resumable: each finished batch is appended to ``OUTPUT/progress.jsonl``; a run started again with the same
settings skips the batches there, and the file is removed once ``per_example.csv`` and the summary are written.
Scale-out: ``--ray-address auto --num-workers 8`` plans the batches on Ray actors (one pipeline per actor, on
``--gpus-per-worker`` GPUs, default one when the cluster has GPUs); results come back in batch order and the
noise of a batch depends only on its index, so the outputs equal a single-process run's. The pipeline folder
must be readable at the same path on every node. Without ``--ray-address`` Ray is never imported.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from tqdm.contrib.logging import logging_redirect_tqdm

from ..eval.baselines import PipelinePlanner, constant_velocity_planner, expert_planner
from ..eval.pdm import METRIC_COLUMNS, PDMConfig
from ..eval.runner import SELECTIONS, EvalConfig, Method, evaluate_resumable
from ..eval.tables import summary_to_markdown, write_results
from .ray_options import add_ray_arguments, gpus_per_worker, ray_workers

logger = logging.getLogger(__name__)
BASELINES = ("expert", "constant_velocity", "default_instruction")
PAST_ACTIONS = ("given", "none", "both")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pipeline", default=None, help="VegaPipeline folder (omit to run the baselines only)")
    parser.add_argument("--dataset", default="sim",
                        help="'sim' (InstructScene-Sim, built locally) or a local dataset folder (default sim)")
    parser.add_argument("--split", default="test", help="dataset split to evaluate (default test)")
    parser.add_argument("--sim-config", default="small", help="InstructScene-Sim builder config for --dataset sim")
    parser.add_argument("--max-examples", type=int, default=None,
                        help="evaluate only the first N examples of the split (default: all)")
    parser.add_argument("--num-trajectories", type=int, default=None,
                        help="plans sampled per example (N; default: the pipeline's own setting, else 1)")
    parser.add_argument("--select", choices=SELECTIONS, default="first",
                        help="'first': the pipeline's choice or plan 0; 'pdm': best of N by the PDM scorer")
    parser.add_argument("--select-metric", choices=METRIC_COLUMNS, default="pdms",
                        help="the PDM column --select pdm maximises (default pdms)")
    parser.add_argument("--baselines", default=",".join(BASELINES),
                        help=f"comma-separated subset of {BASELINES} ('' for none)")
    parser.add_argument("--past-actions", choices=PAST_ACTIONS, default="given",
                        help="for a model trained with interleaved past actions: 'given' (each example's past "
                             "ego deltas), 'none' (frames and instruction alone; needs a model trained with "
                             "past_actions_droppable) or 'both' (adds the row vega_no_past_actions; default given)")
    parser.add_argument("--missing-ec", choices=("exclude", "one"), default="exclude",
                        help="EPDMS without a previous frame: drop EC (/14) or count it as 1")
    parser.add_argument("--batch-size", type=int, default=8,
                        help="examples per pipeline call (default 8; also the unit of resume and of Ray tasks)")
    parser.add_argument("--seed", type=int, default=0,
                        help="noise seed; each batch's noise depends only on it and the batch index (default 0)")
    parser.add_argument("--device", default=None, help="torch device for the pipeline (default: cuda if available)")
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16", "float16"),
                        help="torch dtype the pipeline runs in (default float32)")
    parser.add_argument("--output", default="outputs/evaluate", help="folder for per_example.csv / summary.*")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (by default one bar in examples, shown only on a terminal)")
    add_ray_arguments(parser, gpus=True)

PROGRESS_FILE = "progress.jsonl"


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
    past = getattr(args, "past_actions", "given")
    if past not in PAST_ACTIONS:
        raise ValueError(f"past_actions: expected one of {PAST_ACTIONS}, got {past!r}")
    if pipe is not None:
        planner = PipelinePlanner(pipe, seed=args.seed, past_actions=past != "none")
        what = " without past actions" if past == "none" else ""
        methods.append(Method("vega", planner, "given", args.num_trajectories, f"the example's instruction{what}"))
        if "default_instruction" in wanted:
            methods.append(Method("vega_default_instruction", planner, "default", args.num_trajectories,
                                  f"the default instruction in place of the real one{what}"))
        if past == "both":
            # Its own planner: the runner seeds each planner's calls from the batch index, so this row's noise
            # does not depend on which other rows are asked for.
            methods.append(Method("vega_no_past_actions", PipelinePlanner(pipe, seed=args.seed, past_actions=False),
                                  "given", args.num_trajectories, "the example's instruction, no past actions"))
    return methods


def _load_pipeline(path: str, device: str | None, dtype: str):
    import torch

    from ..pipelines.vega.pipeline_vega import VegaPipeline

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    pipe = VegaPipeline.from_pretrained(path, dtype=getattr(torch, dtype))
    return pipe.to(device)


class _FolderSettings:
    """A pipeline folder's planning settings without its weights (the Ray driver plans nothing itself)."""

    def __init__(self, path: str):
        import json

        from ..pipelines.vega.input_checks import PAPER_SAMPLING

        index, scheduler = Path(path) / "model_index.json", Path(path) / "scheduler" / "scheduler_config.json"
        if not index.is_file():
            raise ValueError(f"--pipeline: {path!r} is not a VegaPipeline folder (no model_index.json)")
        shift = json.loads(scheduler.read_text()).get("shift") if scheduler.is_file() else None
        base = {**PAPER_SAMPLING, **({"timestep_shift": float(shift)} if shift is not None else {})}
        self.sampling_defaults = {**base, **(json.loads(index.read_text()).get("sampling") or {})}

    def set_progress_bar_config(self, **kwargs):
        pass


def _eval_config(args) -> EvalConfig:
    # The bar only on a terminal: in a log file tqdm's carriage-return redraws are noise.
    progress = not args.no_progress and sys.stderr.isatty()
    return EvalConfig(select=args.select, select_metric=args.select_metric, batch_size=args.batch_size,
                      pdm=PDMConfig(missing_ec=args.missing_ec), progress=progress)


def fingerprint(args, num_examples: int) -> dict:
    """The settings that decide the rows: a progress file of other settings is refused, never mixed in."""
    return {"dataset": args.dataset, "split": args.split, "sim_config": args.sim_config, "pipeline":
            args.pipeline, "examples": num_examples, "num_trajectories": args.num_trajectories, "select":
            args.select, "select_metric": args.select_metric, "baselines": args.baselines, "missing_ec":
            args.missing_ec, "batch_size": args.batch_size, "seed": args.seed, "dtype": args.dtype}


def main(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    workers = ray_workers(args)
    if args.num_trajectories is not None and args.num_trajectories < 1:
        raise ValueError(f"--num-trajectories: expected >= 1, got {args.num_trajectories}")
    if args.batch_size < 1:
        raise ValueError(f"--batch-size: expected >= 1, got {args.batch_size}")
    if args.ray_address is not None and args.pipeline:
        pipe = _FolderSettings(args.pipeline)  # the workers load the weights; here only its settings are read
    else:
        pipe = _load_pipeline(args.pipeline, args.device, args.dtype) if args.pipeline else None
    if args.num_trajectories is None:  # the folder's planning setting (e.g. N plans and a consensus choice)
        args.num_trajectories = pipe.sampling_defaults["num_trajectories"] if pipe is not None else 1
    if pipe is not None:  # a bar per batch inside the examples bar: only when asked for
        pipe.set_progress_bar_config(disable=not getattr(args, "verbose", False) or args.no_progress)
    methods = build_methods(args, pipe)
    if not methods:
        raise ValueError("nothing to evaluate: give --pipeline or at least one of --baselines")
    examples = load_examples(args.dataset, args.split, args.sim_config, args.max_examples)
    config = _eval_config(args)
    progress = Path(args.output) / PROGRESS_FILE
    run_batches = None
    if args.ray_address is not None:
        from .evaluate_ray import batches_on_ray

        gpus = gpus_per_worker(args) if pipe is not None else 0.0
        if pipe is not None and args.device is None and gpus == 0:
            args.device = "cpu"  # CPU actors on a cluster that also has GPUs: do not take one unreserved
        run_batches = batches_on_ray(args, examples, workers, gpus)
    start = time.perf_counter()
    with logging_redirect_tqdm():  # log lines above the bar, not through it
        result = evaluate_resumable(examples, methods, config, progress, fingerprint(args, len(examples)),
                                    run_batches)
    meta = {"dataset": args.dataset, "split": args.split, "sim_config": args.sim_config if args.dataset == "sim"
            else None, "pipeline": args.pipeline, "examples": len(examples), "num_trajectories":
            args.num_trajectories, "select": args.select, "sampling": None if pipe is None else
            {**pipe.sampling_defaults, "num_trajectories": args.num_trajectories},
            "seconds": round(time.perf_counter() - start, 1)}
    paths = write_results(args.output, result.rows, result.summary, meta)
    progress.unlink()  # the results are in place: a later run starts afresh
    print(summary_to_markdown(result.summary, meta))
    print(f"wrote {paths['csv']}, {paths['json']}, {paths['markdown']}")
    return 0
