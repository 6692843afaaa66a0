"""Numerical equivalence of converted checkpoints with straightforward re-computations from the raw tensors.

The references below read the release tensors by their BAGEL / BFL names and use plain torch ops only,
following architecture.md: Mixture-of-Transformers layers (per-expert q/k/v/o, q/k RMSNorm over head_dim
BEFORE RoPE, one joint GQA attention, SwiGLU), SigLIP on Linear-layout patches with crop position ids,
the connector, timestep features [cos, sin] of raw t and the release's position tables looked up by id.
Only the packing (token order, mask, RoPE ids) is taken from the PackedSequence, as the model's input.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from helpers import random_inputs
from test_conversion_fixtures import (ACT, HEAD_DIM, LLM, SMALL_IMAGES, SUFFIX, VAE_BLOCKS, VAE_MULT, VIT, raw,
                                      write_release)
from transformers import AutoTokenizer

from vega_hf import VegaModel
from vega_hf.conversion.bagel import convert_bagel
from vega_hf.conversion.vega import convert_vega
from vega_hf.models.vega.image_processing import patchify
from vega_hf.models.vega.packing import pack
from vega_hf.models.vega.sequence import build_context, build_training_sample, noisy_image_block

EXPERTS = ("und", "gen", "act")


# -------------------------------------------------------------------------------- reference: MoT decoder
def rms(x, w, eps=LLM["rms_norm_eps"]):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * w


def rope(x, pos):
    """x (L, heads, d), pos (L,): rotate pairs (i, i + d/2) by pos * theta^(-2i/d)."""
    d = x.shape[-1]
    inv = 1.0 / LLM["rope_theta"] ** (torch.arange(0, d, 2, dtype=torch.float32) / d)
    ang = pos.float()[:, None] * inv[None]
    cos, sin = torch.cat([ang.cos(), ang.cos()], -1)[:, None], torch.cat([ang.sin(), ang.sin()], -1)[:, None]
    x1, x2 = x[..., : d // 2], x[..., d // 2:]
    return x * cos + torch.cat([-x2, x1], -1) * sin


def time_features(t):
    k = torch.arange(128, dtype=torch.float32)
    args = t.float()[:, None] * torch.exp(-math.log(10000.0) * k / 128)[None]
    return torch.cat([args.cos(), args.sin()], -1)


def mlp2(W, name, x, act=F.silu):
    return F.linear(act(F.linear(x, W[f"{name}.0.weight"], W[f"{name}.0.bias"])), W[f"{name}.2.weight"],
                    W[f"{name}.2.bias"])


def siglip(W, x):
    """x (N, D) embedded patches of one image -> post-layernormed features."""
    v, heads = "vit_model.vision_model.", VIT["num_attention_heads"]
    n, dim = x.shape
    layers = {int(k.split(".")[4]) for k in W if k.startswith(v + "encoder.layers.")}
    for i in sorted(layers):
        p = f"{v}encoder.layers.{i}."
        lin = lambda name, h: F.linear(h, W[p + name + ".weight"], W[p + name + ".bias"])  # noqa: E731
        h = F.layer_norm(x, (dim,), W[p + "layer_norm1.weight"], W[p + "layer_norm1.bias"], VIT["layer_norm_eps"])
        q, k, val = (lin(f"self_attn.{c}_proj", h).view(n, heads, -1).transpose(0, 1) for c in "qkv")
        att = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(q.shape[-1]), -1) @ val
        x = x + lin("self_attn.out_proj", att.transpose(0, 1).reshape(n, dim))
        h = F.layer_norm(x, (dim,), W[p + "layer_norm2.weight"], W[p + "layer_norm2.bias"], VIT["layer_norm_eps"])
        x = x + lin("mlp.fc2", F.gelu(lin("mlp.fc1", h), approximate="tanh"))
    return F.layer_norm(x, (dim,), W[v + "post_layernorm.weight"], W[v + "post_layernorm.bias"], VIT["layer_norm_eps"])


def embed(W, packed, width):
    """Per-token input embeddings, each at its expert's width: list of L tensors."""
    L = packed.length
    rows: list = [None] * L
    expert = [EXPERTS[e] for e in packed.expert_ids.tolist()]
    table = W["language_model.model.embed_tokens.weight"]
    for pos, tid in zip(packed.text_index.tolist(), packed.text_ids.tolist()):
        rows[pos] = table[tid, : width[expert[pos]]]  # narrow experts read the first columns
    v = "vit_model.vision_model.embeddings."
    x = F.linear(packed.vit_patches, W[v + "patch_embedding.weight"], W[v + "patch_embedding.bias"])
    x = x + W[v + "position_embedding.weight"][packed.vit_position_ids]
    feats, start = [], 0
    for h, w in packed.vit_grid.tolist():  # each image attends to itself only
        feats.append(siglip(W, x[start:start + h * w]))
        start += h * w
    if feats:
        f = torch.cat(feats)
        f = F.linear(F.gelu(F.linear(f, W["connector.fc1.weight"], W["connector.fc1.bias"]), approximate="tanh"),
                     W["connector.fc2.weight"], W["connector.fc2.bias"])
        f = f + W["vit_pos_embed.pos_embed"][packed.vit_position_ids]
        for pos, row in zip(packed.vit_index.tolist(), f):
            rows[pos] = row
    if packed.vae_tokens.numel():
        z = (F.linear(packed.vae_tokens, W["vae2llm.weight"], W["vae2llm.bias"])
             + mlp2(W, "time_embedder.mlp", time_features(packed.vae_timesteps))
             + W["latent_pos_embed.pos_embed"][packed.vae_position_ids])
        for pos, row in zip(packed.vae_index.tolist(), z):
            rows[pos] = row
    if packed.action_tokens.numel():
        a = (F.linear(packed.action_tokens, W["act2embed.weight"], W["act2embed.bias"])
             + mlp2(W, "action_time_embedder.mlp", time_features(packed.action_timesteps))
             + W["action_pos_embed.pos_embed"][packed.action_position_ids])
        for pos, row in zip(packed.action_index.tolist(), a):
            rows[pos] = row
    return rows, expert


