"""Planning cost of VegaPipeline: the cached prefix vs the denoising loop, best-of-N and the no-cache reference.

Model: ``VegaConfig.small()`` (width 256, 4 layers) with the paper token layout: 4 history frames of
1920x1080 pixels -> 144 VAE tokens (256x144, FLUX-style 8x VAE, 2x2 patches) + 144 ViT patches (224x126) each,
plus the prompt. Random weights (timing only). Cases, each one full pipeline call unless noted:

  resize     resize the 4 frames to the VAE and ViT sizes (``--frame-size`` input, 1920x1080 by default)
  prefix     resize + VAE-encode the 4 frames, prefill the prefix of the 3 CFG contexts (cond / no-text /
             no-image; the history is stored once and shared by cond and no-text)
  plan       a full plan: prefix + 19 Euler steps x 3 CFG branches in one batched forward per step
  best-of-6  the same with num_trajectories=6 (6 x 3 noisy action blocks per step, one shared prefix)
  no-cache   the reference that recomputes every token (ViT and decoder) at every one of the 19 steps
  image      (extra) plan + future image: 49 steps x 4 image contexts after appending the clean plan

    python benchmarks/bench_plan.py [--repeats 6] [--vae tiny|quarter|flux] [--frame-size 1920x1080]
                                    [--threads N] [--device cpu|cuda]

Each case gets one warm-up call, then ``--repeats`` calls (no-cache and image: a third), all cases interleaved
round-robin; the ratios use the minimum (the least disturbed call on a shared CPU), medians are printed too.
Targets (issue 4): plan <= 2x prefix; best-of-6 <= 1.5x plan; cached plan >= 8x faster than no-cache.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from diffusers import AutoencoderKL, FlowMatchEulerDiscreteScheduler

from vega_hf import VegaConfig, VegaModel
from vega_hf.pipelines.vega.input_checks import check_request
from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline
from vega_hf.testing_utils import tiny_flux_vae
from vega_hf.models.vega.image_processing import preprocess_frames
from vega_hf.models.vega.tokenization import offline_tokenizer

INSTRUCTION = "Turn left at the next intersection."
# FLUX-layout VAEs (16 latent channels, 8x downsampling): block widths, layers per block. "flux" is the real
# FLUX.1 geometry; in the 7B model its encoder is a few per cent of the prefix FLOPs (rough estimate: ~0.7 of
# ~20 TFLOP for 4 frames). "tiny" keeps about that proportion for
# the small model (the default); "quarter" is the FLUX layout at a quarter of its width (VAE-heavy).
VAES = {"tiny": ((8, 16, 16, 16), 1), "quarter": ((32, 64, 128, 128), 1), "flux": ((128, 256, 512, 512), 2)}


def make_vae(vae_kind: str, norm_num_groups: int = 8) -> AutoencoderKL:
    """A FLUX-layout ``AutoencoderKL`` of one of the :data:`VAES` geometries (random weights)."""
    widths, layers = VAES[vae_kind]
    return tiny_flux_vae(None, block_out_channels=widths, layers_per_block=layers, norm_num_groups=norm_num_groups,
                         sample_size=256)


def build_pipeline(vae_kind: str, device: str, config: VegaConfig | None = None) -> VegaPipeline:
    """``config`` (default ``VegaConfig.small()``) with random weights, sdpa attention, a ``vae_kind`` VAE."""
    torch.manual_seed(0)
    config = config or VegaConfig.small()
    config._attn_implementation = "sdpa"
    model = VegaModel(config).eval()
    vae = make_vae(vae_kind)
    pipe = VegaPipeline(model, vae, FlowMatchEulerDiscreteScheduler(shift=3.0), offline_tokenizer(config.vocab_size))
    pipe.set_progress_bar_config(disable=True)
    return pipe.to(device)


def measure(cases: dict, device: str) -> dict:
    """{name: (fn, repeats)} -> {name: (min s, median s)}. One warm-up call each, then the cases run
    round-robin so that load from other jobs on a shared CPU spreads over all of them; the minimum is the
    least disturbed call and is what the ratios use."""
    def once(fn):
        if device == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - start

    for fn, _ in cases.values():
        fn()
    times = {name: [] for name in cases}
    for round_ in range(max(r for _, r in cases.values())):
        for name, (fn, repeats) in cases.items():
            if round_ < repeats:
                times[name].append(once(fn))
    return {name: (min(t), statistics.median(t)) for name, t in times.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=6, help="timed calls per case (no-cache, image: a third)")
    parser.add_argument("--vae", choices=tuple(VAES), default="tiny")
    parser.add_argument("--frame-size", default="1920x1080", help="input frame WIDTHxHEIGHT (CAM_F0: 1920x1080)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    pipe = build_pipeline(args.vae, args.device)
    rng = np.random.default_rng(0)
    width, height = (int(v) for v in args.frame_size.lower().split("x"))
    frames = [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(4)]
    gen = lambda: torch.Generator("cpu").manual_seed(0)  # noqa: E731

    def prefix(stop: str = "decoder"):
        with torch.no_grad():
            request = check_request(pipe.model.config, frames, INSTRUCTION, None, None)
            if stop == "resize":
                return preprocess_frames(request.frames[0], pipe.model.config)
            lat, pix = pipe.encode_history(request.frames)
            if stop == "decoder":
                pipe.prepare_prefix(request, lat, pix, {"cond", "no_text", "no_image"})

    call = lambda **kw: pipe(frames, INSTRUCTION, generator=gen(), **kw)  # noqa: E731
    r, few = args.repeats, max(1, args.repeats // 3)
    t = measure({
        "resize": (lambda: prefix("resize"), r),
        "resize + VAE": (lambda: prefix("vae"), r),
        "prefix": (prefix, r),
        "plan": (call, r),
        "best-of-6": (lambda: call(num_trajectories=6), r),
        "no-cache": (lambda: call(use_kv_cache=False), few),
        "plan + image": (lambda: call(generate_future_image=True), few),
    }, args.device)
    p = pipe.model.config
    print(f"VegaConfig.small (width {p.und_config.hidden_size}, {p.num_hidden_layers} layers), {args.vae} VAE "
          f"{VAES[args.vae][0]}, frames {width}x{height}, device {args.device}, torch {torch.__version__}, "
          f"threads {torch.get_num_threads()}, fp32, sdpa")
    print(f"{'case':<14} {'min ms':>9} {'median ms':>10} {'x prefix':>9}")
    for name, (best, med) in t.items():
        print(f"{name:<14} {best * 1e3:>9.1f} {med * 1e3:>10.1f} {best / t['prefix'][0]:>9.2f}")
    b = {name: best for name, (best, _) in t.items()}
    checks = [
        ("full plan / prefix", b["plan"] / b["prefix"], "<=", 2.0),
        ("best-of-6 / plan", b["best-of-6"] / b["plan"], "<=", 1.5),
        ("no-cache / plan (cache speed-up)", b["no-cache"] / b["plan"], ">=", 8.0),
    ]
    for name, value, op, target in checks:
        ok = value <= target if op == "<=" else value >= target
        print(f"{name:<34} {value:>6.2f}  target {op} {target:<4} {'ok' if ok else 'MISSED'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
