"""A tiny model built with the authors' own classes (Bagel, their Qwen2 MoT, SigLIP-navit, FLUX AutoEncoder) and
saved in the release layout (``ema.safetensors`` + ``ae.safetensors`` + ``llm_config.json`` +
``vit_config.json`` + Qwen2 tokenizer files), as a BAGEL-7B-MoT folder holding the Vega EMA weights would be.

Runs inside the oracle venv (transformers 4.49, their code on ``sys.path``). Geometry (7B values in comments)
is the smallest that keeps every convention: hidden = heads x head_dim (their attention reshapes by it),
GroupNorm(32) in the VAE, the 70-per-side ViT table (980 / 14), their default 32-per-side latent table.
Weights are drawn from ``torch.Generator().manual_seed(seed)`` (norm gains near one but not one, biases
non-zero, so a swapped expert or norm changes the output) and rounded to bfloat16 as the release stores them;
the model then runs on exactly the stored values, in float32. The sin-cos tables are left as their code
computes them.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

LLM = dict(vocab_size=400, hidden_size=32, intermediate_size=64, num_hidden_layers=2,   # 152064 3584 18944 28
           num_attention_heads=4, num_key_value_heads=2, rope_theta=1000000.0,          # 28 4
           rms_norm_eps=1e-06, max_position_embeddings=32768, hidden_act="silu", model_type="qwen2",
           tie_word_embeddings=False, use_sliding_window=False, architectures=["Qwen2ForCausalLM"],
           torch_dtype="bfloat16")
ACT = dict(action_hidden_size=16, action_intermediate_size=32)                          # 256 1024
VIT = dict(hidden_size=16, intermediate_size=32, num_hidden_layers=3, num_attention_heads=2,  # 1152 4304 27 16
           image_size=980, patch_size=14, hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-6,
           num_channels=3, model_type="siglip_vision_model")
VAE = dict(resolution=256, in_channels=3, downsample=8, ch=32, out_ch=3, ch_mult=[1, 1, 1, 1],  # 128 [1,2,4,4]
           num_res_blocks=1, z_channels=16, scale_factor=0.3611, shift_factor=0.1159)  # 2 16
QWEN25_SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
                   "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>",
                   "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>", "<tool_call>",
                   "</tool_call>", "<|fim_prefix|>", "<|fim_middle|>", "<|fim_suffix|>", "<|fim_pad|>",
                   "<|repo_name|>", "<|file_sep|>"]
FIXED = ("pos_embed",)  # sin-cos tables: kept as their code computes them


def write_tokenizer(root: Path, corpus: list[str], vocab_size: int = 330) -> None:
    """A byte-level BPE trained on ``corpus`` (the `tokenizers` library), saved as Qwen2's slow-tokenizer files
    (vocab.json, merges.txt) plus Qwen2.5's 22 specials after the BPE vocab, without the action markers (a
    BAGEL-7B-MoT folder has none; their ``add_special_tokens`` and vega-hf's converter both append them)."""
    from tokenizers import Tokenizer, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    trainer = trainers.BpeTrainer(vocab_size=vocab_size - len(QWEN25_SPECIALS), show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(corpus, trainer)
    model = json.loads(tok.to_str())["model"]
    root.mkdir(parents=True, exist_ok=True)
    (root / "vocab.json").write_text(json.dumps(model["vocab"], ensure_ascii=False))
    merges = [m if isinstance(m, str) else " ".join(m) for m in model["merges"]]
    (root / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    from transformers import Qwen2Tokenizer

    slow = Qwen2Tokenizer(str(root / "vocab.json"), str(root / "merges.txt"), unk_token=None, bos_token=None,
                          eos_token="<|endoftext|>", pad_token="<|endoftext|>")
    slow.add_tokens([t for t in QWEN25_SPECIALS if t not in slow.get_vocab()], special_tokens=True)
    slow.save_pretrained(str(root))


def _randomize(module: torch.nn.Module, gen: torch.Generator) -> None:
    for name, p in module.named_parameters():
        if any(f in name for f in FIXED):
            continue
        with torch.no_grad():
            if p.ndim == 1 and "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=gen))
            elif p.ndim == 1:
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))
            else:
                fan_in = p[0].numel()
                scale = 1.0 if "embed_tokens" in name else fan_in ** -0.5
                p.copy_(torch.randn(p.shape, generator=gen) * scale)


def build_model(ns, seed: int = 0):
    """Their Bagel + FLUX AutoEncoder at the tiny geometry, randomized and rounded to bfloat16 values.

    Follows their ``modeling.load_models``: MoT layer module, q/k norm, untied head, ViT one layer short and
    without RoPE, Linear patch embedding, latent patch 2, connector gelu(tanh), 70 ViT patches per side.
    Returns (model, vae, vae_params) in eval mode, float32.
    """
    ba, ae = ns.bagel_pkg, ns.autoencoder
    llm_config = ba.Qwen2Config(**{k: v for k, v in LLM.items() if k not in ("model_type", "architectures",
                                                                             "torch_dtype")}, **ACT)
    llm_config.layer_module, llm_config.qk_norm, llm_config.tie_word_embeddings = "Qwen2MoTDecoderLayer", True, False
    vit_config = ba.SiglipVisionConfig(**{k: v for k, v in VIT.items() if k != "model_type"})
    vit_config.num_hidden_layers -= 1
    vit_config.rope = False
    vae_params = ae.AutoEncoderParams(**VAE)
    torch.manual_seed(seed)  # their constructors draw default inits; every value is then overwritten
    vae = ae.AutoEncoder(vae_params)
    config = ba.BagelConfig(llm_config=llm_config, vit_config=vit_config, vae_config=vae_params,
                            vit_max_num_patch_per_side=70, connector_act="gelu_pytorch_tanh", latent_patch_size=2)
    model = ba.Bagel(ba.Qwen2ForCausalLM(llm_config), ba.SiglipVisionModel(vit_config), config)
    model.vit_model.vision_model.embeddings.convert_conv2d_to_linear(vit_config)
    gen = torch.Generator().manual_seed(seed)
    _randomize(model, gen)
    _randomize(vae, gen)
    for m in (model, vae):  # run on the stored (bf16) values
        with torch.no_grad():
            for p in m.parameters():
                p.copy_(p.to(torch.bfloat16).float())
    return model.eval(), vae.eval(), vae_params


def save_release(root: Path, model, vae) -> None:
    """Write the release folder (weights in bfloat16; tokenizer files written before by :func:`write_tokenizer`)."""
    root.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().to(torch.bfloat16).contiguous() for k, v in model.state_dict().items()}
    save_file(sd, str(root / "ema.safetensors"))
    save_file({k: v.detach().to(torch.bfloat16).contiguous() for k, v in vae.state_dict().items()},
              str(root / "ae.safetensors"))
    (root / "llm_config.json").write_text(json.dumps(LLM, indent=2) + "\n")
    (root / "vit_config.json").write_text(json.dumps(VIT, indent=2) + "\n")


def load_release(root: Path, model, vae) -> None:
    """Load a saved release folder into (model, vae) (float32), strictly: the committed files are the truth."""
    sd = {k: v.float() for k, v in load_file(str(root / "ema.safetensors")).items()}
    missing, unexpected = model.load_state_dict(sd, strict=False)
    if unexpected or [m for m in missing if "inv_freq" not in m]:
        raise RuntimeError(f"release weights do not fit: missing {missing}, unexpected {unexpected}")
    vae.load_state_dict({k: v.float() for k, v in load_file(str(root / "ae.safetensors")).items()})
