"""A release folder (BAGEL-7B-MoT or the authors' Vega) and the :class:`VegaConfig` it implies.

Folder contents (architecture.md §9): ``ema.safetensors`` (or ``model.safetensors`` / a
``*.safetensors.index.json``), ``ae.safetensors`` (FLUX VAE, BFL names), ``llm_config.json`` (a Qwen2
config), ``vit_config.json`` (a SigLIP vision config) and the Qwen2 tokenizer files.

The config is built from the JSON files plus what only the tensors tell (BAGEL fixes these in its code, not
in a JSON): the SigLIP layer count (BAGEL runs ``vit_config.num_hidden_layers - 1`` layers, no pooling
head), the latent table side (``latent_pos_embed`` rows = side^2: 64 in the 7B), the latent patch size
(``vae2llm`` input = latent channels x patch^2), the timestep frequencies, q/k norm, and for the Vega
release the act expert's sizes. For BAGEL the act expert gets the paper's sizes (256 / 1024) unless told
otherwise.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from ..models.vega.configuration_vega import VegaConfig

WEIGHT_CANDIDATES = ("ema.safetensors", "model.safetensors.index.json", "model.safetensors")
PAPER_ACT_SIZES = (256, 1024)  # act expert hidden / MLP width (paper, architecture.md §2)
_L = "language_model.model."


@dataclass(frozen=True)
class ReleaseFiles:
    root: Path
    weights: Path
    vae: Path
    llm_config: Path
    vit_config: Path


def find_release_files(src, weights: str | None = None) -> ReleaseFiles:
    """Locate the files of a release folder; ``weights`` names the model file if it is not a standard one."""
    root = Path(src)
    if not root.is_dir():
        raise ValueError(f"--src {root} is not a folder (expected a BAGEL-7B-MoT or Vega download)")
    if weights is not None:
        w = Path(weights) if Path(weights).is_absolute() else root / weights
        if not w.is_file():
            raise ValueError(f"--weights {w} does not exist")
    else:
        found = [root / c for c in WEIGHT_CANDIDATES if (root / c).is_file()]
        if not found:
            raise ValueError(f"--src {root} holds none of {list(WEIGHT_CANDIDATES)}; name the file with --weights")
        w = found[0]
    for name in ("ae.safetensors", "llm_config.json", "vit_config.json"):
        if not (root / name).is_file():
            raise ValueError(f"--src {root} has no {name} (a BAGEL-style release ships it)")
    return ReleaseFiles(root, w, root / "ae.safetensors", root / "llm_config.json", root / "vit_config.json")


def read_json(path) -> dict:
    with open(path) as fh:
        data = json.load(fh)
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a JSON object")
    return data


def _need(data: dict, key: str, where: str):
    if key not in data:
        raise ValueError(f"{where} has no {key!r}")
    return data[key]


def _square_side(rows: int, what: str) -> int:
    side = math.isqrt(rows)
    if side * side != rows:
        raise ValueError(f"{what} has {rows} rows, not a square table (side^2)")
    return side


def _shape(shapes: dict, key: str) -> tuple[int, ...]:
    if key not in shapes:
        raise ValueError(f"the weights have no {key!r} (needed to read the model geometry)")
    return tuple(shapes[key])


def llm_fields(llm: dict) -> dict:
    """VegaConfig fields of a Qwen2 ``llm_config.json`` (the und / gen expert geometry)."""
    w = "llm_config.json"
    hidden, heads = _need(llm, "hidden_size", w), _need(llm, "num_attention_heads", w)
    rope = llm.get("rope_parameters") or {}
    theta = llm.get("rope_theta", rope.get("rope_theta"))
    if theta is None:
        raise ValueError("llm_config.json has no 'rope_theta'")
    if llm.get("rope_scaling") or rope.get("rope_type", "default") != "default":
        raise ValueError("llm_config.json uses RoPE scaling; VegaModel supports plain 1-D RoPE only")
    if llm.get("use_sliding_window"):
        raise ValueError("llm_config.json enables sliding-window attention; VegaModel attends over the full sequence")
    expert = {"hidden_size": hidden, "intermediate_size": _need(llm, "intermediate_size", w)}
    return dict(
        und_config=dict(expert), gen_config=dict(expert), num_hidden_layers=_need(llm, "num_hidden_layers", w),
        num_attention_heads=heads, num_key_value_heads=llm.get("num_key_value_heads", heads),
        head_dim=llm.get("head_dim") or hidden // heads,
        rope_parameters={"rope_type": "default", "rope_theta": float(theta)},
        max_position_embeddings=llm.get("max_position_embeddings", 32768),
        rms_norm_eps=llm.get("rms_norm_eps", 1e-6), vocab_size=_need(llm, "vocab_size", w),
        hidden_act=llm.get("hidden_act", "silu"), initializer_range=llm.get("initializer_range", 0.02),
        tie_word_embeddings=False)  # BAGEL unties lm_head whatever the JSON says


def vision_fields(vit: dict) -> dict:
    """SigLIP sub-config of a ``vit_config.json``: BAGEL runs all but the last layer and no pooling head."""
    w = "vit_config.json"
    if vit.get("num_channels", 3) != 3:
        raise ValueError("vit_config.json: num_channels must be 3 (RGB)")
    return dict(hidden_size=_need(vit, "hidden_size", w), intermediate_size=_need(vit, "intermediate_size", w),
                num_hidden_layers=_need(vit, "num_hidden_layers", w) - 1,
                num_attention_heads=_need(vit, "num_attention_heads", w), image_size=_need(vit, "image_size", w),
                patch_size=_need(vit, "patch_size", w), hidden_act=vit.get("hidden_act", "gelu_pytorch_tanh"),
                layer_norm_eps=vit.get("layer_norm_eps", 1e-6), vision_use_head=False)


def build_config(llm: dict, vit: dict, shapes: dict[str, tuple[int, ...]], vae_config: dict, token_ids: dict,
                 layout: str, act_sizes: tuple[int, int] | None = None, overrides: dict | None = None) -> VegaConfig:
    """The :class:`VegaConfig` of a release.

    Args:
        llm, vit: the parsed ``llm_config.json`` / ``vit_config.json``.
        shapes: release tensor name -> shape (headers only).
        vae_config: the diffusers config of the converted VAE (latent channels, levels).
        token_ids: ``<name>_token_id`` values from the tokenizer (:func:`tokenizer.add_action_tokens`).
        layout: ``"bagel"`` (act expert sized by ``act_sizes``, default the paper's 256 / 1024) or ``"vega"``
            (sizes read from the ``_moe_act`` tensors; ``act_sizes`` must then be None).
        overrides: any other VegaConfig fields (e.g. ``vae_image_max_size``), applied last.
    """
    fields = llm_fields(llm)
    vision = vision_fields(vit)
    side = vision["image_size"] // vision["patch_size"]
    if _square_side(_shape(shapes, "vit_pos_embed.pos_embed")[0], "vit_pos_embed.pos_embed") != side:
        raise ValueError(f"vit_pos_embed.pos_embed does not have {side}^2 rows (vit_config image_size / patch_size)")
    channels = vae_config["latent_channels"]
    in_features = _shape(shapes, "vae2llm.weight")[1]
    patch = math.isqrt(in_features // channels)
    if patch * patch * channels != in_features:
        raise ValueError(f"vae2llm takes {in_features} features, not latent_channels ({channels}) x patch^2")
    fields.update(
        vision_config=vision, connector_act="gelu_pytorch_tanh", latent_channels=channels, latent_patch_size=patch,
        vae_downsample=2 ** (len(vae_config["block_out_channels"]) - 1),
        max_latent_size=_square_side(_shape(shapes, "latent_pos_embed.pos_embed")[0], "latent_pos_embed.pos_embed"),
        timestep_frequencies=_shape(shapes, "time_embedder.mlp.0.weight")[1],
        qk_norm=f"{_L}layers.0.self_attn.q_norm.weight" in shapes, planner_expert="act", **token_ids)
    if layout == "vega":
        if act_sizes is not None:
            raise ValueError("act expert sizes come from the Vega release itself; do not pass act sizes")
        if f"{_L}norm_moe_act.weight" not in shapes:
            raise ValueError(f"the weights have no act expert ({_L}norm_moe_act.weight, ..._moe_act): this looks "
                             "like a BAGEL checkpoint; convert it with `vega-hf convert bagel`")
        act_sizes = (_shape(shapes, f"{_L}norm_moe_act.weight")[0],
                     _shape(shapes, f"{_L}layers.0.mlp_moe_act.gate_proj.weight")[0])
        fields.update(max_action_positions=_shape(shapes, "action_pos_embed.pos_embed")[0],
                      action_dim=_shape(shapes, "act2embed.weight")[1])
    act_hidden, act_mlp = act_sizes or PAPER_ACT_SIZES
    fields["act_config"] = {"hidden_size": act_hidden, "intermediate_size": act_mlp}
    for key in overrides or {}:
        if not hasattr(VegaConfig(), key):
            raise ValueError(f"override {key!r} is not a VegaConfig field")
    fields.update(overrides or {})
    return VegaConfig(**fields)
