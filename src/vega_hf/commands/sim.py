"""``vega-hf sim ...``: preview a scene, build the dataset, export NAVSIM data.

- ``vega-hf sim preview --seed N --out F.png``: front views and the BEV with every intent's future.
- ``vega-hf sim build --config NAME --out DIR``: build InstructScene-Sim and ``save_to_disk`` it.
- ``vega-hf sim export-navsim ...``: sim scenes as an OpenScene / NAVSIM tree, provided by
  :mod:`vega_hf.data.navsim_export` (imported lazily; a clear error when it is missing).
"""

from __future__ import annotations

import argparse
import importlib
import sys

NAVSIM_EXPORT = "vega_hf.data.navsim_export"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    p = sub.add_parser("preview", help="write a PNG of one scene's front views and BEV with every intent's future")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--out", default="sim_preview.png", help="output PNG path")
    p.add_argument("--width", type=int, default=256, help="front image width (default 256)")
    p.add_argument("--height", type=int, default=144, help="front image height (default 144)")
    b = sub.add_parser("build", help="build the InstructScene-Sim dataset and save it to disk")
    b.add_argument("--config", default="default", help="builder config: tiny, small or default")
    b.add_argument("--out", required=True, help="directory for DatasetDict.save_to_disk")
    b.add_argument("--cache-dir", default=None, help="datasets cache directory")
    b.add_argument("--num-proc", type=int, default=None, help="worker processes")
    b.add_argument("--num-train", type=int, default=None, help="override the number of train scenes")
    b.add_argument("--num-test", type=int, default=None, help="override the number of test scenes")
    e = sub.add_parser("export-navsim", help="write sim scenes as an OpenScene / NAVSIM tree (logs, camera blobs)")
    try:
        module = importlib.import_module(NAVSIM_EXPORT)
    except ImportError:
        e.set_defaults(_navsim_missing=True)
        e.add_argument("rest", nargs=argparse.REMAINDER)
    else:
        module.add_arguments(e)


def main(args) -> int:
    cmd = getattr(args, "sim_command", None)
    if cmd == "preview":
        from vega_hf.sim.config import SimConfig
        from vega_hf.sim.preview import save_preview
        from vega_hf.sim.scene import generate_scene

        scene = generate_scene(args.seed, SimConfig(image_width=args.width, image_height=args.height))
        save_preview(scene, args.out)
        print(f"wrote {args.out} (seed {args.seed}, {scene.kind}, intents: {', '.join(scene.intents)})")
        return 0
    if cmd == "build":
        from vega_hf.sim.dataset import build

        overrides = {}
        if args.num_train is not None:
            overrides["num_train_scenes"] = args.num_train
        if args.num_test is not None:
            overrides["num_test_scenes"] = args.num_test
        ds = build(args.config, args.out, args.cache_dir, args.num_proc, **overrides)
        print(f"saved {', '.join(f'{k}: {len(v)} rows' for k, v in ds.items())} to {args.out}")
        return 0
    if cmd == "export-navsim":
        if getattr(args, "_navsim_missing", False):
            print(f"error: export-navsim needs {NAVSIM_EXPORT}, which is not installed in this build",
                  file=sys.stderr)
            return 2
        return int(importlib.import_module(NAVSIM_EXPORT).main(args) or 0)
    print("usage: vega-hf sim {preview,build,export-navsim} ... (see vega-hf sim --help)", file=sys.stderr)
    return 2
