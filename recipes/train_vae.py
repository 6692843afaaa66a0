"""Train the embedded model's VAE: a small FLUX-layout AutoencoderKL (16 latent channels, 8x downsampling)
on InstructScene-Sim frames at the model's VAE input size, then set its shift / scale from latent statistics.

    python recipes/train_vae.py --sim-config default --image-size 128 --steps 1500 --out outputs/vega-sim/vae
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

import torch

from vega_hf.training.assets import frame_pool, psnr, train_vae
from vega_hf.training.config import DataSection
from vega_hf.training.data import load_rows
from vega_hf.utils.io import atomic_dir, atomic_write_text


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-config", default="default", help="InstructSceneSim builder config")
    parser.add_argument("--data", default=None, help="a save_to_disk folder (DatasetDict with train/test) instead")
    parser.add_argument("--image-size", type=int, default=128, help="long side of the VAE input (the model's "
                        "vae_image_max_size)")
    parser.add_argument("--channels", default="16,32,64,64", help="block_out_channels (4 blocks)")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--kl-weight", type=float, default=1e-6)
    parser.add_argument("--frames", type=int, default=4096, help="training frames kept in memory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    rows = {}
    for split in ("train", "test"):
        data = DataSection(source="disk", path=args.data, split=split) if args.data else DataSection(
            source="sim", sim_config=args.sim_config, split=split)
        rows[split] = load_rows(data)
    train = frame_pool(rows["train"], args.image_size, max_frames=args.frames, seed=args.seed)
    test = frame_pool(rows["test"], args.image_size, max_frames=min(256, args.frames), seed=args.seed + 1)
    channels = tuple(int(c) for c in args.channels.split(","))
    vae, history = train_vae(train, args.steps, args.batch_size, args.lr, args.kl_weight, args.seed, channels)
    report = {"train_frames": len(train), "test_frames": len(test), "frame_size": list(train.shape[2:]),
              "steps": args.steps, "batch_size": args.batch_size, "test_psnr_db": round(psnr(vae, test), 2),
              "shift_factor": vae.config.shift_factor, "scaling_factor": vae.config.scaling_factor,
              "parameters": sum(p.numel() for p in vae.parameters()), "history": history,
              "torch_threads": torch.get_num_threads()}
    with atomic_dir(args.out) as tmp:  # an older VAE folder is replaced whole, or not at all
        vae.save_pretrained(tmp)
        atomic_write_text(tmp / "training_report.json", json.dumps(report, indent=2))
    print(f"VAE: {report['parameters']:,} parameters, test PSNR {report['test_psnr_db']} dB on "
          f"{len(test)} held-out frames, shift {report['shift_factor']:.4f}, scale {report['scaling_factor']:.4f}; "
          f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
