"""``vega-hf sim export-navsim --out DIR``: InstructScene-Sim scenes as an OpenScene / NAVSIM tree.

Each sim example (one scene with one intent's expert future) becomes one 14-frame log (frames t = -1.5 ...
+5.0 s at 2 Hz, the current frame is index 3 and carries the example's token), so NAVSIM's slicing yields
exactly that example back. Written::

    DIR/navsim_logs/<data_split>/<log>.pkl                 frame dicts with OpenScene's key set
    DIR/sensor_blobs/<data_split>/<log>/CAM_F0/<token>.jpg the sim's front camera, at the sim's image size
                                                           (JPEG, 4:4:4 colour, frames 0..13)
    DIR/sensor_blobs/<data_split>/<log>/CAM_xx/grey.jpg    one flat grey frame per other camera (not rendered)
    DIR/scene_filters/<split>.yaml                         a NAVSIM scene filter with the tokens and log names
    DIR/annotations/<split>.jsonl                          the sim's own instructions (vega_hf.data.annotations)

Poses: the sim's ego-frame poses are placed at a large global offset (``origin``) so float64 handling is
exercised; the reader maps them back to the current ego frame. Camera: the sim's sensor->ego pose is split
into sensor->lidar and an illustrative lidar->ego mount (``LIDAR2EGO_TRANSLATION``), as OpenScene stores it.
Object boxes (``anns``) come from the example's SceneGeometry for frames t0 ... +4 s (the span it covers),
each in that frame's ego frame; earlier and later frames have none. There is no lidar and no map, so devkit
code that needs maps (metric caching, PDM scoring) does not run on the tree.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from vega_hf.data import openscene_format as osf
from vega_hf.data.annotations import AnnotationRecord
from vega_hf.data.navsim import SPLITS
from vega_hf.utils.poses import global_to_local, local_to_global

LIDAR2EGO_TRANSLATION = (0.0, 0.0, 1.8)  # m; illustrative roof mount above the rear axle
DEFAULT_ORIGIN = (664_000.0, 3_997_000.0, 0.7)  # global pose of the first log's t0 (UTM-like magnitudes)
T0_US = 1_630_000_000_000_000
GREY = (128, 128, 128)


def _frame_velocities(poses: np.ndarray, dt: float = 0.5) -> np.ndarray:
    """(14, 2) velocity of each frame in its own ego frame from central differences of (14, 3) poses."""
    nxt = np.r_[poses[1:], poses[-1:]]
    prv = np.r_[poses[:1], poses[:-1]]
    span = np.r_[1, np.full(len(poses) - 2, 2), 1] * dt
    d = (nxt[:, :2] - prv[:, :2]) / span[:, None]
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)


def _anns(geometry_json: str, frame_pose_t0: np.ndarray, k: int) -> dict | None:
    """Object boxes of frame ``k`` (0..13) in that frame's ego frame, from the t0-frame SceneGeometry."""
    if not geometry_json or not 3 <= k <= 11:
        return None
    geo = json.loads(geometry_json)
    step = (k - 3) * 5  # geometry states are 0.1 s apart from t0
    boxes, names, vels, tokens = [], [], [], []
    for obj in geo.get("objects", []):
        pose = obj["poses"][step] if step < len(obj["poses"]) else None
        if pose is None or any(v is None for v in pose):
            continue
        local = global_to_local(np.asarray([pose], dtype=np.float64), frame_pose_t0)[0]
        length, width, height = obj["size"]
        boxes.append([local[0], local[1], height / 2.0, length, width, height, local[2]])
        vel = obj["velocities"][step]
        c, s = np.cos(frame_pose_t0[2]), np.sin(frame_pose_t0[2])
        vx, vy = (0.0, 0.0) if vel is None or None in vel else (float(vel[0]), float(vel[1]))
        vels.append([c * vx + s * vy, -s * vx + c * vy, 0.0])
        names.append(obj["category"])
        tokens.append(osf.hex_token("track", obj["track_id"]))
    return {"gt_boxes": np.asarray(boxes, dtype=np.float64).reshape(-1, 7), "gt_names": np.asarray(names, dtype="<U14"),
            "gt_velocity_3d": np.asarray(vels, dtype=np.float64).reshape(-1, 3),
            "instance_tokens": [osf.hex_token(t, step) for t in tokens], "track_tokens": tokens}


def _roadblocks(example: dict) -> list[str]:
    if example.get("geometry"):
        routes = json.loads(example["geometry"]).get("routes", {})
        route = routes.get(example.get("intent") or "default") or routes.get("default")
        if route and route.get("area_ids"):
            return [str(a) for a in route["area_ids"]]
    return ["sim_route"]


