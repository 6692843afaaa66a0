"""The ablation study on InstructScene-Sim (issue 20): train and evaluate every arm at one matched budget.

    python recipes/ablations.py --dry-run                    # list every run and comparison; touches nothing
    python recipes/ablations.py --out outputs/ablations      # the study (hours: see the README, "Ablations")
    python recipes/ablations.py --shard 0/2 & python recipes/ablations.py --shard 1/2   # both cores, 1 thread each
    python recipes/ablations.py --smoke --out /tmp/abl_smoke # every arm, tiny model, 1 step, 1 test example
    python recipes/ablations.py --only history --seeds 1     # a subset (arm or group names)

Resumable: a finished run (its summary.json) is skipped, an interrupted training resumes from its checkpoint and
an interrupted evaluation from its progress file; start the same command again. Every invocation ends by
gathering what is finished into results.csv, comparisons.csv, loss_curves.csv, ablations.md and plots/ under
--out. ``--publish`` then copies the tables to model_cards/ablations*.{md,csv} and the plots to docs/images/.
The arms, runs and statistics live in ``vega_hf.training.ablations``; this file only parses the command line.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

from vega_hf.commands.cli import library_progress_bars, pipeline_loading_bar
from vega_hf.training.ablations import (
    StudySettings,
    describe,
    gather,
    plan_runs,
    run_study,
)

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_STEPS = 600  # the matched budget per arm (README, "Ablations": how it fits ~6 CPU-hours)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="outputs/ablations", help="study folder (default outputs/ablations)")
    p.add_argument("--budget-steps", type=int, default=None,
                   help=f"optimiser steps per arm, batch 8 (default {DEFAULT_STEPS}; --smoke: 1)")
    p.add_argument("--seeds", type=int, default=None,
                   help="seeds per arm (default: 3 for table 1 and best-of-N, 2 elsewhere; --smoke: 1)")
    p.add_argument("--only", default="", help="comma-separated arm or group names (default: every arm)")
    p.add_argument("--dry-run", action="store_true", help="print every run and comparison, run nothing")
    p.add_argument("--smoke", action="store_true", help="tiny model on synthetic rows, 1 step, 1 test example")
    p.add_argument("--assets", default="outputs/vega-sim",
                   help="dataset / tokenizer / VAE folder of recipes/train_sim.sh (built there when missing)")
    p.add_argument("--eval-examples", type=int, default=400,
                   help="evenly spaced test examples per run (default 400; 0: the whole split)")
    p.add_argument("--shard", default="0/1", help="i/k: run the trained arms with index %% k == i (default 0/1; every seed of an arm on one shard)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: 1 with --smoke or --shard k>1, else 2)")
    p.add_argument("--verbose", action="store_true",
                   help="also show the libraries' progress bars (dataset maps such as the VAE latent cache)")
    p.add_argument("--publish", action="store_true",
                   help="copy the tables to model_cards/ and the plots to docs/images/ after gathering")
    return p.parse_args(argv)


def settings_from(args) -> StudySettings:
    index, count = (int(v) for v in args.shard.split("/"))
    if not 0 <= index < count:
        raise SystemExit(f"--shard: expected i/k with 0 <= i < k, got {args.shard!r}")
    smoke = args.smoke
    return StudySettings(
        out=Path(args.out), recipe=ROOT / "recipes" / "configs" / "ablation_sim.yaml",
        steps=args.budget_steps or (1 if smoke else DEFAULT_STEPS), seeds=args.seeds or (1 if smoke else None),
        only=tuple(n for n in args.only.split(",") if n), smoke=smoke, assets=Path(args.assets),
        recipes_dir=ROOT / "recipes", eval_examples=args.eval_examples or None, shard=(index, count))


def publish(paths: dict) -> None:
    """Copy the gathered tables and plots to where the repository keeps them."""
    targets = {"markdown": "model_cards/ablations.md", "results": "model_cards/ablations_runs.csv",
               "comparisons": "model_cards/ablations_comparisons.csv"}
    for key, path in paths.items():
        dest = ROOT / (targets.get(key) or f"docs/images/{Path(path).name}")
        if key in ("curves",):
            continue
        shutil.copyfile(path, dest)
        print(f"published {dest.relative_to(ROOT)}")


def main(argv=None) -> int:
    args = parse_args(argv)
    settings = settings_from(args)
    runs = plan_runs(settings.steps, settings.seeds, settings.only)
    if args.dry_run:
        print(describe(runs))
        return 0
    threads = args.threads or (1 if settings.smoke or settings.shard[1] > 1 else 2)  # tiny models: 1 thread
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    library_progress_bars(args.verbose)  # a study runs for hours into a log: no library bars there unless asked
    pipeline_loading_bar(args.verbose)
    import torch

    torch.set_num_threads(threads)
    status = run_study(settings)
    counts = {s: list(status.values()).count(s) for s in ("done", "skipped", "interrupted")}
    print(f"runs: {counts}; results in {settings.out}")
    if args.publish:
        publish(gather(settings, runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
