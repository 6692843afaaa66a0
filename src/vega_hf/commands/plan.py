"""``vega-hf plan``: plan one scene from 4 front-camera frames and an instruction, or every 4-frame window of a log.

    vega-hf plan --pipeline DIR --images t-1.5.png t-1.0.png t-0.5.png t0.png --instruction "Turn left."
    vega-hf plan --pipeline DIR --images f00.png f01.png ... f11.png --instruction "Keep the lane."   # a log
    vega-hf plan --random-tiny [--instruction ...] [--scene-seed 3] [--future-image future.png]

``--pipeline`` loads a folder written by ``VegaPipeline.save_pretrained``. ``--random-tiny`` builds a tiny
pipeline with RANDOM weights in memory (a real offline-trained BPE tokenizer, a tiny diffusers AutoencoderKL,
a tiny VegaModel) and, without ``--images``, plans a scene of InstructScene-Sim (``vega_hf.sim``) or, when the
sim is not available, of synthetic frames. It shows the whole pipeline end to end; its plans mean nothing.
Poses are printed in the current ego frame (x forward, y left, metres; heading counter-clockwise, degrees).

A model trained with ``history_actions="interleave"`` (the embedded ``vega-sim`` one) also takes the ego's past
motion over the 4 history frames, as one of (not both):

- ``--past-poses``: 12 numbers, ``x y heading`` of each history frame, oldest first (metres, radians), in any
  one frame, e.g. the current ego frame where the last pose is ``0 0 0``; converted with
  :func:`vega_hf.utils.poses.past_actions_from_poses`.
- ``--past-actions``: 9 numbers, the raw deltas ``dx dy dtheta`` from each history frame to the next, each in
  the frame of the earlier pose, oldest first (metres, radians per 0.5 s).

An ego driving straight at 10 m/s, either way::

    vega-hf plan --pipeline src/vega_hf/assets/vega-sim --images t-1.5.png t-1.0.png t-0.5.png t0.png \\
        --past-poses -15 0 0 -10 0 0 -5 0 0 0 0 0
    vega-hf plan --pipeline src/vega_hf/assets/vega-sim --images t-1.5.png t-1.0.png t-0.5.png t0.png \\
        --past-actions 5 0 0 5 0 0 5 0 0

More than 4 ``--images`` are the frames of one log at 2 Hz, oldest first: the command plans each window of 4
consecutive frames (frames 1-4, 2-5, ...), as a driving stack calling the planner every 0.5 s would, with the
pipeline's frame cache on, so each window after the first encodes only its new frame. Each window's plan is
bit-identical to ``vega-hf plan`` on those 4 frames alone (same ``--seed``). The past motion then covers the
whole log: ``--past-poses`` a pose per image, ``--past-actions`` a delta per consecutive pair.

The folders of ``--output`` and ``--future-image`` are checked before planning, so a typo fails at once.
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
PAST_POSES_EXAMPLE = "--past-poses -15 0 0 -10 0 0 -5 0 0 0 0 0"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = ("Plan one scene from 4 front-camera frames (oldest first) and an instruction;\n"
                          "with more frames, every window of 4 along the log.")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter  # keep the example below on its own line
    parser.epilog = ("A model trained with interleaved past actions (the embedded vega-sim one) also needs the\n"
                     "ego's past motion, --past-poses or --past-actions. Driving straight at 10 m/s:\n"
                     f"  vega-hf plan --pipeline DIR --images a.png b.png c.png d.png {PAST_POSES_EXAMPLE}")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--pipeline", metavar="DIR", help="a VegaPipeline folder (save_pretrained)")
    src.add_argument("--random-tiny", action="store_true", help="a tiny random-weight pipeline built in memory")
    parser.add_argument("--images", nargs="+", metavar="FILE",
                        help="the history frames, oldest first (4); more: the frames of a log at 2 Hz, each window "
                             "of 4 planned (the frame cache encodes each frame once)")
    parser.add_argument("--instruction", default=None, help="driving instruction (default: the model's default)")
    past = parser.add_mutually_exclusive_group()
    past.add_argument("--past-poses", nargs="+", type=float, metavar="X Y HEADING",
                      help="the ego's past motion as 'x y heading' of each history frame (each image), oldest first "
                           "(m, m, rad; any one frame, e.g. the current ego frame where the last pose is 0 0 0); "
                           "for models with interleaved past actions (example below)")
    past.add_argument("--past-actions", nargs="+", type=float, metavar="DX DY DTHETA",
                      help="the ego's past motion as deltas 'dx dy dtheta' from each history frame (image) to the "
                           "next, each in the frame of the earlier one, oldest first (m, m, rad per 0.5 s); instead "
                           "of --past-poses (straight at 10 m/s over 4 frames: 5 0 0 5 0 0 5 0 0)")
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
    from diffusers import FlowMatchEulerDiscreteScheduler

    from ..models.vega.configuration_vega import VegaConfig
    from ..models.vega.modeling_vega import VegaModel
    from ..pipelines.vega.pipeline_vega import VegaPipeline
    from ..models.vega.tokenization import offline_tokenizer
    from ..testing_utils import tiny_flux_vae

    torch.manual_seed(seed)
    config = VegaConfig.tiny()
    model = VegaModel(config).eval()
    # seed=None: the VAE's weights follow the model's from the one seed above (the recorded figures use them).
    vae = tiny_flux_vae(None, block_out_channels=(16, 32, 32, 32), latent_channels=config.latent_channels,
                        sample_size=config.vae_image_max_size)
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


def _check_destination(path: str, option: str) -> None:
    """Fail before planning, not after, when ``path`` cannot be written.

    ``path`` must not be a folder or a read-only file, and a file must be creatable in the nearest existing
    folder above it (missing folders in between are made when writing). Creating (and at once removing) a
    temporary file is the only reliable test: ``os.access`` says yes to root even on a read-only mount."""
    path = os.path.abspath(path)
    if os.path.isdir(path):
        raise ValueError(f"{option}: {path!r} is a folder; give a file name")
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise ValueError(f"{option}: {path!r} exists and is not writable")
    existing = os.path.dirname(path)
    while not os.path.exists(existing):
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        raise ValueError(f"{option}: cannot make the folder of {path!r}: {existing!r} is a file")
    try:
        tempfile.TemporaryFile(dir=existing).close()
    except OSError as err:
        raise ValueError(f"{option}: cannot write in the folder {existing!r} ({err.strerror or err})") from None


def _check_image_extension(path: str, option: str) -> None:
    """PIL picks the format from the extension: check it can write one before the image is generated."""
    from PIL import Image

    ext = os.path.splitext(path)[1].lower()
    if Image.registered_extensions().get(ext) not in Image.SAVE:
        raise ValueError(f"{option}: cannot write an image named {path!r} (extension {ext or 'missing'!r}); "
                         "use e.g. .png")


def past_actions_from_args(args, config, num_frames: int = 4) -> np.ndarray | None:
    """The (num_frames - 1, 3) raw past deltas of ``--past-poses`` / ``--past-actions`` (a pose per frame / a delta
    per consecutive pair), checked against what the model takes (``config.history_actions``), or None for a model
    trained without past actions or with droppable ones (``config.past_actions_droppable``) when neither option
    is given."""
    given = next((name for name, value in (("--past-poses", args.past_poses), ("--past-actions", args.past_actions))
                  if value is not None), None)
    if config.history_actions == "none":
        if given:
            raise ValueError(f"{given}: this model was trained without past actions (history_actions='none'); "
                             "leave it out")
        return None
    if given is None and getattr(config, "past_actions_droppable", False):
        return None  # trained with droppable past actions: plans from frames and instruction alone
    if given is None:
        raise ValueError(f"this model takes the ego's past motion (history_actions={config.history_actions!r}): "
                         "give --past-poses (x y heading of the 4 history frames, oldest first) or --past-actions "
                         f"(3 deltas dx dy dtheta), e.g. {PAST_POSES_EXAMPLE} for driving straight at 10 m/s")
    if config.num_history_frames != 4:
        raise ValueError(f"{given}: takes the motion over 4 history frames; this model has "
                         f"{config.num_history_frames}")
    values, per = (args.past_poses, num_frames) if args.past_poses is not None else (args.past_actions, num_frames - 1)
    if len(values) != 3 * per:
        what = "'x y heading' per image" if args.past_poses is not None else "'dx dy dtheta' per pair of images"
        raise ValueError(f"{given}: expected 3 numbers ({what}) for {num_frames} images, {3 * per} in all; "
                         f"got {len(values)}")
    if args.past_poses is not None:
        from ..utils.poses import past_actions_from_poses

        return past_actions_from_poses(np.reshape(values, (num_frames, 3)))
    return np.asarray(values, dtype=np.float64).reshape(num_frames - 1, 3)


def _model_config(args):
    """The config of the model to plan with, read before its weights load so that a missing input fails at once."""
    from ..models.vega.configuration_vega import VegaConfig

    if args.random_tiny:
        return VegaConfig.tiny()  # what random_tiny_pipeline builds
    if not os.path.isfile(os.path.join(args.pipeline, "model_index.json")):
        raise ValueError(f"--pipeline: {args.pipeline!r} is not a VegaPipeline folder (no model_index.json)")
    try:
        return VegaConfig.from_pretrained(args.pipeline, subfolder="model")
    except OSError as err:
        raise ValueError(f"--pipeline: cannot read the model config of {args.pipeline!r} ({err})") from None


def _frames(args):
    """(frames, description, sim scene or None) to plan."""
    if args.images:
        return _load_images(args.images), f"{len(args.images)} image files", None
    if args.random_tiny:
        return _scene_frames(args)
    raise ValueError("--images: give the history frames (oldest first) when planning with --pipeline")


def main(args) -> int:
    # Everything that can fail cheaply fails before the model loads and plans.
    if args.pipeline is not None and not os.path.isdir(args.pipeline):
        raise ValueError(f"--pipeline: {args.pipeline!r} is not a folder")
    if args.future_image:
        _check_destination(args.future_image, "--future-image")
        _check_image_extension(args.future_image, "--future-image")
    if args.output:
        _check_destination(args.output, "--output")
    frames, where, scene = _frames(args)
    config = _model_config(args)
    if len(frames) < config.num_history_frames:
        raise ValueError(f"--images: expected {config.num_history_frames} history frames (oldest first; more: the "
                         f"frames of a log), got {len(frames)}")
    past = past_actions_from_args(args, config, len(frames))
    windows = _windows(len(frames), config.num_history_frames)
    if len(windows) > 1 and args.future_image:
        raise ValueError(f"--future-image: plans the future image of one scene; give {config.num_history_frames} "
                         f"--images, not {len(frames)}")

    import torch

    if args.random_tiny:
        pipe = random_tiny_pipeline()
    else:
        from ..pipelines.vega.pipeline_vega import VegaPipeline

        pipe = VegaPipeline.from_pretrained(args.pipeline, dtype=getattr(torch, args.dtype))
    config = pipe.model.config
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    pipe = pipe.to(device)
    pipe.set_progress_bar_config(disable=not getattr(args, "verbose", False))  # seconds of work: no per-step bar
    if len(windows) > 1:
        cache = pipe.enable_frame_cache(max_frames=2 * config.num_history_frames)  # exact; 1 new frame per window
    print(f"Planned {where} with instruction: {args.instruction or config.default_instruction!r}")
    if args.random_tiny:
        print(RANDOM_WEIGHTS_NOTE)
    records = []
    for start, stop in windows:
        generator = torch.Generator("cpu").manual_seed(args.seed)  # each window as `vega-hf plan` on it alone
        out = pipe(frames[start:stop], args.instruction, num_inference_steps=args.steps,
                   num_trajectories=args.num_trajectories, past_actions=None if past is None else past[start:stop - 1],
                   generate_future_image=bool(args.future_image), generator=generator,
                   future_num_inference_steps=args.future_steps, output_type="pil")
        chosen = int(out.selected_index[0])
        if len(windows) > 1:
            print(f"window of images {start + 1}-{stop} (t0 = image {stop}):")
        for n, poses in enumerate(out.trajectories[0]):
            mark = " (the pipeline's choice)" if len(out.trajectories[0]) > 1 and n == chosen else ""
            print(_format_plan(poses, f"trajectory {n}{mark} (ego frame at t0):"))
        records.append({"trajectories": out.trajectories[0].tolist(), "actions": out.actions[0].tolist(),
                        "selected_index": chosen})
    if len(windows) > 1:
        print(f"frame cache: {cache.misses} of {cache.misses + cache.hits} frames encoded "
              f"({len(frames)} images, {len(windows)} windows)")
    if scene is not None:
        print(_format_plan(scene.default_future[:config.action_horizon],
                           f"sim expert future for its default intent ({scene.default_intent}), for comparison:"))
    if args.future_image:
        from PIL import Image

        from ..utils.io import atomic_open

        with atomic_open(args.future_image, "wb") as f:  # the format from the extension, checked above
            out.future_images[0].save(f, format=Image.registered_extensions()[os.path.splitext(
                args.future_image)[1].lower()])
        print(f"wrote the predicted future front image to {args.future_image}")
    if args.output:
        head = {"instruction": args.instruction or config.default_instruction, "random_weights": bool(args.random_tiny)}
        # One scene: its plan's fields at the top level; a log: one entry per window (images 1-based, inclusive).
        record = head | records[0] if len(windows) == 1 else head | {"windows": [
            {"images": [start + 1, stop], **r} for (start, stop), r in zip(windows, records)]}
        from ..utils.io import atomic_write_text

        atomic_write_text(args.output, json.dumps(record, indent=2))
        print(f"wrote {args.output}")
    return 0


def _windows(num_frames: int, history: int) -> list[tuple[int, int]]:
    """[start, stop) of each window of ``history`` consecutive frames (``main`` refuses fewer frames)."""
    return [(i, i + history) for i in range(num_frames - history + 1)]


if __name__ == "__main__":  # pragma: no cover
    from .cli import main as cli_main

    sys.exit(cli_main(["plan", *sys.argv[1:]]))
