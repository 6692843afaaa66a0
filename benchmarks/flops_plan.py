"""Floating-point work of a VegaPipeline plan, counted: why best-of-6 / plan depends on the model's geometry.

``bench_plan.py`` times a plan, best-of-6 and the prefix on ``VegaConfig.small``; this script counts the FLOPs
the same calls execute (``torch.utils.flop_counter.FlopCounterMode`` over a real call, with a formula for the
CPU flash-attention kernel, which the counter does not know) and prints the FLOP ratio best-of-6 / plan:

  small   ``VegaConfig.small()`` exactly as bench_plan builds it (width 256, 4 layers, tiny VAE)
  7b      the paper geometry (Qwen2.5-7B und/gen experts, 256-wide act expert, SigLIP so400m cut to 26
          layers, FLUX VAE), estimated: the small run's FLOPs per module family (decoder linear per expert,
          decoder attention, ViT linear / attention, the rest), split into the prefix part and the part per
          trajectory (from N = 1 vs N = 6), each scaled by its weight or heads x head_dim ratio and layer
          ratio; the FLUX encoder is counted on the meta device. The token layout is the same in both.

Layers add a fixed amount of work each (what the scaling relies on): checked on the small config, where the
count extended from 1- and 2-layer builds must equal that of the 4-layer build (printed as "check").

    python benchmarks/flops_plan.py [--geometry small|7b|both]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_plan import INSTRUCTION, build_pipeline, make_vae  # noqa: E402

from vega_hf import VegaConfig  # noqa: E402


def _sdpa_cpu_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """The CPU flash kernel computes every (query, key) pair, masked or not: QK^T and PV."""
    b, h, lq, d = query_shape
    return 2 * b * h * lq * key_shape[-2] * (d + value_shape[-1])


MAPPING = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _sdpa_cpu_flops}


def count(pipe, frames, num_trajectories: int) -> int:
    """FLOPs of one pipeline call (plan only, 20-point grid, 3 CFG contexts)."""
    with torch.no_grad(), FlopCounterMode(display=False, custom_mapping=MAPPING) as counter:
        pipe(frames, INSTRUCTION, num_trajectories=num_trajectories, generator=torch.Generator().manual_seed(0))
    return counter.get_total_flops()


def small_config(layers: int = 4, vit_layers: int = 2) -> VegaConfig:
    config = VegaConfig.small(num_hidden_layers=layers)
    config.vision_config.num_hidden_layers = vit_layers
    return config


def extended_small(frames, layers: int, vit_layers: int) -> dict[int, float]:
    """{N: FLOPs} of the small config at ``layers`` / ``vit_layers``, extended linearly from 1- and 2-layer
    builds (checks that decoder and ViT layers add a fixed amount of work each)."""
    base, per_layer = {}, {}
    for n in (1, 6):
        base[n] = count(build_pipeline("tiny", "cpu", small_config(1, 1)), frames, n)
        per_layer[n] = count(build_pipeline("tiny", "cpu", small_config(2, 1)), frames, n) - base[n]
    per_vit_layer = count(build_pipeline("tiny", "cpu", small_config(1, 2)), frames, 1) - base[1]
    return {n: base[n] + (layers - 1) * per_layer[n] + (vit_layers - 1) * per_vit_layer for n in (1, 6)}


def families(pipe, frames, n: int) -> dict[str, float]:
    """FLOPs of one call split by module family (decoder linear per expert, decoder attention, ViT linear,
    ViT attention, VAE encoder, the rest)."""
    with torch.no_grad(), FlopCounterMode(display=False, custom_mapping=MAPPING) as counter:
        pipe(frames, INSTRUCTION, num_trajectories=n, generator=torch.Generator().manual_seed(0))
    flops = {k: sum(v.values()) for k, v in counter.get_flop_counts().items()}
    out = {f"linear_{e}": sum(flops.get(f"VegaDecoderLayer.experts.{e}.{m}", 0)
                              for m in ("q_proj", "k_proj", "v_proj", "o_proj", "mlp")) for e in ("und", "gen", "act")}
    out["attention"] = flops.get("VegaDecoderLayer.self_attn", 0)
    vit = {k: v for k, v in flops.items() if k.startswith("SiglipEncoder.layers.")}
    vit_linear = sum(v for k, v in vit.items() if k.endswith("_proj") or (k.endswith(".mlp") and k.count(".") == 3))
    out["vit_linear"] = vit_linear
    out["vit_attention"] = flops.get("SiglipEncoder", 0) - vit_linear
    out["vae"] = flops.get("Encoder", 0)
    out["rest"] = flops["Global"] - sum(out.values())
    return out


def _expert_weights(config: VegaConfig, expert: str) -> int:
    """Weights of one expert's projections and SwiGLU MLP in one layer (FLOPs per token / 2)."""
    e = config.expert_config(expert)
    hd, kv = config.num_attention_heads * config.head_dim, config.num_key_value_heads * config.head_dim
    return 2 * e.hidden_size * hd + 2 * e.hidden_size * kv + 3 * e.hidden_size * e.intermediate_size


