"""A release folder (BAGEL-7B-MoT or the authors' Vega) and the :class:`VegaConfig` it implies.

Folder contents (architecture.md §9): ``ema.safetensors`` (or ``model.safetensors`` / a
``*.safetensors.index.json``), ``ae.safetensors`` (FLUX VAE, BFL names), ``llm_config.json`` (a Qwen2
config), ``vit_config.json`` (a SigLIP vision config) and the Qwen2 tokenizer files.

The config is built from the JSON files plus what only the tensors tell (BAGEL fixes these in its code, not
in a JSON): the SigLIP layer count (BAGEL runs ``vit_config.num_hidden_layers - 1`` layers, no pooling
head), the latent table side (``latent_pos_embed`` rows = side^2: 64 in the 7B), the latent patch size
(``vae2llm`` input = latent channels x patch^2), the timestep frequencies, q/k norm, and for the Vega
release the act expert's sizes. For BAGEL the act expert gets the paper's sizes (256 / 1024) unless told
otherwise. Both write the release's conventions (:data:`RELEASE_CONVENTIONS`: action markers through und, PIL
bicubic resampling with the release's size rule, the ViT input from the VAE-size image, the prompt's trailing
space kept at inference, the release's default instruction with its trailing space).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

from ..models.vega.configuration_vega import DEFAULT_INSTRUCTION, VegaConfig

WEIGHT_CANDIDATES = ("ema.safetensors", "model.safetensors.index.json", "model.safetensors")
PAPER_ACT_SIZES = (256, 1024)  # act expert hidden / MLP width (paper, architecture.md §2)
# The authors' inference conventions (architecture.md §4, §5, §8), written explicitly into every converted config
# (so the folder states them, whatever VegaConfig's defaults become); `--set` may override each.
RELEASE_CONVENTIONS = {"action_marker_expert": "und", "image_resample": "pil_bicubic", "vit_input": "vae_image",
                       "prompt_trailing_space": True,
                       # The release's DEFAULT_INSTRUCTION (used when a scene has none) ends with a space.
                       "default_instruction": DEFAULT_INSTRUCTION + " "}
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
    """A JSON object from ``path``; a parse error names the file (``json`` alone says only the line)."""
    try:
        with open(path) as fh:
            data = json.load(fh)
    except ValueError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a JSON object")
    return data


def _need(data: dict, key: str, where: str):
    if key not in data:
        raise ValueError(f"{where} has no {key!r}")
    return data[key]


def _need_int(data: dict, key: str, where: str) -> int:
    """A positive whole number (the sizes this module computes with: a string or 0 would fail as a
    TypeError / ZeroDivisionError that names nothing)."""
    value = _need(data, key, where)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{where}: {key} must be a whole number >= 1, got {value!r}")
    return value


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
    hidden, heads = _need_int(llm, "hidden_size", w), _need_int(llm, "num_attention_heads", w)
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
        rms_norm_eps=llm.get("rms_norm_eps", 1e-6), vocab_size=_need_int(llm, "vocab_size", w),
        hidden_act=llm.get("hidden_act", "silu"), initializer_range=llm.get("initializer_range", 0.02),
        tie_word_embeddings=False)  # BAGEL unties lm_head whatever the JSON says


def vision_fields(vit: dict) -> dict:
    """SigLIP sub-config of a ``vit_config.json``: BAGEL runs all but the last layer and no pooling head."""
    w = "vit_config.json"
    if vit.get("num_channels", 3) != 3:
        raise ValueError("vit_config.json: num_channels must be 3 (RGB)")
    return dict(hidden_size=_need(vit, "hidden_size", w), intermediate_size=_need(vit, "intermediate_size", w),
                num_hidden_layers=_need_int(vit, "num_hidden_layers", w) - 1,
                num_attention_heads=_need(vit, "num_attention_heads", w), image_size=_need_int(vit, "image_size", w),
                patch_size=_need_int(vit, "patch_size", w), hidden_act=vit.get("hidden_act", "gelu_pytorch_tanh"),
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
        qk_norm=f"{_L}layers.0.self_attn.q_norm.weight" in shapes, planner_expert="act", **token_ids,
        **RELEASE_CONVENTIONS)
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
    overrides = dict(overrides or {})
    defaults = VegaConfig()
    for key, value in overrides.items():
        if not hasattr(defaults, key):
            raise ValueError(f"--set {key}: {key!r} is not a VegaConfig field")
        _check_override_type(key, value, getattr(defaults, key))
    base = dict(fields)
    fields.update(overrides)
    check_layer_counts(fields, shapes, overrides)
    return _config(fields, overrides, base)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_override_type(key: str, value, default) -> None:
    """An override of a plain field (number, bool, string) must have the default's kind: VegaConfig's own
    checks would otherwise fail as a TypeError that names no field, or pass a string through. ``null`` is
    left to VegaConfig (some fields take None)."""
    if value is None:
        return
    for kind, test, word in ((bool, lambda v: isinstance(v, bool), "true or false"),
                             (int, _is_number, "a number"), (float, _is_number, "a number"),
                             (str, lambda v: isinstance(v, str), "a string")):
        if isinstance(default, kind):
            if not test(value):
                raise ValueError(f"--set {key}: expected {word} like the default {default!r}, got {value!r}")
            return


def _config(fields: dict, overrides: dict, base: dict) -> VegaConfig:
    """``VegaConfig(**fields)``; when it refuses a value and overrides were given, the error names ``--set``
    and the keys it is about (``base``: the fields before the overrides)."""
    try:
        return VegaConfig(**fields)
    except (ValueError, TypeError) as err:  # TypeError: a check that met a value of another type
        if not overrides:
            raise
        raise ValueError(f"--set {', '.join(_culprits(fields, overrides, base, err))}: {err}") from None


def _culprits(fields: dict, overrides: dict, base: dict, err: Exception) -> list[str]:
    """The override keys an error is about: those it names, else those without which it goes away (a
    format error of a template, say, names no field)."""
    named = [key for key in overrides if key in str(err)]
    if named:
        return named
    found = []
    for key in overrides:
        trial = {k: v for k, v in fields.items() if k != key}
        if key in base:
            trial[key] = base[key]
        try:
            VegaConfig(**trial)
        except (ValueError, TypeError) as other:
            if str(other) == str(err):
                continue
        found.append(key)
    return found or list(overrides)


_LLM_LAYER = re.compile(r"language_model\.model\.layers\.(\d+)\.")
_VIT_LAYER = re.compile(r"vit_model\.vision_model\.encoder\.layers\.(\d+)\.")


def _layer_count(shapes: dict, pattern: re.Pattern, what: str) -> int:
    """The layers the weights hold (numbered 0 .. n-1 without gaps, else a ValueError)."""
    found = {int(m.group(1)) for key in shapes if (m := pattern.match(key))}
    if found != set(range(len(found))):
        # The first few gaps only: a hostile header may number a layer 10**9.
        gaps = list(islice((i for i in range(max(found)) if i not in found), 5))
        raise ValueError(f"the weights number their {what} layers up to {max(found)} but lack layers "
                         f"{gaps}{' ...' if len(gaps) == 5 else ''}: a truncated or damaged checkpoint")
    return len(found)


def check_layer_counts(fields: dict, shapes: dict[str, tuple[int, ...]], overrides: dict | None = None) -> None:
    """Check the config's layer counts against the layers in the checkpoint headers.

    Done before any model is built: a config alone can ask for 10**9 layers, and building that many modules
    (even on the meta device) would run until memory ran out. The language model must have exactly
    ``num_hidden_layers`` layers; SigLIP must have at least the ``vision_config.num_hidden_layers`` the model
    runs (BAGEL drops the last one).
    """
    overrides = overrides or {}
    have = _layer_count(shapes, _LLM_LAYER, "language-model")
    want = fields["num_hidden_layers"]
    if isinstance(want, bool) or want != have:
        where = "--set num_hidden_layers" if "num_hidden_layers" in overrides else "llm_config.json num_hidden_layers"
        raise ValueError(f"{where} is {want!r} but the weights have {have} language-model layers "
                         "(language_model.model.layers.N.*)")
    vision = fields["vision_config"]
    runs = vision.get("num_hidden_layers") if isinstance(vision, dict) else getattr(vision, "num_hidden_layers", None)
    if runs is None:
        return
    have = _layer_count(shapes, _VIT_LAYER, "SigLIP")
    if isinstance(runs, bool) or not isinstance(runs, int) or runs > have:
        where = ("--set vision_config" if "vision_config" in overrides else
                 "vit_config.json num_hidden_layers (BAGEL runs all layers but the last)")
        raise ValueError(f"{where}: the model would run {runs!r} SigLIP layers but the weights have {have} "
                         "(vit_model.vision_model.encoder.layers.*)")
