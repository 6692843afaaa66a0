"""vega-hf vs the authors' code (github zuosc19/Vega), side by side in one run, on the same weights.

    python benchmarks/bench_vs_release.py [--release-python /work/oracle/release-venv/bin/python]
        [--release-src /work/oracle/vega-release] [--repeats 2] [--frame-size 1920x1080] [--threads 1]
        [--image-steps 50] [--json out.json]

Their side runs in a subprocess of the release oracle's virtualenv (tools/release_oracle/README.md: their code
extracted outside the repository, transformers 4.49, patched at run time by ``release_patches.py`` to run on a
CPU in float32). That subprocess builds a model at the small geometry with THEIR classes (Bagel with their
Qwen2 MoT layers, SigLIP-navit, the FLUX ``AutoEncoder`` at the real FLUX.1 geometry: ch 128, ch_mult
1/2/4/4, 2 ResNet blocks per level), random weights rounded to bf16, and saves it in the release layout; this
process converts that folder with ``vega-hf convert vega --dtype fp32``, so both sides run the same float32
values. Small geometry: LLM width 256, 4 layers, 4 heads / 2 KV heads of 64, act expert 128 / 512; SigLIP width
64, 2 layers; VAE 256x144 and ViT 224x126 inputs from 1920x1080 frames (4 x (144 + 144) history tokens).

Cases (settings of their inference_action.py: 20 points, shift 3, CFG text 4 / image 2, 3 contexts):

  cold      one plan from 4 new frames
  sliding   one plan whose window shares 3 frames with the previous call (vega-hf: frame cache on, steady
            state; their code has no cache and pays a full plan)
  best-of-6 6 plans of one scene (vega-hf: num_trajectories=6 on one shared prefix; theirs: 6 calls)
  image     a plan and the future image after it (``--image-steps`` points, scales 4 / 2 / 2; theirs:
            inference_action + inference_image)
  best-of-6-sliding  (vega-hf only) best-of-6 on a sliding window; its ratio is against their best-of-6,
            which is the same six calls whether or not the window slides

The cases alternate, and so does the side that goes first in each round (load from other jobs spreads over
both); ratios use each side's minimum, medians are printed too, with the load average before every timing.
Without the oracle environment (no ``--release-python`` / release sources), vega-hf is timed alone on a
small pipeline built here (same geometry) and the output says so.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORACLE_TOOLS = HERE.parent / "tools" / "release_oracle"
DEFAULT_PYTHON = Path("/work/oracle/release-venv/bin/python")
DEFAULT_SRC = Path("/work/oracle/vega-release")
INSTRUCTION = "Turn left at the next intersection, then keep to the lane."
ACTION_KWARGS = dict(cfg_text_scale=4.0, cfg_img_scale=2.0, cfg_act_scale=2.0, cfg_interval=[0.0, 1.0],
                     timestep_shift=3.0, num_timesteps=20, cfg_renorm_min=0.0, cfg_renorm_type="text_channel",
                     enable_taylorseer=False)
# The small geometry in the release's config vocabulary (tools/release_oracle/tiny_release.py names).
SMALL = dict(
    LLM=dict(vocab_size=1024, hidden_size=256, intermediate_size=1024, num_hidden_layers=4, num_attention_heads=4,
             num_key_value_heads=2),
    ACT=dict(action_hidden_size=128, action_intermediate_size=512),
    VIT=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=3, num_attention_heads=2),  # 3 - 1 used
    VAE=dict(ch=128, ch_mult=[1, 2, 4, 4], num_res_blocks=2),
)
CASES = ("cold", "sliding", "best-of-6", "image", "best-of-6-sliding")
RELEASE_CASE = {"best-of-6-sliding": "best-of-6"}  # vega-hf-only cases: the release timing their ratio uses


def load() -> str:
    """The 1-minute load average."""
    return open("/proc/loadavg").read().split()[0]


def scene_frames(n: int, size: tuple[int, int]) -> list:
    """``n`` consecutive synthetic frames (PIL RGB) of ``size``: the oracle's road scene when its tools are
    here (arithmetic only, identical on both sides), else smooth random images."""
    if (ORACLE_TOOLS / "frames.py").is_file():
        sys.path.insert(0, str(ORACLE_TOOLS))
        import frames as fr

        return [fr.synthetic_frame(*size, k) for k in range(n)]
    import numpy as np
    from PIL import Image

    g = np.random.default_rng(0)
    return [Image.fromarray(g.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)) for _ in range(n)]


# ----------------------------------------------------------------------------------------------- their side
def worker(args) -> None:
    """Runs in the oracle venv: build + save the release-layout model, then answer timing requests on stdin."""
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ORACLE_TOOLS))
    import release_patches as rp
    import tiny_release as tr

    for name, values in SMALL.items():  # tiny_release reads its geometry from these module globals
        getattr(tr, name).update(values)
    ns = rp.import_release(args.release_src)
    root = Path(args.out)
    prompt = ns.drive_dataset_backend.INSTRUCTION_TEMPLATE.format(instruction=INSTRUCTION)
    tr.write_tokenizer(root, [prompt, ns.drive_dataset_backend.DEFAULT_INSTRUCTION, INSTRUCTION] * 4)
    model, vae, _ = tr.build_model(ns, args.seed)
    tr.save_release(root, model, vae)
    tr.load_release(root, model, vae)
    rp.posterior_mean(vae)
    tokenizer = ns.qwen2.Qwen2Tokenizer.from_pretrained(str(root))
    tokenizer, new_token_ids, _ = ns.data_utils.add_special_tokens(tokenizer)
    inf = ns.inferencer.InterleaveInferencerAction(
        model=model, vae_model=vae, tokenizer=tokenizer, vae_transform=ns.transforms.ImageTransform(256, 128, 16),
        vit_transform=ns.transforms.ImageTransform(224, 112, 14), new_token_ids=new_token_ids, device="cpu")
    frames = scene_frames(args.num_frames, args.frame_size)
    image_kwargs = dict(ACTION_KWARGS, num_timesteps=args.image_steps)

    def plan(window):
        return inf.inference_action(images=window, instruction=prompt, **ACTION_KWARGS)

    def run(case, start):
        window = frames[start:start + 4]
        if case == "best-of-6":
            return [plan(window) for _ in range(6)]
        action = plan(window)
        if case == "image":
            inf.inference_image(images=window, instruction=prompt, action=action, **image_kwargs)

    print(json.dumps({"ready": str(root), "torch": torch.__version__}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        with torch.no_grad():
            start = time.perf_counter()
            run(req["case"], req["start"])
            print(json.dumps({"s": time.perf_counter() - start}), flush=True)


class Release:
    """The worker subprocess: ``time(case, start)`` -> seconds of their code."""

    def __init__(self, python: str, src: str, out: Path, args):
        cmd = [python, str(Path(__file__).resolve()), "--worker", "--release-src", src, "--out", str(out),
               "--threads", str(args.threads), "--frame-size", f"{args.frame_size[0]}x{args.frame_size[1]}",
               "--num-frames", str(args.num_frames), "--image-steps", str(args.image_steps)]
        env = {**os.environ, "PYTHONPATH": ""}  # their code must not see this package's environment
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        self.info = json.loads(self._read())

    def _read(self) -> str:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the release worker exited (code {self.proc.wait()}); see its stderr above")
        return line

    def time(self, case: str, start: int) -> float:
        self.proc.stdin.write(json.dumps({"case": case, "start": start}) + "\n")
        self.proc.stdin.flush()
        return json.loads(self._read())["s"]

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


# ------------------------------------------------------------------------------------------------ our side
def our_pipeline(release_dir: Path | None, tmp: Path):
    """The converted release folder (fp32), or without one a small pipeline of the same geometry."""
    import torch

    from vega_hf import VegaPipeline

    if release_dir is not None:
        from vega_hf.commands.cli import main as cli_main

        out = tmp / "converted"
        if cli_main(["convert", "vega", "--src", str(release_dir), "--out", str(out), "--dtype", "fp32"]) != 0:
            raise RuntimeError("vega-hf convert vega failed")
        pipe = VegaPipeline.from_pretrained(str(out))
    else:
        sys.path.insert(0, str(HERE))
        from bench_plan import build_pipeline, make_vae

        pipe = build_pipeline("tiny", "cpu")
        pipe.vae = make_vae("flux", norm_num_groups=32)  # the FLUX.1 encoder geometry, as on their side
    pipe.set_progress_bar_config(disable=True)
    return pipe.to(torch.float32)


class Ours:
    """``time(case, start)`` -> seconds of vega-hf with the release's settings."""

    KW = dict(num_inference_steps=20, timestep_shift=3.0, text_guidance_scale=4.0, image_guidance_scale=2.0)

    def __init__(self, pipe, frames, image_steps: int):
        self.pipe, self.frames, self.image_steps = pipe, frames, image_steps
        self.cache = pipe.enable_frame_cache(max_frames=8)

    def time(self, case: str, start: int) -> float:
        import torch

        pipe, window = self.pipe, self.frames[start:start + 4]
        kw = dict(self.KW, generator=torch.Generator().manual_seed(start))
        if case.endswith("sliding"):
            pipe.frame_cache = self.cache
            pipe(self.frames[start - 1:start + 3], INSTRUCTION, **kw)  # the previous call (untimed)
        else:
            pipe.frame_cache = None  # cold: every frame encoded
        if case.startswith("best-of-6"):
            kw.update(num_trajectories=6, select="medoid")
        if case == "image":
            kw.update(generate_future_image=True, future_num_inference_steps=self.image_steps, output_type="pil")
        begin = time.perf_counter()
        pipe(window, INSTRUCTION, **kw)
        return time.perf_counter() - begin


