"""InstructScene-Sim generation speed: examples/s with and without rendering, measured in one run.

    python benchmarks/bench_sim.py [--num-scenes 40] [--width 256 --height 144]

Four passes over the same seeds: (1) scenes only (world, traffic, expert plans, SceneGeometry export),
(2) dataset rows without images (``to_examples(render=False)``), (3) full rows with the 4 history and
8 future frames of every row rendered, (4) the ``InstructSceneSim`` builder writing those rows (PNG encoding
and Arrow writing included). Reports wall and CPU time (the CPU may be shared with other jobs; CPU time is
the steadier number) and the share of the time spent rendering.
"""

from __future__ import annotations

import argparse
import time

from vega_hf.sim import SimConfig, generate_scene


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num-scenes", type=int, default=40)
    p.add_argument("--first-seed", type=int, default=20_000_000)
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--height", type=int, default=144)
    args = p.parse_args(argv)
    cfg = SimConfig(image_width=args.width, image_height=args.height)
    seeds = range(args.first_seed, args.first_seed + args.num_scenes)
    generate_scene(seeds[0], cfg)  # warm-up (imports, caches)

    scenes, w1, c1 = _timed(lambda: [generate_scene(s, cfg) for s in seeds])
    rows, w2, c2 = _timed(lambda: [r for s in seeds for r in generate_scene(s, cfg).to_examples(render=False)])
    full, w3, c3 = _timed(lambda: [r for s in seeds for r in generate_scene(s, cfg).to_examples(render=True)])
    n_rows = len(rows)
    n_images = sum(len(r["history_images"]) + len(r["future_images"]) for r in full)
    unique_images = args.num_scenes * 4 + sum(len(r["future_images"]) for r in full)  # history shared per scene
    print(f"InstructScene-Sim, {args.num_scenes} scenes, {n_rows} rows, images {args.width}x{args.height}")
    print(f"{'pass':<34}{'wall s':>8}{'cpu s':>8}{'rows/s (wall)':>15}{'rows/s (cpu)':>14}")
    print(f"{'scenes only (geometry)':<34}{w1:8.2f}{c1:8.2f}{n_rows / w1:15.1f}{n_rows / c1:14.1f}"
          f"   ({args.num_scenes / c1:.1f} scenes/s cpu)")
    print(f"{'rows without rendering':<34}{w2:8.2f}{c2:8.2f}{n_rows / w2:15.1f}{n_rows / c2:14.1f}")
    print(f"{'rows with rendering':<34}{w3:8.2f}{c3:8.2f}{n_rows / w3:15.1f}{n_rows / c3:14.1f}")
    render_cpu = max(c3 - c2, 1e-9)
    print(f"rendering: {unique_images} frames in {render_cpu:.2f} s cpu = {unique_images / render_cpu:.0f} frames/s, "
          f"{1000 * render_cpu / unique_images:.2f} ms/frame; share of the full pass {render_cpu / c3:.0%} "
          f"({n_images} images stored, history frames shared by a scene's rows)")
    import tempfile

    from vega_hf.sim.dataset import InstructSceneSim

    with tempfile.TemporaryDirectory() as tmp:
        builder = InstructSceneSim(config_name="default", cache_dir=tmp, num_train_scenes=args.num_scenes,
                                   num_test_scenes=0, train_seed_start=args.first_seed,
                                   sim={"image_width": args.width, "image_height": args.height})
        _, w4, c4 = _timed(lambda: builder.download_and_prepare(num_proc=1))
    print(f"{'datasets builder (PNG + Arrow)':<34}{w4:8.2f}{c4:8.2f}{n_rows / w4:15.1f}{n_rows / c4:14.1f}"
          f"   (rendering {render_cpu / c4:.0%} of it)")
    del scenes


if __name__ == "__main__":
    main()
