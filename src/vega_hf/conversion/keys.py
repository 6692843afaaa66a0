"""Rename tables: BAGEL-7B-MoT / Vega release tensor names -> :class:`~vega_hf.VegaModel` names.

Source layout (architecture.md §9; ``ema.safetensors``, unprefixed keys; ``LM.`` = ``language_model.model.``),
one line per family, release key -> VegaModel key:

  ``LM.embed_tokens.weight``                          -> ``embed_tokens.weight``
  ``language_model.lm_head.weight``                   -> ``lm_head.weight``
  ``LM.norm{,_moe_gen,_moe_act}.weight``              -> ``norm.{und,gen,act}.weight``
  ``LM.layers.N.self_attn.{q,k,v,o}_proj{S}.*``       -> ``layers.N.experts.E.{q,k,v,o}_proj.*``
  ``LM.layers.N.self_attn.{q,k}_norm{S}.weight``      -> ``layers.N.experts.E.{q,k}_norm.weight``
  ``LM.layers.N.mlp{S}.{gate,up,down}_proj.weight``   -> ``layers.N.experts.E.mlp.{gate,up,down}_proj.weight``
  ``LM.layers.N.{input,post_attention}_layernorm{S}`` -> ``layers.N.experts.E.{input,post_attention}_layernorm``
  ``vit_model.vision_model.embeddings.patch_embedding.weight`` [D, 3 p p]
                                                      -> ``vit_model.embeddings.patch_embedding.weight`` [D, 3, p, p]
  ``vit_model.vision_model.<rest>`` (SigLIP names)    -> ``vit_model.<rest>``
  ``connector.*``, ``vit_pos_embed.*``, ``time_embedder.mlp.{0,2}.*``, ``vae2llm.*``, ``llm2vae.*``,
  ``latent_pos_embed.*``, ``act2embed.*``, ``embed2act.*``, ``action_time_embedder.mlp.{0,2}.*``,
  ``action_pos_embed.*``                              -> same name

Expert suffix ``S``: none = ``und``, ``_moe_gen`` = ``gen``, ``_moe_act`` = ``act`` (Vega release only).

The patch embedding is stored as a Linear over patches flattened (row-in-patch, col-in-patch, channel); the
model holds SigLIP's Conv2d (D, channel, row, col), hence ``reshape(D, p, p, 3).permute(0, 3, 1, 2)``.

Documented exceptions (everything else that does not map one-to-one, or maps with another shape, is an error):
  * fresh (``bagel`` layout only): the act expert of every layer, ``norm.act``, ``act2embed``, ``embed2act``,
    ``action_time_embedder``, ``action_pos_embed`` - BAGEL has no action expert; see :func:`is_fresh`;
  * dropped: SigLIP encoder layers at or past the number the model runs (BAGEL runs
    ``vit_config.num_hidden_layers - 1`` layers), a SigLIP pooling head (``vision_model.head.*``, unused by
    BAGEL) and RoPE ``inv_freq`` buffers (derived, recomputed from the config). See :func:`map_key`.

Functions work on names and shapes only (no tensor data), so the same tables are checked against the real 7B
geometry on the meta device.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

LAYOUTS = ("bagel", "vega")
SUFFIX_EXPERT = {"": "und", "_moe_gen": "gen", "_moe_act": "act"}
EXPERT_SUFFIX = {v: k for k, v in SUFFIX_EXPERT.items()}

# Top-level modules whose names are the same in the release and in VegaModel.
_SAME_NAME = ("connector.", "vit_pos_embed.", "time_embedder.", "vae2llm.", "llm2vae.", "latent_pos_embed.")
_ACT_MODULES = ("act2embed.", "embed2act.", "action_time_embedder.", "action_pos_embed.")

_LLM = "language_model.model."
_LAYER = re.compile(
    r"language_model\.model\.layers\.(\d+)\."
    r"(?:(self_attn)\.)?(q_proj|k_proj|v_proj|o_proj|q_norm|k_norm|mlp|input_layernorm|post_attention_layernorm)"
    r"(_moe_gen|_moe_act)?\.(.+)$")
_ATTN_PARTS = {"q_proj", "k_proj", "v_proj", "o_proj", "q_norm", "k_norm"}
_FINAL_NORM = re.compile(r"language_model\.model\.norm(_moe_gen|_moe_act)?\.weight$")
_VIT = "vit_model.vision_model."
_VIT_LAYER = re.compile(r"vit_model\.vision_model\.encoder\.layers\.(\d+)\.")
PATCH_EMBED_SOURCE = _VIT + "embeddings.patch_embedding.weight"
PATCH_EMBED_TARGET = "vit_model.embeddings.patch_embedding.weight"

# Target-name prefixes created fresh for a BAGEL checkpoint (the act expert and its embedders / head).
FRESH_PREFIXES = ("norm.act.",) + _ACT_MODULES
_FRESH_LAYER = re.compile(r"layers\.\d+\.experts\.act\.")


@dataclass(frozen=True)
class Rename:
    """``source`` maps to ``target``; ``transform`` is ``"identity"`` or ``"linear_to_conv_patch"``."""

    source: str
    target: str
    transform: str = "identity"


@dataclass(frozen=True)
class Drop:
    """``source`` is deliberately not converted, for the documented ``reason``."""

    source: str
    reason: str


def map_key(source: str, layout: str, vit_layers: int) -> Rename | Drop | None:
    """Where one release tensor goes. ``None``: the name is unknown (the caller reports it as unexpected).

    Args:
        source: release key (unprefixed, as in ``ema.safetensors``).
        layout: ``"bagel"`` or ``"vega"``; act-expert keys are only known in the ``vega`` layout.
        vit_layers: SigLIP layers the model runs; encoder layers at or past it are dropped.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {list(LAYOUTS)}, got {layout!r}")
    act_ok = layout == "vega"
    m = _LAYER.match(source)
    if m:
        layer, attn, part, suffix, rest = m.groups()
        suffix = suffix or ""
        if (part in _ATTN_PARTS) != (attn is not None) or (suffix == "_moe_act" and not act_ok):
            return None
        return Rename(source, f"layers.{layer}.experts.{SUFFIX_EXPERT[suffix]}.{part}.{rest}")
    m = _FINAL_NORM.match(source)
    if m:
        suffix = m.group(1) or ""
        return None if suffix == "_moe_act" and not act_ok else Rename(source, f"norm.{SUFFIX_EXPERT[suffix]}.weight")
    if source == _LLM + "embed_tokens.weight":
        return Rename(source, "embed_tokens.weight")
    if source == "language_model.lm_head.weight":
        return Rename(source, "lm_head.weight")
    if source.endswith("rotary_emb.inv_freq"):
        return Drop(source, "RoPE inv_freq is derived from the config")
    if source.startswith(_VIT):
        m = _VIT_LAYER.match(source)
        if m and int(m.group(1)) >= vit_layers:
            return Drop(source, f"SigLIP layer {m.group(1)} is not run (the model uses {vit_layers} layers)")
        if source.startswith(_VIT + "head."):
            return Drop(source, "SigLIP pooling head is not used")
        if source == PATCH_EMBED_SOURCE:
            return Rename(source, PATCH_EMBED_TARGET, "linear_to_conv_patch")
        return Rename(source, "vit_model." + source[len(_VIT):])
    if source.startswith(_SAME_NAME) or (act_ok and source.startswith(_ACT_MODULES)):
        return Rename(source, source)
    return None


