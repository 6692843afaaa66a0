"""The ablation study's driver: its settings, the shards, and running the plan.

A run whose ``summary.json`` exists is skipped; a training with a checkpoint is resumed (the Vega loop's
``resume=auto``, the VLA loop's ``checkpoint/``), an evaluation from its ``progress.jsonl``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from .data import prepare_assets
from .plan import Run, plan_runs
from .results import gather
from .runs import evaluate_run, train_run


@dataclass
class StudySettings:
    out: Path
    recipe: Path  # the base recipe YAML
    steps: int
    seeds: int | None = None  # None: each arm's own count
    only: tuple = ()  # arm or group names (empty: every arm)
    smoke: bool = False  # tiny model, synthetic data, 1-2 eval examples with 2 sampling steps
    assets: Path = Path("outputs/vega-sim")  # InstructScene-Sim snapshot, tokenizer, VAE (recipes/train_sim.sh's)
    recipes_dir: Path = Path("recipes")
    eval_examples: int | None = 400  # evenly spaced test examples (None: the whole split)
    batch_size: int = 8
    shard: tuple = (0, 1)  # (index, count): this process runs the trained arms with index % count == its index


def shard_runs(runs: list[Run], index: int, count: int) -> list[Run]:
    """The runs of shard ``index`` of ``count``: every seed of a trained arm on one shard (they share the VAE
    latent cache of their frame window; the best-of-N arms go with the arm whose models they evaluate)."""
    trained = list(dict.fromkeys(r.arm.trains or r.arm.name for r in runs))
    return [r for r in runs if trained.index(r.arm.trains or r.arm.name) % count == index]


def run_study(settings: StudySettings, should_stop=None, log=print) -> dict[str, str]:
    """Run every planned run of this shard (skip finished, resume interrupted), then :func:`gather`.
    Returns run name -> "skipped" / "done" / "interrupted" (the study stops at the first interruption)."""
    runs = plan_runs(settings.steps, settings.seeds, settings.only)
    mine = shard_runs(runs, *settings.shard)
    root, status = prepare_assets(settings), {}
    for run in mine:
        if (settings.out / "eval" / run.name / "summary.json").is_file():
            status[run.name] = "skipped"
            continue
        log(f"[{time.strftime('%H:%M:%S')}] {run.name}: train {run.training}")
        if not train_run(run, settings, root, should_stop):
            status[run.name] = "interrupted"
            break
        log(f"[{time.strftime('%H:%M:%S')}] {run.name}: evaluate")
        evaluate_run(run, settings, root)
        status[run.name] = "done"
    gather(settings, runs)
    return status