def write_example_log(root, data_split: str, example: dict, *, log_name: str, images: list | None = None,
                      origin=DEFAULT_ORIGIN, timestamp0_us: int = T0_US, jpeg_quality: int = 95) -> list[dict]:
    """Write one schema example (images as PIL) as a 14-frame log; returns the frame dicts.

    ``images``: 14 CAM_F0 images (PIL or None = not written) for frames 0..13; default the example's 4 history
    + 8 future images and none for frames 12, 13 (t = +4.5, +5.0 s, which the schema does not carry).
    """
    poses_local = np.asarray(example["poses"], dtype=np.float64)
    if poses_local.shape != (14, 3):
        raise ValueError(f"example poses must be (14, 3), got {poses_local.shape}")
    images = list(example["history_images"]) + list(example["future_images"]) + [None, None] if images is None else images
    if len(images) != 14:
        raise ValueError(f"images must hold 14 entries (None where absent), got {len(images)}")
    origin = np.asarray(origin, dtype=np.float64)
    gposes = local_to_global(poses_local, origin)
    cam = example["camera"]
    r_se = np.asarray(cam["sensor2ego_rotation"], dtype=np.float64)
    t_se = np.asarray(cam["sensor2ego_translation"], dtype=np.float64)
    t_le = np.asarray(LIDAR2EGO_TRANSLATION, dtype=np.float64)  # lidar rotation = identity
    r_sl, t_sl = r_se, t_se - t_le
    velocities = _frame_velocities(poses_local)
    status = example["ego_status"]
    grey = {}
    for c in osf.CAMERAS[1:]:
        rel = f"{log_name}/{c}/{osf.hex_token(log_name, c)}.jpg"
        osf.write_jpeg(root, data_split, rel, _grey(cam["image_size"]), quality=jpeg_quality)
        grey[c] = rel
    frames = []
    for k in range(14):
        token = example["token"] if k == 3 else osf.hex_token(example["token"], k)
        rel = f"{log_name}/CAM_F0/{token}.jpg"
        if images[k] is not None:
            osf.write_jpeg(root, data_split, rel, images[k], quality=jpeg_quality)
        cams = {"CAM_F0": osf.make_camera(rel, cam["intrinsic"], r_sl, t_sl)}
        cams.update({c: osf.make_camera(p, cam["intrinsic"], r_sl, t_sl) for c, p in grey.items()})
        current = k == 3
        frames.append(osf.make_frame(
            token=token, timestamp_us=timestamp0_us + 500_000 * k, log_name=log_name, pose=gposes[k], cams=cams,
            frame_idx=k, velocity=status["velocity"] if current else velocities[k],
            acceleration=status["acceleration"] if current else (0.0, 0.0),
            driving_command=status["driving_command"], roadblock_ids=_roadblocks(example),
            lidar2ego_translation=t_le, anns=_anns(example.get("geometry", ""), poses_local[k], k)))
    osf.write_log(root, data_split, log_name, osf.link_frames(frames))
    return frames


def _grey(size):
    from PIL import Image

    return Image.new("RGB", (int(size[0]), int(size[1])), GREY)


def export_examples(out, examples, *, split: str = "navtest", jpeg_quality: int = 95) -> dict:
    """Write ``examples`` (schema dicts, images as PIL) as an OpenScene tree under ``out``.

    An item of ``examples`` is an example dict, or (example, [image at +4.5 s, image at +5.0 s]) to give frames
    12 and 13 a CAM_F0 file too (the schema stops at +4 s; the VLM annotator shows all 14 frames).
    Returns {"tokens", "log_names", "scene_filter", "annotations", "data_split"}.
    """
    if split not in SPLITS or SPLITS[split][1] is None:
        raise ValueError(f"split must be a NAVSIM split with a scene filter (navtrain, navtest, navmini), got {split!r}")
    data_split, filter_name = SPLITS[split]
    out = Path(out)
    tokens, logs, lines = [], [], []
    for i, item in enumerate(examples):
        ex, tail = item if isinstance(item, tuple) else (item, [None, None])
        log_name = f"{ex['scene_id']}_{i:05d}"
        origin = np.asarray(DEFAULT_ORIGIN) + np.array([97.0 * i, -53.0 * i, 0.37 * i])
        images = list(ex["history_images"]) + list(ex["future_images"]) + list(tail)
        write_example_log(out, data_split, ex, log_name=log_name, images=images, origin=origin,
                          jpeg_quality=jpeg_quality, timestamp0_us=T0_US + i * 60_000_000)
        tokens.append(ex["token"])
        logs.append(log_name)
        rec = AnnotationRecord(token=ex["token"], log_name=log_name, labels=dict(ex["labels"]),
                               instructions={ex["instruction_source"]: ex["instruction"]},
                               annotator={"name": "instructscene_sim", "version": "1"},
                               extra={"intent": ex.get("intent", ""), "scene_id": ex["scene_id"]})
        lines.append(rec.to_json() + "\n")
    if len(set(tokens)) != len(tokens):
        raise ValueError("example tokens must be unique")
    sf = osf.write_scene_filter(out / "scene_filters" / f"{filter_name}.yaml", tokens, logs)
    ann = out / "annotations" / f"{filter_name}.jsonl"
    osf.atomic_write_bytes(ann, "".join(lines).encode("utf-8"))
    return {"tokens": tokens, "log_names": logs, "scene_filter": sf, "annotations": ann, "data_split": data_split}


