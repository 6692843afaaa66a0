"""The encoder path of a plan on CPU, option by option: what each costs and how far it moves the latents / plan.

    python benchmarks/bench_encoders.py [--repeats 3] [--threads 1] [--frame-size 1920x1080] [--bf16-size 64x32]
                                        [--compile]

Model: ``VegaConfig.small()`` (bench_plan.py) with the FLUX.1 encoder geometry (ch 128, 1/2/4/4, 2 ResNet
blocks per level, GroupNorm 32; random weights), 4 frames of ``--frame-size`` -> VAE 256x144, ViT 224x126.
Variants, timed round-robin (one untimed warm-up each; minimum and median; load average beside each):

  resize        PIL-bicubic resize of the 4 frames to the VAE and ViT sizes (preprocess_frames)
  vae-4         the 4 frames in one batch, default path (fp32, contiguous)        [the uncached plan]
  vae-4-cl      the same, channels-last weights and input (oneDNN's preferred layout)
  vae-4-mkldnn  the same through torch.utils.mkldnn.to_mkldnn (weights prepacked for oneDNN)
  vae-1-pad     one frame padded to a batch of 2                                  [the cache before issue 21]
  vae-1-single  one frame alone in the batched layout (encoders.batched_layout)   [the cache now]
  vit-4         the model's ViT on the 4 frames (encode_vit_patches inside a prefix, measured by a hook)
  plan          a whole uncached plan (20 points, 3 CFG contexts), for the shares

Only the default and vae-1-single are what the package runs (pipelines/vega/encoders.py says why the rest was
not kept). bf16 autocast is timed on one ``--bf16-size`` frame (it is emulated without AVX512-BF16 / AMX) and
its accuracy measured against fp32: max |latent| difference on the FLUX encoder, and the max pose difference of
small-model plans (tiny VAE, same noise). ``--compile`` adds ``torch.compile`` of the encoder (compile time and
steady state).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_plan import build_pipeline, make_vae  # noqa: E402

from vega_hf.models.vega import modeling_vega  # noqa: E402
from vega_hf.models.vega.image_processing import preprocess_frames  # noqa: E402
from vega_hf.pipelines.vega.encoders import encode_frames  # noqa: E402

INSTRUCTION = "Turn left at the next intersection."
PLAN = dict(num_inference_steps=20, timestep_shift=3.0, text_guidance_scale=4.0, image_guidance_scale=2.0)


def encode_variant(vae, px, channels_last=None, bf16=False) -> torch.Tensor:
    """Posterior-mean model latents (float32) through ``channels_last`` (a channels-last copy of ``vae``) or
    under bf16 autocast; the measured-and-dropped variants."""
    if channels_last is not None:
        vae, px = channels_last, px.contiguous(memory_format=torch.channels_last)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        z = vae.encode(px).latent_dist.mode()
    return ((z.float() - vae.config.shift_factor) * vae.config.scaling_factor).contiguous()


def load() -> str:
    return open("/proc/loadavg").read().split()[0]


def frames_of(size, n=4, seed=0):
    g = np.random.default_rng(seed)
    base = g.integers(0, 256, (size[1] // 8, size[0] // 8, 3), dtype=np.uint8)  # smooth-ish: upsampled noise
    from PIL import Image

    return [Image.fromarray(np.roll(base, 3 * k, axis=1)).resize(size, Image.BILINEAR) for k in range(n)]


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def vit_timer(pipe, scene):
    """Seconds of the ViT inside one prefill (a wrapper around encode_vit_patches)."""
    spent = []
    inner = modeling_vega.encode_vit_patches

    def wrapped(*a, **k):
        start = time.perf_counter()
        out = inner(*a, **k)
        spent.append(time.perf_counter() - start)
        return out

    def run():
        modeling_vega.encode_vit_patches = wrapped
        try:
            pipe([scene], INSTRUCTION, num_inference_steps=2, generator=torch.Generator().manual_seed(0))
        finally:
            modeling_vega.encode_vit_patches = inner
        return spent.pop()

    return run


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--frame-size", default="1920x1080")
    ap.add_argument("--bf16-size", default="64x32", help="VAE input of the bf16 timing (W x H)")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--bf16-only", action="store_true", help="only the bf16 timing and accuracy")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    size = tuple(int(v) for v in args.frame_size.lower().split("x"))
    pipe = build_pipeline("tiny", "cpu")
    pipe.vae = vae = make_vae("flux", norm_num_groups=32)
    if args.bf16_only:
        return bf16_report(vae, tuple(int(v) for v in args.bf16_size.lower().split("x")))
    config, scene = pipe.model.config, frames_of(size)
    vae_px, _ = preprocess_frames(scene, config)
    mk = copy.deepcopy(vae)
    from torch.utils import mkldnn

    mk.encoder = mkldnn.to_mkldnn(mk.encoder)
    cl = copy.deepcopy(vae).to(memory_format=torch.channels_last)
    vit = vit_timer(pipe, scene)
    cases = {
        "resize": lambda: timed(lambda: preprocess_frames(scene, config)),
        "vae-4": lambda: timed(lambda: encode_frames(vae, vae_px)),
        "vae-4-cl": lambda: timed(lambda: encode_variant(vae, vae_px, cl)),
        "vae-4-mkldnn": lambda: timed(lambda: mk.encode(vae_px).latent_dist.mean),
        "vae-1-pad": lambda: timed(lambda: encode_frames(vae, vae_px[:1].repeat(2, 1, 1, 1))),
        "vae-1-single": lambda: timed(lambda: encode_frames(vae, vae_px[:1], single=True)),
        "vit-4": vit,
        "plan": lambda: timed(lambda: pipe([scene], INSTRUCTION, **PLAN, generator=torch.Generator().manual_seed(0))),
    }
    if args.compile:
        compiled = copy.deepcopy(vae)
        compiled.encoder = torch.compile(compiled.encoder, dynamic=False)
        with torch.no_grad():
            print(f"torch.compile: first call (compiles) {timed(lambda: compiled.encode(vae_px)):.1f} s", flush=True)
        cases["vae-4-compiled"] = lambda: timed(lambda: compiled.encode(vae_px).latent_dist.mean)
    with torch.no_grad():
        ref = encode_frames(vae, vae_px)
        mean = vae.encode(vae_px).latent_dist.mean
        print(f"max |latent - default|: channels-last {(encode_variant(vae, vae_px, cl) - ref).abs().max():.2e}, "
              f"mkldnn {(mk.encode(vae_px).latent_dist.mean - mean).abs().max() * vae.config.scaling_factor:.2e}, "
              f"single {(encode_frames(vae, vae_px[:1], single=True) - ref[:1]).abs().max():.0e}", flush=True)
        times = {name: [] for name in cases}
        for name, fn in cases.items():
            fn()  # warm-up
        for r in range(args.repeats):
            for name, fn in cases.items():
                before = load()
                times[name].append((fn(), before))
                print(f"  round {r} {name:14s} {times[name][-1][0]:7.3f} s  load {before}", flush=True)
    print(f"\n{'variant':14s} {'min s':>8s} {'median s':>9s}  loads")
    for name, ts in times.items():
        s = [t for t, _ in ts]
        print(f"{name:14s} {min(s):8.3f} {statistics.median(s):9.3f}  {' '.join(sorted({l for _, l in ts}))}")
    bf16_report(vae, tuple(int(v) for v in args.bf16_size.lower().split("x")))


@torch.no_grad()
def bf16_report(vae, size) -> None:
    """bf16 autocast: time and latent error of the FLUX encoder on one ``size`` frame; plan error on the small
    model (tiny VAE in bf16, 6 plans, same noise)."""
    px = torch.rand(1, 3, size[1], size[0], generator=torch.Generator().manual_seed(0)) * 2 - 1
    ref = encode_variant(vae, px)
    fp32_s, bf_s = timed(lambda: encode_variant(vae, px)), timed(lambda: encode_variant(vae, px, bf16=True))
    err = (encode_variant(vae, px, bf16=True) - ref).abs().max().item()
    print(f"\nbf16 autocast, FLUX encoder, 1 frame {size[0]}x{size[1]}: fp32 {fp32_s:.2f} s, bf16 {bf_s:.2f} s "
          f"(load {load()}); max |latent diff| {err:.3g} (latent std {ref.std():.3g})", flush=True)
    pipe = build_pipeline("tiny", "cpu")
    scene, kw = frames_of((1920, 1080), seed=1), dict(PLAN, num_trajectories=6)
    a = pipe([scene], INSTRUCTION, generator=torch.Generator().manual_seed(0), **kw)
    encode = pipe.vae.encode
    pipe.vae.encode = torch.autocast("cpu", dtype=torch.bfloat16)(encode)
    b = pipe([scene], INSTRUCTION, generator=torch.Generator().manual_seed(0), **kw)
    pipe.vae.encode = encode
    lat_a = pipe.encode_history([scene])[0]
    pipe.vae.encode = torch.autocast("cpu", dtype=torch.bfloat16)(encode)
    lat_b = pipe.encode_history([scene])[0]
    print(f"bf16 autocast, small model + tiny VAE: max |latent diff| {(lat_a - lat_b).abs().max():.3g}; 6 plans: "
          f"max |pose diff| {np.abs(a.trajectories - b.trajectories).max():.3g} (m / rad), max |normalised action "
          f"diff| {np.abs(a.actions - b.actions).max():.3g}")


if __name__ == "__main__":
    main()
