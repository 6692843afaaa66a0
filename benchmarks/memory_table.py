"""Memory of the 7B Vega model, COMPUTED from parameter counts of ``VegaConfig.vega_7b()`` on the meta device.

No GPU was used: every number is arithmetic on exact parameter / buffer counts plus the stated assumptions
(token counts of architecture.md §4-§5, bf16 = 2 bytes, AdamW with fp32 master weights). CUDA context
(~0.5 GiB), allocator fragmentation and NCCL buffers are not included. Prints a Markdown table.

    python benchmarks/memory_table.py
"""

from __future__ import annotations

import torch

from vega_hf import VegaConfig, VegaModel

GIB = 2**30
PROMPT_TOKENS = 100  # Qwen2.5 tokens of the prompt template + a short instruction (estimate)


def counts():
    from vega_hf.testing_utils import tiny_flux_vae
    from vega_hf.training.lora import apply_lora, count_parameters
    from vega_hf.training.config import LoraSection

    config = VegaConfig.vega_7b()
    with torch.device("meta"):
        model = VegaModel(config)
        vae = tiny_flux_vae(None, block_out_channels=(128, 256, 512, 512), layers_per_block=2,
                            norm_num_groups=32)  # the FLUX.1 geometry
    params = sum(p.numel() for p in model.parameters())
    buffers = sum(b.numel() for b in model.buffers() if b.dtype.is_floating_point)
    layer = sum(p.numel() for p in model.layers[0].parameters())
    vit_layers = sum(p.numel() for p in model.vit_model.encoder.layers.parameters())
    root = params - layer * config.num_hidden_layers - vit_layers
    vae_params = sum(p.numel() for p in vae.parameters())
    with torch.device("meta"):
        lora = count_parameters(apply_lora(VegaModel(config), LoraSection()))["trainable"]
    return config, dict(params=params, buffers=buffers, layer=layer, root=root, vae=vae_params, lora=lora)


def table() -> str:
    config, n = counts()
    kv_heads, d, layers = config.num_key_value_heads, config.head_dim, config.num_hidden_layers
    hidden, mlp = config.und_config.hidden_size, config.und_config.intermediate_size
    frame = 2 * (144 + 2)  # VAE block + ViT block per history frame (markers included), 256x144 / 224x126
    prefix = 4 * frame + 2 * PROMPT_TOKENS  # history shared by cond / no-text contexts + the no-image prompt
    train_tokens = 4 * frame + PROMPT_TOKENS + 2 * 10 + 146  # + noisy / clean action blocks + future image
    kv_per_token = layers * 2 * kv_heads * d * 2  # bf16 K and V of every layer
    act_peak = lambda tokens: tokens * (4 * hidden + 3 * mlp) * 2  # noqa: E731  (one layer's live activations)
    weights = (n["params"] + n["buffers"]) * 2
    vae = n["vae"] * 2
    rows = []
    rows.append(("bf16 weights (VegaModel + FLUX VAE)", weights + vae,
                 f"{n['params'] / 1e9:.2f} B params + {n['buffers'] / 1e6:.0f} M table entries, VAE "
                 f"{n['vae'] / 1e6:.0f} M params, 2 bytes each"))
    infer = weights + vae + prefix * kv_per_token + act_peak(prefix)
    rows.append(("inference, 1 GPU (1 scene, 3 CFG contexts, N = 6 plans)", infer,
                 f"weights + KV cache of {prefix} prefix tokens ({kv_per_token / 2**10:.0f} KiB/token) + one "
                 "layer's prefill activations; the 6 x 3 x 10 action tokens per step are negligible"))
    ckpt_acts = train_tokens * hidden * 2 * layers + act_peak(train_tokens)
    lora = weights + vae + n["lora"] * 16 + ckpt_acts
    rows.append(("LoRA fine-tuning, 1 GPU (r = 16 on act + gen, bf16 frozen base, act. checkpointing)", lora,
                 f"frozen bf16 base + {n['lora'] / 1e6:.1f} M trainable x 16 B (fp32 weight, grad, AdamW m, v) "
                 f"+ {train_tokens}-token sample: layer inputs saved x {layers} + one layer recomputed"))
    shards = 8
    unit = 2 * n["layer"] * 2  # bf16 gathered decoder layer, current + prefetched
    root = n["root"] * 2  # the root FSDP unit (embeddings, lm_head, connector, ...) gathered in bf16
    full = n["params"] * 16 / shards + unit + root + ckpt_acts + vae
    rows.append(("full fine-tuning, FSDP full / hybrid shard on 8 GPUs, per GPU (no EMA)", full,
                 f"{n['params'] / 1e9:.2f} B x 16 B / 8 + gathered bf16 units ({unit / GIB:.1f} GiB layers, "
                 f"{root / GIB:.1f} GiB root) + checkpointed activations + frozen VAE"))
    rows.append(("... plus the fp32 EMA copy the paper keeps (0.9999), sharded", full + n["params"] * 4 / shards,
                 "+ 4 B / param / 8"))
    lines = ["| setting | memory | how (all computed, none measured) |", "|---|---|---|"]
    lines += [f"| {name} | {value / GIB:.1f} GiB | {how} |" for name, value, how in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    print(table())
