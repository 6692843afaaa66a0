"""Tiny release folders in the BAGEL-7B-MoT and Vega layouts, built with the real key names and conventions.

Used by tests/test_conversion*.py (imported as a module) and checked here. Conventions reproduced at small
sizes (architecture.md §3, §9): unprefixed ``language_model.*`` / ``vit_model.vision_model.*`` keys with the
``_moe_gen`` / ``_moe_act`` expert suffixes, the Linear-layout ViT patch embedding [D, 3 p p] flattened
(row-in-patch, col-in-patch, channel), a 70 x 70 ViT crop table (980 px / 14), the 4096-row latent table
(64 per side), sin-cos tables written by an independent numpy implementation, BFL FLUX VAE names,
``llm_config.json`` / ``vit_config.json`` as BAGEL ships them, and a Qwen2 tokenizer trained offline whose
specials follow Qwen2.5's order after the BPE vocab (``<|endoftext|>`` first).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

# Tiny geometry (the 7B values in comments).
LLM = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,  # 3584/18944/28/28
           num_key_value_heads=2, vocab_size=320, rope_theta=1000000.0, rms_norm_eps=1e-06,  # 4 / 152064
           max_position_embeddings=32768, hidden_act="silu", tie_word_embeddings=False, model_type="qwen2",
           architectures=["Qwen2ForCausalLM"], initializer_range=0.02, bos_token_id=None, eos_token_id=None,
           use_sliding_window=False, torch_dtype="bfloat16")
HEAD_DIM = 8
VIT = dict(hidden_size=16, intermediate_size=32, num_hidden_layers=3, num_attention_heads=2,  # 1152/4304/27/16
           image_size=980, patch_size=14, model_type="siglip_vision_model", hidden_act="gelu_pytorch_tanh",
           layer_norm_eps=1e-6, num_channels=3)
ACT = (16, 32)            # act expert hidden / MLP (256 / 1024)
ACTION_POSITIONS = 32
LATENT_SIDE = 64          # latent_pos_embed rows = 64^2 = 4096, as in BAGEL
VAE_CH, VAE_MULT, VAE_BLOCKS, Z = 32, (1, 2, 2, 2), 1, 16   # FLUX: 128, (1, 2, 4, 4), 2, 16
SMALL_IMAGES = {"vae_image_max_size": 64, "vit_image_max_size": 56, "max_instruction_tokens": 96}
QWEN25_SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
                   "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>",
                   "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>", "<tool_call>",
                   "</tool_call>", "<|fim_prefix|>", "<|fim_middle|>", "<|fim_suffix|>", "<|fim_pad|>",
                   "<|repo_name|>", "<|file_sep|>"]
SUFFIX = {"und": "", "gen": "_moe_gen", "act": "_moe_act"}


# ------------------------------------------------------------------------------------- sin-cos (numpy)
def np_sincos_1d(pos: np.ndarray, dim: int) -> np.ndarray:
    omega = 1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
    out = np.outer(pos.reshape(-1).astype(np.float64), omega)
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)


def np_sincos_2d(side: int, dim: int) -> np.ndarray:
    rows, cols = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")  # row-major: id = r * side + c
    return np.concatenate([np_sincos_1d(cols, dim // 2), np_sincos_1d(rows, dim // 2)], axis=1)


# ---------------------------------------------------------------------------------------------- tensors
class _Maker:
    def __init__(self, seed: int):
        self.g = torch.Generator().manual_seed(seed)

    def w(self, *shape, scale=None):
        scale = scale if scale is not None else shape[-1] ** -0.5
        return torch.randn(shape, generator=self.g) * scale

    def norm(self, n):  # near one but not one, so a swapped norm changes the output
        return 1.0 + 0.2 * torch.randn(n, generator=self.g)

    def bias(self, n):
        return 0.1 * torch.randn(n, generator=self.g)


def _expert(mk: _Maker, sd: dict, layer: int, expert: str, width: int, mlp: int, llm: dict) -> None:
    p, s = f"language_model.model.layers.{layer}.", SUFFIX[expert]
    heads, kv = llm["num_attention_heads"], llm["num_key_value_heads"]
    hd = llm.get("head_dim", HEAD_DIM)
    for name, rows in (("q", heads * hd), ("k", kv * hd), ("v", kv * hd)):
        sd[f"{p}self_attn.{name}_proj{s}.weight"] = mk.w(rows, width)
        sd[f"{p}self_attn.{name}_proj{s}.bias"] = mk.bias(rows)
    sd[f"{p}self_attn.o_proj{s}.weight"] = mk.w(width, heads * hd)
    sd[f"{p}self_attn.q_norm{s}.weight"] = mk.norm(hd)
    sd[f"{p}self_attn.k_norm{s}.weight"] = mk.norm(hd)
    sd[f"{p}mlp{s}.gate_proj.weight"] = mk.w(mlp, width)
    sd[f"{p}mlp{s}.up_proj.weight"] = mk.w(mlp, width)
    sd[f"{p}mlp{s}.down_proj.weight"] = mk.w(width, mlp)
    sd[f"{p}input_layernorm{s}.weight"] = mk.norm(width)
    sd[f"{p}post_attention_layernorm{s}.weight"] = mk.norm(width)


def _linear(mk: _Maker, sd: dict, name: str, out: int, inp: int) -> None:
    sd[f"{name}.weight"] = mk.w(out, inp)
    sd[f"{name}.bias"] = mk.bias(out)


def model_tensors(layout: str, seed: int = 0, vit_layers_in_file: int | None = None,
                  llm: dict = LLM) -> dict[str, torch.Tensor]:
    """The ``ema.safetensors`` tensors of a tiny release (float32); ``llm`` may change the LLM geometry
    (``head_dim`` key: default 8)."""
    mk = _Maker(seed)
    d, mlp, vd = llm["hidden_size"], llm["intermediate_size"], VIT["hidden_size"]
    experts = {"und": (d, mlp), "gen": (d, mlp)}
    if layout == "vega":
        experts["act"] = ACT
    sd = {"language_model.model.embed_tokens.weight": mk.w(llm["vocab_size"], d, scale=1.0),
          "language_model.lm_head.weight": mk.w(llm["vocab_size"], d)}
    for e, (width, m) in experts.items():
        sd[f"language_model.model.norm{SUFFIX[e]}.weight"] = mk.norm(width)
        for layer in range(llm["num_hidden_layers"]):
            _expert(mk, sd, layer, e, width, m, llm)
    v, p = "vit_model.vision_model.", VIT["patch_size"]
    side = VIT["image_size"] // p
    sd[v + "embeddings.patch_embedding.weight"] = mk.w(vd, 3 * p * p)  # Linear layout (row, col, channel)
    sd[v + "embeddings.patch_embedding.bias"] = mk.bias(vd)
    sd[v + "embeddings.position_embedding.weight"] = mk.w(side * side, vd, scale=0.5)
    for layer in range(VIT["num_hidden_layers"] - 1 if vit_layers_in_file is None else vit_layers_in_file):
        q = f"{v}encoder.layers.{layer}."
        for name in ("q_proj", "k_proj", "v_proj", "out_proj"):
            _linear(mk, sd, q + "self_attn." + name, vd, vd)
        _linear(mk, sd, q + "mlp.fc1", VIT["intermediate_size"], vd)
        _linear(mk, sd, q + "mlp.fc2", vd, VIT["intermediate_size"])
        for name in ("layer_norm1", "layer_norm2"):
            sd[q + name + ".weight"], sd[q + name + ".bias"] = mk.norm(vd), mk.bias(vd)
    sd[v + "post_layernorm.weight"], sd[v + "post_layernorm.bias"] = mk.norm(vd), mk.bias(vd)
    _linear(mk, sd, "connector.fc1", d, vd)
    _linear(mk, sd, "connector.fc2", d, d)
    sd["vit_pos_embed.pos_embed"] = torch.from_numpy(np_sincos_2d(side, d)).float()
    _linear(mk, sd, "time_embedder.mlp.0", d, 256)
    _linear(mk, sd, "time_embedder.mlp.2", d, d)
    _linear(mk, sd, "vae2llm", d, Z * 4)
    _linear(mk, sd, "llm2vae", Z * 4, d)
    sd["latent_pos_embed.pos_embed"] = torch.from_numpy(np_sincos_2d(LATENT_SIDE, d)).float()
    if layout == "vega":
        a = ACT[0]
        _linear(mk, sd, "act2embed", a, 3)
        _linear(mk, sd, "embed2act", 3, a)
        _linear(mk, sd, "action_time_embedder.mlp.0", a, 256)
        _linear(mk, sd, "action_time_embedder.mlp.2", a, a)
        sd["action_pos_embed.pos_embed"] = torch.from_numpy(np_sincos_1d(np.arange(ACTION_POSITIONS), a)).float()
    return sd


def _resnet(mk: _Maker, sd: dict, p: str, cin: int, cout: int) -> None:
    sd[p + "norm1.weight"], sd[p + "norm1.bias"] = mk.norm(cin), mk.bias(cin)
    sd[p + "conv1.weight"], sd[p + "conv1.bias"] = mk.w(cout, cin, 3, 3, scale=(9 * cin) ** -0.5), mk.bias(cout)
    sd[p + "norm2.weight"], sd[p + "norm2.bias"] = mk.norm(cout), mk.bias(cout)
    sd[p + "conv2.weight"], sd[p + "conv2.bias"] = mk.w(cout, cout, 3, 3, scale=(9 * cout) ** -0.5), mk.bias(cout)
    if cin != cout:
        sd[p + "nin_shortcut.weight"] = mk.w(cout, cin, 1, 1, scale=cin ** -0.5)
        sd[p + "nin_shortcut.bias"] = mk.bias(cout)


def _mid(mk: _Maker, sd: dict, p: str, c: int) -> None:
    _resnet(mk, sd, p + "mid.block_1.", c, c)
    sd[p + "mid.attn_1.norm.weight"], sd[p + "mid.attn_1.norm.bias"] = mk.norm(c), mk.bias(c)
    for name in ("q", "k", "v", "proj_out"):  # 1x1 convolutions in the BFL code
        sd[f"{p}mid.attn_1.{name}.weight"] = mk.w(c, c, 1, 1, scale=c ** -0.5)
        sd[f"{p}mid.attn_1.{name}.bias"] = mk.bias(c)
    _resnet(mk, sd, p + "mid.block_2.", c, c)


def vae_tensors(seed: int = 1) -> dict[str, torch.Tensor]:
    """A tiny BFL FLUX autoencoder (``ae.safetensors`` key names), float32."""
    mk = _Maker(seed)
    sd, ch = {}, [VAE_CH * m for m in VAE_MULT]
    conv = lambda o, i: mk.w(o, i, 3, 3, scale=(9 * i) ** -0.5)  # noqa: E731
    sd["encoder.conv_in.weight"], sd["encoder.conv_in.bias"] = conv(VAE_CH, 3), mk.bias(VAE_CH)
    cin = VAE_CH
    for i, cout in enumerate(ch):
        for j in range(VAE_BLOCKS):
            _resnet(mk, sd, f"encoder.down.{i}.block.{j}.", cin, cout)
            cin = cout
        if i != len(ch) - 1:
            sd[f"encoder.down.{i}.downsample.conv.weight"] = conv(cout, cout)
            sd[f"encoder.down.{i}.downsample.conv.bias"] = mk.bias(cout)
    _mid(mk, sd, "encoder.", cin)
    sd["encoder.norm_out.weight"], sd["encoder.norm_out.bias"] = mk.norm(cin), mk.bias(cin)
    sd["encoder.conv_out.weight"], sd["encoder.conv_out.bias"] = conv(2 * Z, cin), mk.bias(2 * Z)
    cin = ch[-1]
    sd["decoder.conv_in.weight"], sd["decoder.conv_in.bias"] = conv(cin, Z), mk.bias(cin)
    _mid(mk, sd, "decoder.", cin)
    for i in reversed(range(len(ch))):  # BFL numbers decoder levels by resolution (0 = full)
        for j in range(VAE_BLOCKS + 1):
            _resnet(mk, sd, f"decoder.up.{i}.block.{j}.", cin, ch[i])
            cin = ch[i]
        if i != 0:
            sd[f"decoder.up.{i}.upsample.conv.weight"] = conv(cin, cin)
            sd[f"decoder.up.{i}.upsample.conv.bias"] = mk.bias(cin)
    sd["decoder.norm_out.weight"], sd["decoder.norm_out.bias"] = mk.norm(cin), mk.bias(cin)
    sd["decoder.conv_out.weight"], sd["decoder.conv_out.bias"] = conv(3, cin), mk.bias(3)
    return sd


# -------------------------------------------------------------------------------------------- tokenizer
def qwen2_tokenizer(action_tokens: bool = False):
    """A Qwen2Tokenizer trained offline: byte-level BPE (Qwen2 pre-tokenizer) + Qwen2.5's 22 specials after
    the BPE vocab; optionally the two action markers after them (as a Vega release would ship)."""
    from transformers import Qwen2Tokenizer

    from helpers import tiny_tokenizer

    base = json.loads(tiny_tokenizer(vocab_size=300).backend_tokenizer.to_str())["model"]
    drop = {"<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|action_start|>", "<|action_end|>",
            "<|vision_start|>", "<|vision_end|>"}
    kept = [t for t in sorted(base["vocab"], key=base["vocab"].get) if t not in drop]
    merges = [tuple(m) if isinstance(m, list) else tuple(m.split(" ")) for m in base["merges"]]
    tok = Qwen2Tokenizer(vocab={t: i for i, t in enumerate(kept)}, merges=merges, unk_token=None, bos_token=None,
                         eos_token="<|endoftext|>", pad_token="<|endoftext|>")
    tok.add_tokens([t for t in QWEN25_SPECIALS if t not in tok.get_vocab()], special_tokens=True)
    if action_tokens:
        tok.add_tokens(["<|action_start|>", "<|action_end|>"], special_tokens=True)
    return tok


# -------------------------------------------------------------------------------------------- folder
def write_release(root, layout: str = "bagel", dtype: torch.dtype = torch.float32, seed: int = 0,
                  vit_layers_in_file: int | None = None, tokenizer=None, weights_name: str = "ema.safetensors",
                  extra: dict | None = None, drop: tuple[str, ...] = (), llm: dict = LLM) -> Path:
    """Write a tiny release folder; returns its path. ``extra`` adds or replaces tensors and ``drop`` removes
    some (to test error paths)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    sd = model_tensors(layout, seed, vit_layers_in_file, llm)
    sd.update(extra or {})
    for key in drop:
        del sd[key]
    save_file({k: v.to(dtype).contiguous() for k, v in sd.items()}, str(root / weights_name))
    save_file(vae_tensors(seed + 1), str(root / "ae.safetensors"))
    (root / "llm_config.json").write_text(json.dumps(llm, indent=2))
    (root / "vit_config.json").write_text(json.dumps(VIT, indent=2))
    (tokenizer or qwen2_tokenizer(action_tokens=layout == "vega")).save_pretrained(root)
    return root


