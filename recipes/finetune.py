"""Fine-tune Vega from a YAML recipe (full or LoRA), with exact resume, EMA and a pipeline export.

    accelerate launch --config_file recipes/accelerate/cpu.yaml --num_cpu_threads_per_process 2 \
        recipes/finetune.py --config recipes/configs/sim_tiny.yaml
    accelerate launch --config_file recipes/accelerate/fsdp_8gpu.yaml recipes/finetune.py \
        --config recipes/configs/vega_7b_navsim.yaml
    python recipes/finetune.py --config recipes/configs/lora.yaml training.max_steps=100 optim.lr=1e-4

Trailing ``section.key=value`` arguments override the YAML (values parsed as YAML). ``--lora`` switches the
LoRA block on. Killing the job and starting the same command again resumes from the latest checkpoint in
``training.output_dir`` (``training.resume=none`` starts over). Everything reusable lives in
``vega_hf.training.components*``; this file only parses the command line.

Output: one progress bar in optimiser steps on a terminal (an INFO line per logged row in a log file);
``--verbose`` brings back the libraries' own bars (dataset generation) and accelerate's INFO lines (one per
file of each checkpoint).
"""

from __future__ import annotations

import argparse
import logging
import sys

from vega_hf.commands.cli import library_progress_bars
from vega_hf.training.config import load_train_config
from vega_hf.training.loop import train


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="recipe YAML (recipes/configs/*.yaml)")
    parser.add_argument("--lora", action="store_true", help="train LoRA adapters (the config's lora block)")
    parser.add_argument("--output-dir", default=None, help="shortcut for training.output_dir=...")
    parser.add_argument("--verbose", action="store_true",
                        help="also show the libraries' progress bars and accelerate's per-file checkpoint lines")
    parser.add_argument("overrides", nargs="*", help="section.key=value overrides")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    args = parse_args(argv)
    library_progress_bars(args.verbose)
    if not args.verbose:  # accelerate logs every file of every checkpoint at INFO
        logging.getLogger("accelerate").setLevel(logging.WARNING)
    overrides = list(args.overrides)
    if args.lora:
        overrides.append("lora.enabled=true")
    if args.output_dir:
        overrides.append(f"training.output_dir={args.output_dir}")
    cfg = load_train_config(args.config, overrides)
    result = train(cfg)
    if result.export_dir:
        print(f"exported the EMA pipeline to {result.export_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