def is_fresh(target: str) -> bool:
    """True for the VegaModel tensors a BAGEL checkpoint lacks: act expert, its final norm, embedders, head."""
    return target.startswith(FRESH_PREFIXES) or bool(_FRESH_LAYER.match(target))


def target_shape(rename: Rename, source_shape: tuple[int, ...], wanted: tuple[int, ...]) -> tuple[int, ...]:
    """Shape of the converted tensor. The Linear patch embedding [D, 3 p p] becomes [D, 3, p, p] (p from
    ``wanted``); a patch embedding already in Conv2d layout passes unchanged."""
    if rename.transform == "linear_to_conv_patch" and len(source_shape) == 2 and len(wanted) == 4:
        d, c, p, q = wanted
        if source_shape == (d, c * p * q):
            return wanted
    return tuple(source_shape)


def apply_transform(rename: Rename, tensor, wanted: tuple[int, ...]):
    """Convert one tensor (see :func:`target_shape`); returns a contiguous tensor of shape ``wanted``."""
    if rename.transform == "linear_to_conv_patch" and tensor.dim() == 2:
        d, c, p, q = wanted
        # Linear columns are (row-in-patch, col-in-patch, channel); Conv2d wants (channel, row, col).
        return tensor.reshape(d, p, q, c).permute(0, 3, 1, 2).contiguous()
    return tensor


