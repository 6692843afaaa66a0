"""Scenes per second of the NAVSIM data path: reading logs, building examples, building a datasets split.

It also times the restricted unpickler against the stock C one (``pickle.loads``, which would run any code) on the
same log files, alternating, best of 3.

    python benchmarks/bench_navsim_read.py                      # a synthetic OpenScene tree, 1920x1080 JPEGs
    python benchmarks/bench_navsim_read.py --navsim-root R --split navtest --max-scenes 500   # real data

Numbers are single-process and depend on the CPU, the disk cache and whatever else runs on the machine.
"""

from __future__ import annotations

import argparse
import math
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from vega_hf.data import openscene_format as osf
from vega_hf.data.instructscene import InstructScene, InstructSceneConfig, iter_examples
from vega_hf.data.navsim import NavsimReader, split_paths
from vega_hf.data.navsim_filters import SceneFilter
from vega_hf.data.safe_pickle import safe_loads


def build_synthetic_tree(root: Path, logs: int, frames: int, size=(1920, 1080)) -> None:
    """``logs`` logs of ``frames`` frames, CAM_F0 JPEGs of camera size with road-like smooth content + noise."""
    rng = np.random.default_rng(0)
    base = np.asarray(Image.fromarray(rng.integers(0, 255, (9, 16, 3), dtype=np.uint8)).resize(size, Image.BILINEAR))
    k = np.array([[1545.0, 0, 960.0], [0, 1545.0, 560.0], [0, 0, 1.0]])
    for li in range(logs):
        name = f"2021.01.01.00.00.00_veh-00_{li:05d}"
        out = []
        for i in range(frames):
            token = osf.hex_token(name, i)
            rel = f"{name}/CAM_F0/{token}.jpg"
            noise = rng.integers(-12, 12, base.shape)
            osf.write_jpeg(root, "test", rel, np.clip(base + noise, 0, 255).astype(np.uint8), quality=90)
            cams = {c: osf.make_camera(rel if c == "CAM_F0" else f"{name}/{c}/{token}.jpg", k, np.eye(3), np.zeros(3))
                    for c in osf.CAMERAS}
            pose = (664_000.0 + 4.0 * i, 3_997_000.0 + 0.1 * i * i, 0.02 * i)
            out.append(osf.make_frame(token=token, timestamp_us=1_600_000_000_000_000 + 500_000 * i, log_name=name,
                                      pose=pose, cams=cams, frame_idx=i, velocity=(8.0, 0.0)))
        osf.write_log(root, "test", name, osf.link_frames(out))


def time_unpicklers(paths, repeats: int = 3) -> dict[str, float]:
    """Best-of-``repeats`` seconds to unpickle every file of ``paths``: the stock C unpickler and ours, alternated."""
    blobs = [Path(p).read_bytes() for p in paths]
    best = {"pickle.loads": math.inf, "safe_loads": math.inf}
    for _ in range(repeats):
        for name, load in (("pickle.loads", pickle.loads), ("safe_loads", safe_loads)):
            t0 = time.perf_counter()
            for blob in blobs:
                load(blob)
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def _rate(n: int, seconds: float) -> str:
    return f"{n} scenes in {seconds:.2f} s = {n / max(seconds, 1e-9):.1f} scenes/s"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--navsim-root", default=None, help="an OpenScene root (default: build a synthetic one)")
    ap.add_argument("--split", default="test", help="split name for --navsim-root (navtest, test, ...)")
    ap.add_argument("--scene-filter", default=None)
    ap.add_argument("--logs", type=int, default=3)
    ap.add_argument("--frames", type=int, default=40, help="frames per synthetic log")
    ap.add_argument("--image-size", default="256x144", help="stored example image size WxH")
    ap.add_argument("--max-scenes", type=int, default=None)
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.image_size.split("x"))

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.navsim_root) if args.navsim_root else Path(tmp) / "openscene"
        if args.navsim_root is None:
            t0 = time.perf_counter()
            build_synthetic_tree(root, args.logs, args.frames)
            print(f"synthetic tree: {args.logs} logs x {args.frames} frames, 1920x1080 JPEG "
                  f"({time.perf_counter() - t0:.1f} s to write)")
        data_split, sf = split_paths(root, args.split, args.scene_filter)
        sf = sf or SceneFilter()
        sf.max_scenes = args.max_scenes

        reader = NavsimReader(root, data_split, sf)
        t0 = time.perf_counter()
        n_read = sum(1 for _ in reader)
        t_read = time.perf_counter() - t0
        print(f"read (pickles, slicing, poses, CAM_F0 checks): {_rate(n_read, t_read)}; {reader.stats.summary()}")
        logs = sorted((root / "navsim_logs").rglob("*.pkl"))[:20]
        if logs:
            t = time_unpicklers(logs)
            mb = sum(p.stat().st_size for p in logs) / 1e6
            print(f"unpickling {len(logs)} logs ({mb:.2f} MB): pickle.loads {t['pickle.loads']:.3f} s, restricted "
                  f"safe_loads {t['safe_loads']:.3f} s ({t['safe_loads'] / t['pickle.loads']:.1f}x the stock time)")

        cfg = InstructSceneConfig(name="custom", split=args.split, data_dir=str(root), image_size=(w, h),
                                  scene_filter=sf)
        t0 = time.perf_counter()
        n_build = sum(1 for _ in iter_examples(cfg))
        t_build = time.perf_counter() - t0
        print(f"build examples ({w}x{h} JPEG, 12 frames each, frame cache): {_rate(n_build, t_build)}")
        b = InstructScene(config_name="custom", data_dir=str(root), split=args.split, image_size=(w, h),
                          scene_filter=sf, cache_dir=str(Path(tmp) / "cache"))
        t0 = time.perf_counter()
        b.download_and_prepare()
        t_ds = time.perf_counter() - t0
        n_ds = sum(s.num_examples for s in b.info.splits.values())
        print(f"datasets split (examples + Arrow writing): {_rate(n_ds, t_ds)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
