"""``vega-hf annotate``: instruction annotation of NAVSIM scenes.

    vega-hf annotate rule-based --navsim-root R --split navtrain --out F.jsonl
    vega-hf annotate vlm --navsim-root R --split navtest --out F.jsonl [--model Qwen/Qwen2.5-VL-72B-Instruct]

``--split`` is a NAVSIM split (navtrain, navtest, navmini: their scene filter comes from ``--scene-filter`` or
``R/scene_filters/<split>.yaml``) or an OpenScene data split (trainval, test, mini: every scene).
Both write the JSONL format of :mod:`vega_hf.data.annotations`; counts of skipped scenes are printed.

Scale-out (``--ray-address auto --num-workers 8``): rule-based shards the log files over Ray workers, VLM sends
each batch of scenes to one of ``--num-workers`` actors, each holding one model (``--gpus-per-worker`` GPUs;
default one when the cluster has GPUs). Results come back in input order and only this process writes the
output, so the file is byte for byte the single-process one. The data root (and a local ``--model`` folder)
must be readable at the same path on every node. Without ``--ray-address`` Ray is never imported.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from vega_hf.data import instructions
from vega_hf.data.annotations import AnnotationRecord, token_seed
from vega_hf.data.navsim import BUILDER_CAMERA_FRAMES, SPLITS, NavsimReader, split_paths
from vega_hf.commands.ray_options import add_ray_arguments, gpus_per_worker, ray_workers
from vega_hf.data.openscene_format import atomic_write_bytes

RULE_ANNOTATOR = {"name": "rule_based", "version": str(getattr(instructions, "ANNOTATOR_VERSION", "1"))}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--navsim-root", required=True, help="OpenScene data root (holds navsim_logs/, sensor_blobs/)")
    p.add_argument("--split", required=True, choices=sorted(SPLITS), help="NAVSIM or OpenScene split")
    p.add_argument("--scene-filter", default=None, help="NAVSIM scene-filter YAML or token file (one a line)")
    p.add_argument("--out", required=True, help="output JSONL")
    p.add_argument("--max-scenes", type=int, default=None, help="stop after this many scenes")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (by default one bar in scenes, shown only on a terminal)")
    add_ray_arguments(p)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="annotator", metavar="ANNOTATOR", required=True)
    rb = sub.add_parser("rule-based", help="closed-set speed / turn / lane-change instructions from the poses")
    _common(rb)
    rb.add_argument("--seed", type=int, default=0, help="paraphrase seed (per token, order independent)")
    vlm = sub.add_parser("vlm", help="the paper's two-stage VLM pipeline (resumable)")
    _common(vlm)
    vlm.add_argument("--gpus-per-worker", type=float, default=None, metavar="G",
                     help="GPUs each Ray VLM actor reserves (default: 1 when the cluster has GPUs, else 0; "
                          "2 or more for a model that needs several, placed with --device-map auto)")
    from vega_hf.data.vlm_annotate import DEFAULT_IMAGE_SIZE, DEFAULT_MODEL

    vlm.add_argument("--model", default=DEFAULT_MODEL, help="image-text-to-text model id or local folder")
    vlm.add_argument("--prompts", default="vlm_v1", help="bundled prompt version or a prompt YAML")
    vlm.add_argument("--batch-size", type=int, default=4, help="scenes per VLM generate call (default 4)")
    vlm.add_argument("--image-size", default="x".join(map(str, DEFAULT_IMAGE_SIZE)), help="WxH shown to the VLM")
    vlm.add_argument("--dtype", default="auto", help="auto, bfloat16, float16 or float32")
    vlm.add_argument("--device-map", default=None, help='e.g. "auto" to spread a large model over GPUs '
                     '(on Ray: default "auto" when a worker has GPUs)')
    rb.add_argument("--logs-per-shard", type=int, default=1, help="log files per Ray task (with --ray-address)")


def _reader(args, camera_frames) -> NavsimReader:
    data_split, scene_filter = split_paths(args.navsim_root, args.split, args.scene_filter)
    reader = NavsimReader(args.navsim_root, data_split, scene_filter, camera_frames=camera_frames)
    if args.max_scenes is not None:
        if args.max_scenes < 1:
            raise ValueError(f"--max-scenes must be >= 1, got {args.max_scenes}")
        reader.scene_filter.max_scenes = args.max_scenes
    return reader


def rule_based_record(scene, seed: int = 0) -> AnnotationRecord:
    """Rule-based + default instructions of one :class:`~vega_hf.data.navsim.NavsimScene`."""
    velocity = scene.ego_status()["velocity"]
    labels = instructions.classify_trajectory(scene.poses, velocity)
    text = instructions.render_instruction(labels, np.random.default_rng(token_seed(scene.token, seed)))
    return AnnotationRecord(
        token=scene.token, log_name=scene.log_name, labels=labels.as_dict(), annotator=dict(RULE_ANNOTATOR),
        instructions={"rule_based": text, "default": instructions.DEFAULT_INSTRUCTION},
        extra={"measurements": {k: round(v, 4) for k, v in labels.measurements().items()}, "seed": seed})


def _bar_off(args) -> bool:
    """No bar with --no-progress, nor when stderr is not a terminal (tqdm's redraws would fill a log file)."""
    return args.no_progress or not sys.stderr.isatty()


def run_rule_based(args) -> int:
    from tqdm.auto import tqdm

    workers = ray_workers(args)
    reader = _reader(args, BUILDER_CAMERA_FRAMES)
    if args.ray_address is None:
        lines = [rule_based_record(s, args.seed).to_json() + "\n"
                 for s in tqdm(reader, desc="rule-based annotation", unit="scene", disable=_bar_off(args))]
        summary = reader.stats.summary()
    else:
        from vega_hf.commands.annotate_ray import rule_based_lines_on_ray

        lines, stats = rule_based_lines_on_ray(reader, args.seed, args.ray_address, workers, args.logs_per_shard,
                                               progress=not _bar_off(args))
        summary = stats.summary()
    atomic_write_bytes(args.out, "".join(lines).encode("utf-8"))  # whole file or nothing
    print(f"wrote {len(lines)} annotations to {args.out}; scan: {summary}")
    return 0


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--image-size must look like 448x252, got {text!r}") from None
    return w, h


def run_vlm(args) -> int:
    import torch

    from vega_hf.data.vlm_annotate import VLM_CAMERA_FRAMES, VLMAnnotator, VLMScene, annotate_scenes, load_vlm

    workers = ray_workers(args)
    size = _parse_size(args.image_size)
    dtype = args.dtype if args.dtype == "auto" else getattr(torch, args.dtype, None)
    if dtype is None or (dtype != "auto" and not isinstance(dtype, torch.dtype)):
        raise ValueError(f"--dtype must be auto or a torch dtype name, got {args.dtype!r}")
    reader = _reader(args, VLM_CAMERA_FRAMES)
    scenes = (VLMScene.from_navsim(s) for s in reader)
    if args.ray_address is None:
        model, processor = load_vlm(args.model, dtype=dtype, device_map=args.device_map)
        annotator = VLMAnnotator(model, processor, model_id=args.model, prompts=args.prompts, image_size=size)
        counts = annotate_scenes(scenes, args.out, annotator, batch_size=args.batch_size,
                                 progress=not _bar_off(args))
    else:
        from vega_hf.commands.annotate_ray import vlm_batches_on_ray

        run = vlm_batches_on_ray(args, dtype, size, workers, gpus_per_worker(args))
        counts = annotate_scenes(scenes, args.out, None, batch_size=args.batch_size,
                                 progress=not _bar_off(args), run_batches=run)
    print(f"{counts}; scan: {reader.stats.summary()}; output: {os.fspath(args.out)}")
    return 0


def main(args) -> int:
    try:
        return run_rule_based(args) if args.annotator == "rule-based" else run_vlm(args)
    except ValueError as exc:
        print(f"vega-hf annotate: error: {exc}", file=sys.stderr)
        return 2