def reference_forward(W, packed):
    """Final-normed hidden state of every token (list of L tensors at their expert's width)."""
    heads, kv, d = LLM["num_attention_heads"], LLM["num_key_value_heads"], HEAD_DIM
    width = {e: W[f"language_model.model.norm{SUFFIX[e]}.weight"].shape[0] for e in EXPERTS
             if f"language_model.model.norm{SUFFIX[e]}.weight" in W}
    rows, expert = embed(W, packed, width)
    L, mask = packed.length, packed.attention_mask
    groups = {e: [i for i in range(L) if expert[i] == e] for e in width}  # token positions per expert
    h = {e: torch.stack([rows[i] for i in idx]) for e, idx in groups.items() if idx}
    for layer in range(LLM["num_hidden_layers"]):
        p = f"language_model.model.layers.{layer}."
        q, k, v = torch.zeros(L, heads, d), torch.zeros(L, kv, d), torch.zeros(L, kv, d)
        for e, x in h.items():  # each expert projects its own tokens with its own weights
            s, idx = SUFFIX[e], groups[e]
            a = f"{p}self_attn."
            lin = lambda n, y: F.linear(y, W[f"{a}{n}_proj{s}.weight"], W[f"{a}{n}_proj{s}.bias"])  # noqa: E731
            y = rms(x, W[f"{p}input_layernorm{s}.weight"])
            q[idx] = rms(lin("q", y).view(-1, heads, d), W[f"{p}self_attn.q_norm{s}.weight"])  # q/k norm, then RoPE
            k[idx] = rms(lin("k", y).view(-1, kv, d), W[f"{p}self_attn.k_norm{s}.weight"])
            v[idx] = lin("v", y).view(-1, kv, d)
        q, k = rope(q, packed.position_ids), rope(k, packed.position_ids)
        group = heads // kv
        out = torch.zeros(L, heads, d)
        for hd in range(heads):  # GQA: query head hd reads key/value head hd // group
            scores = q[:, hd] @ k[:, hd // group].T / math.sqrt(d)
            scores = scores.masked_fill(~mask, float("-inf"))
            out[:, hd] = torch.softmax(scores, -1) @ v[:, hd // group]
        out = out.reshape(L, heads * d)
        for e, x in h.items():
            s = SUFFIX[e]
            x = x + F.linear(out[groups[e]], W[f"{p}self_attn.o_proj{s}.weight"])
            y = rms(x, W[f"{p}post_attention_layernorm{s}.weight"])
            gate, up = F.linear(y, W[f"{p}mlp{s}.gate_proj.weight"]), F.linear(y, W[f"{p}mlp{s}.up_proj.weight"])
            y = F.linear(F.silu(gate) * up, W[f"{p}mlp{s}.down_proj.weight"])  # SwiGLU
            h[e] = x + y
    final: list = [None] * L
    for e, x in h.items():
        for i, row in zip(groups[e], rms(x, W[f"language_model.model.norm{SUFFIX[e]}.weight"])):
            final[i] = row
    return final


def _compare(model, W, packed, tol=2e-5):
    with torch.no_grad():
        out = model.forward_packed(packed)
        ref = reference_forward(W, packed)
        for name, hidden, idx in zip(out.routing.names, out.hidden_states, out.routing.index):
            if len(idx):
                want = torch.stack([ref[i] for i in idx.tolist()])
                torch.testing.assert_close(hidden, want, atol=tol, rtol=tol, msg=f"expert {name}")
        und = out.routing.index[out.routing.names.index("und")]
        logits = model.text_logits(out.hidden_states[out.routing.names.index("und")])
        want = F.linear(torch.stack([ref[i] for i in und.tolist()]), W["language_model.lm_head.weight"])
        torch.testing.assert_close(logits, want, atol=tol, rtol=tol)
        act, img = model.predictions(out, packed)
        want = F.linear(torch.stack([ref[i] for i in packed.vae_index[packed.vae_noisy].tolist()]),
                        W["llm2vae.weight"], W["llm2vae.bias"])
        torch.testing.assert_close(img, want, atol=tol, rtol=tol)
    return act, ref


def _inputs(config, seed):
    return random_inputs(config, torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def bagel(tmp_path_factory):
    """A tiny BAGEL-layout release and its conversion (sharded: 100 kB shards)."""
    root = tmp_path_factory.mktemp("bagel")
    src = write_release(root / "release")
    convert_bagel(src, root / "out", act_sizes=ACT, overrides=SMALL_IMAGES, max_shard_size="100KB")
    return src, root / "out"


def test_bagel_conversion_matches_reference_forward(bagel):
    src, out = bagel
    model = VegaModel.from_pretrained(out / "model", attn_implementation="eager").eval()
    tok = AutoTokenizer.from_pretrained(out / "tokenizer")
    cfg = model.config
    seqs = []
    for seed, text in ((0, "Turn left at the next intersection."), (1, None)):  # two samples, one packed chunk
        x = _inputs(cfg, seed)
        blocks = build_context(cfg, tok, history_latents=x["history_latents"], history_pixels=x["history_pixels"],
                               instruction=text)
        seqs.append(blocks + [noisy_image_block(cfg, x["future_latent"], 1.0)])
    packed = pack(seqs, cfg)
    g = torch.Generator().manual_seed(5)
    n_noisy = int(packed.vae_noisy.sum())
    packed = packed.with_noisy_latents(torch.randn(n_noisy, cfg.latent_token_dim, generator=g), 0.37)
    assert packed.vit_patches.numel() and packed.vae_tokens.numel() and packed.text_ids.numel()
    _compare(model, raw(src), packed)


def test_vega_conversion_matches_reference_forward_with_actions(tmp_path):
    src = write_release(tmp_path / "vega", layout="vega", seed=3)
    out = tmp_path / "out"
    convert_vega(src, out, overrides=SMALL_IMAGES)
    model = VegaModel.from_pretrained(out / "model", attn_implementation="eager").eval()
    tok = AutoTokenizer.from_pretrained(out / "tokenizer")
    cfg = model.config
    x = _inputs(cfg, 2)
    blocks = build_training_sample(cfg, tok, instruction="Slow down and stop behind the car ahead.",
                                   condition_dropout=False, **x)
    packed = pack([blocks], cfg)
    g = torch.Generator().manual_seed(6)
    packed = packed.with_noisy_actions(torch.randn(1, cfg.action_horizon, cfg.action_dim, generator=g), 0.61)
    W = raw(src)
    act, ref = _compare(model, W, packed)
    want = F.linear(torch.stack([ref[i] for i in packed.action_index[packed.action_noisy].tolist()]),
                    W["embed2act.weight"], W["embed2act.bias"])
    torch.testing.assert_close(act, want, atol=2e-5, rtol=2e-5)


# --------------------------------------------------------------------------------- reference: FLUX VAE
def _gn(x, W, p):
    return F.group_norm(x, 32, W[p + ".weight"], W[p + ".bias"], eps=1e-6)


def _conv(x, W, p, **kw):
    return F.conv2d(x, W[p + ".weight"], W[p + ".bias"], **kw)


def _resnet(x, W, p):
    h = _conv(F.silu(_gn(x, W, p + "norm1")), W, p + "conv1", padding=1)
    h = _conv(F.silu(_gn(h, W, p + "norm2")), W, p + "conv2", padding=1)
    return (_conv(x, W, p + "nin_shortcut") if p + "nin_shortcut.weight" in W else x) + h


def _attn(x, W, p):
    b, c, hh, ww = x.shape
    h = _gn(x, W, p + "norm")
    q, k, v = (_conv(h, W, p + n).reshape(b, c, hh * ww).transpose(1, 2) for n in "qkv")
    a = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(c), -1) @ v
    return x + _conv(a.transpose(1, 2).reshape(b, c, hh, ww), W, p + "proj_out")


def _mid(x, W, p):
    return _resnet(_attn(_resnet(x, W, p + "mid.block_1."), W, p + "mid.attn_1."), W, p + "mid.block_2.")


def flux_encode(W, x):
    """BFL encoder -> (mean, logvar) of the posterior."""
    h = _conv(x, W, "encoder.conv_in", padding=1)
    for i in range(len(VAE_MULT)):
        for j in range(VAE_BLOCKS):
            h = _resnet(h, W, f"encoder.down.{i}.block.{j}.")
        if i != len(VAE_MULT) - 1:  # asymmetric pad, stride-2 conv
            h = _conv(F.pad(h, (0, 1, 0, 1)), W, f"encoder.down.{i}.downsample.conv", stride=2)
    h = _mid(h, W, "encoder.")
    h = _conv(F.silu(_gn(h, W, "encoder.norm_out")), W, "encoder.conv_out", padding=1)
    return h.chunk(2, dim=1)


def flux_decode(W, z):
    h = _mid(_conv(z, W, "decoder.conv_in", padding=1), W, "decoder.")
    for i in reversed(range(len(VAE_MULT))):
        for j in range(VAE_BLOCKS + 1):
            h = _resnet(h, W, f"decoder.up.{i}.block.{j}.")
        if i != 0:
            h = _conv(F.interpolate(h, scale_factor=2.0, mode="nearest"), W, f"decoder.up.{i}.upsample.conv", padding=1)
    return _conv(F.silu(_gn(h, W, "decoder.norm_out")), W, "decoder.conv_out", padding=1)


def test_converted_vae_matches_direct_flux_computation(bagel):
    from diffusers import AutoencoderKL

    src, out = bagel
    vae, info = AutoencoderKL.from_pretrained(out / "vae", output_loading_info=True)
    assert not any(info.values()), info
    assert vae.config.scaling_factor == 0.3611 and vae.config.shift_factor == 0.1159
    W = raw(src, "ae.safetensors")
    x = torch.rand(2, 3, 16, 24, generator=torch.Generator().manual_seed(0)) * 2 - 1
    with torch.no_grad():
        mean, logvar = flux_encode(W, x)
        dist = vae.eval().encode(x).latent_dist
        torch.testing.assert_close(dist.mean, mean, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(dist.logvar, logvar.clamp(-30.0, 20.0), atol=1e-5, rtol=1e-5)
        assert mean.shape == (2, 16, 2, 3)
        torch.testing.assert_close(vae.decode(mean).sample, flux_decode(W, mean), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", ["norm.und.weight", "layers.1.experts.gen.q_norm.weight"])
def test_reference_detects_a_swapped_weight(bagel, name):
    """The comparison can fail: swapping two converted tensors breaks the equivalence."""
    src, out = bagel
    model = VegaModel.from_pretrained(out / "model", attn_implementation="eager").eval()
    other = name.replace("und", "gen") if "und" in name else name.replace("gen", "und")
    sd = model.state_dict()
    with torch.no_grad():
        a, b = sd[name].clone(), sd[other].clone()
        sd[name].copy_(b)
        sd[other].copy_(a)
    tok = AutoTokenizer.from_pretrained(out / "tokenizer")
    x = _inputs(model.config, 0)
    blocks = build_context(model.config, tok, history_latents=x["history_latents"],
                           history_pixels=x["history_pixels"], instruction="Stop.")
    packed = pack([blocks + [noisy_image_block(model.config, x["future_latent"], 0.5)]], model.config)
    with pytest.raises(AssertionError):
        _compare(model, raw(src), packed)


def test_patchify_matches_linear_patch_layout():
    """The Linear patch embedding's columns are (row-in-patch, col-in-patch, channel): the model's patches."""
    img = torch.arange(3 * 14 * 28, dtype=torch.float32).reshape(3, 14, 28)
    tokens, grid = patchify(img, 14)
    assert grid == (1, 2) and tokens[1, 0] == img[0, 0, 14] and tokens[1, 1] == img[1, 0, 14]
    assert tokens[0, 3] == img[0, 0, 1] and tokens[0, 3 * 14] == img[0, 1, 0]