def raw(root, name: str = "ema.safetensors") -> dict[str, torch.Tensor]:
    return load_file(str(Path(root) / name))


# ---------------------------------------------------------------------------------------- fixture checks
def test_tiny_release_has_bagel_conventions(tmp_path):
    root = write_release(tmp_path / "bagel")
    sd = raw(root)
    assert sd["vit_model.vision_model.embeddings.patch_embedding.weight"].shape == (16, 588)
    assert sd["latent_pos_embed.pos_embed"].shape == (4096, 32)
    assert sd["vit_model.vision_model.embeddings.position_embedding.weight"].shape == (4900, 16)
    assert not any("_moe_act" in k for k in sd) and "language_model.model.norm_moe_gen.weight" in sd
    assert "encoder.mid.attn_1.q.weight" in raw(root, "ae.safetensors")
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(root, local_files_only=True)
    ids = [tok.convert_tokens_to_ids(t) for t in QWEN25_SPECIALS]
    assert ids == list(range(ids[0], ids[0] + 22)) and len(tok) == ids[-1] + 1 < LLM["vocab_size"]


def test_numpy_tables_follow_the_documented_conventions():
    t = np_sincos_2d(4, 8)
    # Row r * side + c: first half encodes the column, second half the row, each [sin, cos].
    assert np.allclose(t[1 * 4 + 3, :4], np_sincos_1d(np.array([3]), 4)[0])
    assert np.allclose(t[1 * 4 + 3, 4:], np_sincos_1d(np.array([1]), 4)[0])
    assert np.allclose(np_sincos_1d(np.array([0]), 4)[0], [0, 0, 1, 1])
