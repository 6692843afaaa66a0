"""Optimiser-step time of the fine-tuning recipe (data -> pack -> forward/backward -> AdamW -> EMA) for a
recipe's model on synthetic 256x144 rows, per torch thread count.

    python benchmarks/bench_finetune_step.py [--config recipes/configs/sim_vega.yaml] [--steps 6] [--threads 1,2]

Prints seconds per step (median after 2 warm-up steps) and samples per second; use it to size a run
(recipes/train_sim.sh sizes the embedded model's run from these numbers on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time

import torch

from vega_hf.training.config import load_train_config
from vega_hf.training.loop import TrainingRun
from vega_hf.testing_utils import TINY_VAE, synthetic_rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="recipes/configs/sim_vega.yaml")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--threads", default="1,2")
    args = parser.parse_args(argv)
    import json

    with tempfile.TemporaryDirectory() as tmp:
        synthetic_rows(64, image_size=(256, 144)).save_to_disk(f"{tmp}/rows")
        overrides = ["data.source=disk", f"data.path={tmp}/rows", "tokenizer.path=null",
                     "tokenizer.offline_vocab_size=512", "vae.path=null", f"vae.random={json.dumps(TINY_VAE)}",
                     f"training.output_dir={tmp}/run", "training.resume=none", "export.enabled=false",
                     "training.log_every=1000", "training.checkpoint_every=100000"]
        cfg = load_train_config(args.config, overrides)
        trainer = TrainingRun(cfg)
        print(f"config {args.config}: {trainer.param_counts['total'] / 1e6:.2f} M parameters, batch "
              f"{cfg.training.batch_size} in {cfg.training.gradient_accumulation_steps} packs, torch {torch.__version__}")
        for threads in [int(t) for t in args.threads.split(",")]:
            torch.set_num_threads(threads)
            import itertools

            it = itertools.cycle(trainer.loader)
            times = []
            for i in range(args.steps + 2):
                batch = next(it)
                start = time.perf_counter()
                trainer.train_step(batch)
                times.append(time.perf_counter() - start)
            sec = statistics.median(times[2:])
            print(f"threads {threads}: {sec:.3f} s/step, {cfg.training.batch_size / sec:.1f} samples/s "
                  f"(data loading excluded)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
