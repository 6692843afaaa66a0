"""``vega-hf plan``: plan one scene from 4 front-camera frames and an instruction.

    vega-hf plan --pipeline DIR --images t-1.5.png t-1.0.png t-0.5.png t0.png --instruction "Turn left."
    vega-hf plan --random-tiny [--instruction ...] [--scene-seed 3] [--future-image future.png]

``--pipeline`` loads a folder written by ``VegaPipeline.save_pretrained``. ``--random-tiny`` builds a tiny
pipeline with RANDOM weights in memory (a real offline-trained BPE tokenizer, a tiny diffusers AutoencoderKL,
a tiny VegaModel) and, without ``--images``, plans a scene of InstructScene-Sim (``vega_hf.sim``) or, when the
sim is not available, of synthetic frames. It shows the whole pipeline end to end; its plans mean nothing.
Poses are printed in the current ego frame (x forward, y left, metres; heading counter-clockwise, degrees).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile

import numpy as np

RANDOM_WEIGHTS_NOTE = ("NOTE: --random-tiny uses RANDOM weights: this trajectory is meaningless; it only shows that "
                       "the pipeline runs end to end.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--pipeline", metavar="DIR", help="a VegaPipeline folder (save_pretrained)")
    src.add_argument("--random-tiny", action="store_true", help="a tiny random-weight pipeline built in memory")
    parser.add_argument("--images", nargs="+", metavar="FILE", help="the history frames, oldest first (4)")
    parser.add_argument("--instruction", default=None, help="driving instruction (default: the model's default)")
    parser.add_argument("--past-actions", nargs=9, type=float, metavar="D",
                        help="3 past deltas 'dx dy dtheta' x 3 (m, m, rad per 0.5 s; models with interleaved "
                             "past actions)")
    parser.add_argument("--num-trajectories", type=int, default=None,
                        help="plans to sample, all printed (default: the pipeline's setting, else 1)")
    parser.add_argument("--steps", type=int, default=None, help="points of the action grid (default: the "
                        "pipeline's setting, else 20)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed")
    parser.add_argument("--source", choices=("auto", "sim", "synthetic"), default="auto",
                        help="--random-tiny without --images: frames from the sim (auto: when importable)")
    parser.add_argument("--scene-seed", type=int, default=0, help="the sim scene to plan")
    parser.add_argument("--future-image", metavar="PNG", help="also generate the future front image, save it here")
    parser.add_argument("--future-steps", type=int, default=50, help="points of the image grid")
    parser.add_argument("--output", metavar="JSON", help="write the plan(s) as JSON")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available)")
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16", "float16"),
                        help="weights dtype (--pipeline only)")


def random_tiny_pipeline(seed: int = 0):
    """A tiny VegaPipeline with random weights (``VegaConfig.tiny()``), built offline in about a second."""
    import torch
    from diffusers import AutoencoderKL, FlowMatchEulerDiscreteScheduler

    from ..models.vega.configuration_vega import VegaConfig
    from ..models.vega.modeling_vega import VegaModel
    from ..pipelines.vega.pipeline_vega import VegaPipeline
    from ..models.vega.tokenization import offline_tokenizer

    torch.manual_seed(seed)
    config = VegaConfig.tiny()
    model = VegaModel(config).eval()
    # FLUX layout scaled down: 16 latent channels, 8x downsampling (4 blocks), no quant convs, FLUX scale/shift.
    vae = AutoencoderKL(in_channels=3, out_channels=3, latent_channels=config.latent_channels,
                        block_out_channels=(16, 32, 32, 32), down_block_types=("DownEncoderBlock2D",) * 4,
                        up_block_types=("UpDecoderBlock2D",) * 4, layers_per_block=1, norm_num_groups=8,
                        use_quant_conv=False, use_post_quant_conv=False, scaling_factor=0.3611,
                        shift_factor=0.1159, sample_size=config.vae_image_max_size).eval()
    tokenizer = offline_tokenizer(config.vocab_size)
    return VegaPipeline(model=model, vae=vae, scheduler=FlowMatchEulerDiscreteScheduler(shift=3.0),
                        tokenizer=tokenizer)


def synthetic_frames(num: int = 4, width: int = 256, height: int = 144) -> list:
    """Deterministic stand-in camera frames (sky, verge, a road converging to the horizon, moving dashes)."""
    from PIL import Image, ImageDraw

    frames = []
    for k in range(num):
        img = Image.new("RGB", (width, height), (200, 220, 238))
        draw = ImageDraw.Draw(img)
        horizon = int(height * 0.45)
        draw.rectangle([0, horizon, width, height], fill=(96, 120, 78))
        draw.polygon([(width * 0.46, horizon), (width * 0.54, horizon), (width * 0.95, height), (width * 0.05, height)],
                     fill=(78, 78, 82))
        for i in range(4):  # lane dashes move towards the camera frame by frame
            y0 = horizon + ((i * 0.25 + k * 0.06) % 1.0) ** 2 * (height - horizon)
            draw.line([(width / 2, y0), (width / 2, min(height, y0 + 6 + (y0 - horizon) * 0.2))], fill=(235, 235, 230),
                      width=2)
        frames.append(img)
    return frames


def _scene_frames(args):
    """(frames, description, sim scene or None) for --random-tiny without --images."""
    if args.source in ("auto", "sim"):
        try:
            from ..sim.scene import generate_scene
        except ImportError as err:
            if args.source == "sim":
                raise ValueError(f"--source sim: vega_hf.sim is not importable ({err})") from None
        else:
            scene = generate_scene(args.scene_seed)
            return scene.render_history(), f"InstructScene-Sim scene {scene.token} (seed {args.scene_seed})", scene
    return synthetic_frames(), "synthetic frames", None


def _load_images(paths) -> list:
    from PIL import Image

    frames = []
    for p in paths:
        if not os.path.isfile(p):
            raise ValueError(f"--images: {p!r} is not a file")
        with Image.open(p) as im:
            frames.append(im.convert("RGB"))
    return frames


def _format_plan(poses: np.ndarray, title: str) -> str:
    lines = [title, "  step   t [s]      x [m]      y [m]   heading [deg]"]
    for i, (x, y, h) in enumerate(poses):
        lines.append(f"  {i + 1:>4}   {0.5 * (i + 1):>5.1f}   {x:>8.3f}   {y:>8.3f}   {math.degrees(h):>12.2f}")
    return "\n".join(lines)


def main(args) -> int:
    import torch

    if args.random_tiny:
        pipe = random_tiny_pipeline()
    else:
        from ..pipelines.vega.pipeline_vega import VegaPipeline

        if not os.path.isdir(args.pipeline):
            raise ValueError(f"--pipeline: {args.pipeline!r} is not a folder")
        pipe = VegaPipeline.from_pretrained(args.pipeline, dtype=getattr(torch, args.dtype))
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    pipe = pipe.to(device)
    scene = None
    if args.images:
        frames, where = _load_images(args.images), f"{len(args.images)} image files"
    elif args.random_tiny:
        frames, where, scene = _scene_frames(args)
    else:
        raise ValueError("--images: give the history frames (oldest first) when planning with --pipeline")
    past = None if args.past_actions is None else np.asarray(args.past_actions, dtype=np.float64).reshape(3, 3)
    generator = torch.Generator("cpu").manual_seed(args.seed)
    out = pipe(frames, args.instruction, num_inference_steps=args.steps, num_trajectories=args.num_trajectories,
               past_actions=past, generate_future_image=bool(args.future_image), generator=generator,
               future_num_inference_steps=args.future_steps, output_type="pil")
    config = pipe.model.config
    print(f"Planned {where} with instruction: {args.instruction or config.default_instruction!r}")
    if args.random_tiny:
        print(RANDOM_WEIGHTS_NOTE)
    chosen = int(out.selected_index[0])
    for n, poses in enumerate(out.trajectories[0]):
        mark = " (the pipeline's choice)" if len(out.trajectories[0]) > 1 and n == chosen else ""
        print(_format_plan(poses, f"trajectory {n}{mark} (ego frame at t0):"))
    if scene is not None:
        print(_format_plan(scene.default_future[:config.action_horizon],
                           f"sim expert future for its default intent ({scene.default_intent}), for comparison:"))
    if args.future_image:
        out.future_images[0].save(args.future_image)
        print(f"wrote the predicted future front image to {args.future_image}")
    if args.output:
        record = {"instruction": args.instruction or config.default_instruction,
                  "random_weights": bool(args.random_tiny), "trajectories": out.trajectories[0].tolist(),
                  "actions": out.actions[0].tolist(), "selected_index": chosen}
        _write_json(args.output, record)
        print(f"wrote {args.output}")
    return 0


def _write_json(path: str, record: dict) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".plan.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(record, f, indent=2)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


if __name__ == "__main__":  # pragma: no cover
    from .cli import main as cli_main

    sys.exit(cli_main(["plan", *sys.argv[1:]]))