@dataclass
class Plan:
    """The checked mapping of a release onto a model: ``renames[target]``, ``fresh`` targets (created),
    ``dropped`` sources (with reasons)."""

    renames: dict[str, Rename] = field(default_factory=dict)
    fresh: list[str] = field(default_factory=list)
    dropped: list[Drop] = field(default_factory=list)


def _listing(title: str, items: list[str], limit: int = 25) -> str:
    shown = items[:limit]
    more = f"\n    ... and {len(items) - limit} more" if len(items) > limit else ""
    return f"  {title} ({len(items)}):\n    " + "\n    ".join(shown) + more


def build_plan(source: dict[str, tuple[int, ...]], target: dict[str, tuple[int, ...]], layout: str,
               vit_layers: int) -> Plan:
    """Map every release tensor onto the model's state dict and check it one-to-one.

    Args:
        source: release key -> shape.
        target: VegaModel state-dict key -> shape (e.g. from a meta-device model).
        layout: ``"bagel"`` (act expert created fresh) or ``"vega"`` (act expert must be present).
        vit_layers: SigLIP layers the model runs.
    Raises:
        ValueError listing every unexpected, duplicated, mis-shaped and missing key.
    """
    plan = Plan()
    unexpected, mismatched, duplicated = [], [], []
    seen = set()  # targets claimed by some source key (mapped or mis-shaped): not reported missing as well
    for name in sorted(source):
        m = map_key(name, layout, vit_layers)
        if isinstance(m, Drop):
            plan.dropped.append(m)
        elif m is None or m.target not in target:
            hint = "  (act-expert weight: use `vega-hf convert vega`)" if layout == "bagel" and (
                "_moe_act" in name or name.startswith(_ACT_MODULES)) else ""
            unexpected.append(name + hint)
        elif m.target in seen:
            duplicated.append(f"{name} -> {m.target} (claimed twice)")
        elif target_shape(m, tuple(source[name]), tuple(target[m.target])) != tuple(target[m.target]):
            mismatched.append(f"{name} {list(source[name])} -> {m.target} expects {list(target[m.target])}")
            seen.add(m.target)
        else:
            plan.renames[m.target] = m
            seen.add(m.target)
    missing = [t for t in target if t not in seen]
    plan.fresh = [t for t in missing if layout == "bagel" and is_fresh(t)]
    missing = [t for t in missing if t not in plan.fresh]
    problems = [(title, items) for title, items in (
        ("unexpected release keys", unexpected), ("mis-shaped keys", mismatched),
        ("keys mapping to the same target", duplicated), ("model keys missing from the release", missing)) if items]
    if problems:
        raise ValueError(f"release checkpoint ({layout} layout) does not match the model:\n"
                         + "\n".join(_listing(t, i) for t, i in problems))
    return plan