# -- the command ----------------------------------------------------------------------------------------------


def sim_examples(seeds, config=None, render_tail: bool = True):
    """(example, [frame 12, frame 13 images]) of every example of the sim scenes of ``seeds``.

    Examples are the sim's own ``Scene.to_examples`` rows (its dataset builder's content for those seeds);
    frames 12 and 13 are rendered along the example's future.
    """
    from vega_hf.sim import scene as sim_scene

    for seed in seeds:
        scene = sim_scene.generate_scene(int(seed), config)
        for ex in sim_examples_of(scene):
            intent = ex.get("intent") if ex.get("intent") in scene.futures else scene.default_intent
            tail = [scene.render_front(t, intent=intent) for t in (12, 13)] if render_tail else [None, None]
            yield ex, tail


def sim_examples_of(scene):
    """The examples the sim's dataset builder makes of ``scene`` (``to_examples`` with its seed-derived rng)."""
    return scene.to_examples(render=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder (the OpenScene root)")
    parser.add_argument("--split", default="navtest", choices=("navtrain", "navtest", "navmini"),
                        help="NAVSIM split to write (navtrain -> trainval logs, navtest -> test, navmini -> mini)")
    parser.add_argument("--num-scenes", type=int, default=8, help="number of sim scenes (each gives several logs)")
    parser.add_argument("--seed", type=int, default=None, help="first scene seed (default 0, or the first seed of --sim-config's --sim-split range)")
    parser.add_argument("--sim-config", default=None,
                        help="an InstructSceneSim config (tiny, small, default): export its scenes, same seeds "
                             "and SimConfig, so the tree holds exactly that sim dataset's examples")
    parser.add_argument("--sim-split", default="test", choices=("train", "test"),
                        help="with --sim-config: which seed range (the first --num-scenes of it)")
    parser.add_argument("--image-size", default=None, help="WxH of the rendered frames (default: SimConfig's)")
    parser.add_argument("--jpeg-quality", type=int, default=95,
                        help="JPEG quality of the camera blobs, 1-100 (default 95)")


def _sim_setup(args):
    """(seeds, SimConfig) from the arguments."""
    from vega_hf.sim.config import SimConfig

    overrides, start = {}, 0
    if args.sim_config is not None:
        from vega_hf.sim.dataset import InstructSceneSim

        configs = {c.name: c for c in InstructSceneSim.BUILDER_CONFIGS}
        if args.sim_config not in configs:
            raise ValueError(f"--sim-config must be one of {sorted(configs)}, got {args.sim_config!r}")
        bc = configs[args.sim_config]
        overrides = dict(bc.sim)
        start = bc.train_seed_start if args.sim_split == "train" else bc.test_seed_start
    if args.image_size:
        try:
            w, h = (int(v) for v in args.image_size.lower().split("x"))
        except ValueError:
            raise ValueError(f"--image-size must look like 256x144, got {args.image_size!r}") from None
        overrides.update(image_width=w, image_height=h)
    first = start if args.seed is None else args.seed
    return range(first, first + args.num_scenes), SimConfig(**overrides)


def main(args) -> int:
    try:
        if args.num_scenes < 1:
            raise ValueError(f"--num-scenes must be >= 1, got {args.num_scenes}")
        if not 1 <= args.jpeg_quality <= 100:
            raise ValueError(f"--jpeg-quality must be in [1, 100], got {args.jpeg_quality}")
        seeds, cfg = _sim_setup(args)
        info = export_examples(args.out, sim_examples(seeds, cfg), split=args.split, jpeg_quality=args.jpeg_quality)
    except ValueError as exc:
        print(f"vega-hf sim export-navsim: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(info['tokens'])} scenes (sim seeds {seeds.start}..{seeds.stop - 1}) to {args.out}: "
          f"navsim_logs/{info['data_split']}, sensor_blobs/{info['data_split']}, {info['scene_filter']}, "
          f"{info['annotations']}")
    return 0