def _vit_weights(v) -> int:
    return 4 * v.hidden_size**2 + 2 * v.hidden_size * v.intermediate_size


def flux_vae_flops(frames: int = 4) -> float:
    """FLOPs of the FLUX.1 VAE encoder on ``frames`` 256x144 frames, counted on the meta device."""
    with torch.device("meta"):
        vae = make_vae("flux", norm_num_groups=32)
        with FlopCounterMode(display=False) as counter:
            vae.encode(torch.empty(frames, 3, 144, 256))
    return counter.get_total_flops()


def estimate_7b(frames) -> dict[int, float]:
    """{N: FLOPs} of the paper geometry from the small config's per-family counts (same token layout): each
    family's prefix part and per-trajectory part scaled by its weight (linear) or heads x head_dim (attention)
    ratio and its layer ratio; the VAE is the FLUX encoder counted on the meta device."""
    small, big = small_config(), VegaConfig.vega_7b()
    pipe = build_pipeline("tiny", "cpu", small_config())
    f1, f6 = families(pipe, frames, 1), families(pipe, frames, 6)
    layers = big.num_hidden_layers / small.num_hidden_layers
    vit_layers = big.vision_config.num_hidden_layers / small.vision_config.num_hidden_layers
    width = big.und_config.hidden_size / small.und_config.hidden_size
    scale = {f"linear_{e}": layers * _expert_weights(big, e) / _expert_weights(small, e) for e in ("und", "gen", "act")}
    heads = (big.num_attention_heads * big.head_dim) / (small.num_attention_heads * small.head_dim)
    scale["attention"] = layers * heads
    scale["vit_linear"] = vit_layers * _vit_weights(big.vision_config) / _vit_weights(small.vision_config)
    scale["vit_attention"] = vit_layers * big.vision_config.hidden_size / small.vision_config.hidden_size
    scale["rest"] = width**2  # embedders and connectors: an upper bound (their widths grow at most this much)
    per_traj = {k: (f6[k] - f1[k]) / 5 for k in f1}
    prefix = {k: f1[k] - per_traj[k] for k in f1}
    p = sum(prefix[k] * scale[k] for k in scale) + flux_vae_flops()
    t = sum(per_traj[k] * scale[k] for k in scale)
    return {1: p + t, 6: p + 6 * t}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--geometry", choices=("small", "7b", "both"), default="both")
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8) for _ in range(4)]
    print(f"{'geometry':<34} {'plan GFLOP':>11} {'best-of-6 GFLOP':>16} {'best-of-6 / plan':>17}")
    if args.geometry in ("small", "both"):
        direct = {n: count(build_pipeline("tiny", "cpu", small_config()), frames, n) for n in (1, 6)}
        ext = extended_small(frames, 4, 2)
        for label, f in (("small (4 layers), counted", direct), ("small, check: extended from 1-2", ext)):
            print(f"{label:<34} {f[1] / 1e9:>11.2f} {f[6] / 1e9:>16.2f} {f[6] / f[1]:>17.3f}")
    if args.geometry in ("7b", "both"):
        f = estimate_7b(frames)
        label = "7b geometry, scaled estimate"
        print(f"{label:<34} {f[1] / 1e9:>11.0f} {f[6] / 1e9:>16.0f} {f[6] / f[1]:>17.3f}")
    print("target (issue 4, timed): best-of-6 <= 1.5 x one plan")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