# ---------------------------------------------------------------------------------------------------- main
def measure(sides: dict, repeats: int, cases=CASES) -> dict:
    """{side: timer} -> {case: {side: [(s, load)]}}; rounds alternate the side that goes first."""
    results = {c: {s: [] for s in sides} for c in cases}
    names = list(sides)
    start = 1  # window start; each timing gets a fresh window (so "sliding" always has exactly one new frame)
    for r in range(repeats):
        for case in cases:
            for side in (names if r % 2 == 0 else names[::-1]):
                if side == "release" and case in RELEASE_CASE:
                    continue
                before = load()
                results[case][side].append((sides[side].time(case, start), before))
                print(f"  round {r} {case:9s} {side:7s} {results[case][side][-1][0]:7.2f} s  load {before}",
                      flush=True)
            start += 1
    return results


def report(results: dict, alone: bool) -> dict:
    summary = {}
    print(f"\n{'case':10s} {'vega-hf min / median':>22s} {'release min / median':>22s} {'speed-up':>9s}")
    for case, by_side in results.items():
        ours = [t for t, _ in by_side["vega-hf"]]
        row = {"vega-hf": (min(ours), statistics.median(ours)), "loads": sorted({ld for s in by_side.values()
                                                                                 for _, ld in s}, key=float)}
        line = f"{case:10s} {min(ours):9.2f} / {statistics.median(ours):9.2f} s"
        if not alone:
            theirs = [t for t, _ in results[RELEASE_CASE.get(case, case)]["release"]]
            row["release"] = (min(theirs), statistics.median(theirs))
            row["ratio"] = min(theirs) / min(ours)
            line += f" {min(theirs):9.2f} / {statistics.median(theirs):9.2f} s {row['ratio']:8.1f}x"
        summary[case] = row
        print(line + f"   (load {row['loads'][0]}-{row['loads'][-1]})")
    if alone:
        print("\nrelease oracle environment not found: vega-hf timed alone (no ratios)")
    return summary


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--release-python", default=None, help=f"the oracle venv's python (default {DEFAULT_PYTHON})")
    ap.add_argument("--release-src", default=str(DEFAULT_SRC), help="the authors' code, extracted")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--frame-size", default="1920x1080")
    ap.add_argument("--image-steps", type=int, default=50, help="points of the future-image grid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of " + ", ".join(CASES))
    ap.add_argument("--json", default=None, help="also write the summary here")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--num-frames", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.frame_size = tuple(int(v) for v in args.frame_size.lower().split("x"))
    args.cases = [c for c in args.cases.split(",") if c]
    if not args.cases or set(args.cases) - set(CASES):
        ap.error(f"--cases: expected a comma-separated subset of {', '.join(CASES)}, got {args.cases}")
    args.num_frames = args.num_frames or 4 + 1 + args.repeats * len(CASES)
    if args.worker:
        return worker(args)
    import torch

    torch.set_num_threads(args.threads)
    python = args.release_python or (str(DEFAULT_PYTHON) if DEFAULT_PYTHON.is_file() else None)
    have = (python and Path(python).is_file() and Path(args.release_src, "inferencer.py").is_file()
            and (ORACLE_TOOLS / "release_patches.py").is_file())
    print(f"threads {args.threads}, frames {args.frame_size[0]}x{args.frame_size[1]}, repeats {args.repeats}, "
          f"image steps {args.image_steps}, cpu {os.cpu_count()} cores, load {load()}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        release = Release(python, args.release_src, tmp / "release", args) if have else None
        if release is not None:
            print(f"release side: {python} ({args.release_src}), torch {release.info['torch']}")
        pipe = our_pipeline(tmp / "release" if release else None, tmp)
        frames = scene_frames(args.num_frames, args.frame_size)
        sides = {"vega-hf": Ours(pipe, frames, args.image_steps)}
        if release is not None:
            sides["release"] = release
        sides["vega-hf"].time("sliding", 1)  # warm-up: one untimed plan each (and the frame cache's one probe)
        if release is not None:
            release.time("cold", 0)
        results = measure(sides, args.repeats, args.cases)
        if release is not None:
            release.close()
    summary = report(results, release is None)
    if args.json:
        from vega_hf.utils.io import write_json_atomic

        write_json_atomic(args.json, {"args": {k: v for k, v in vars(args).items()}, "summary": summary})


if __name__ == "__main__":
    main()
