"""LoRA adapters (peft) on chosen experts and modules of a VegaModel, and parameter counts."""

from __future__ import annotations

from ..models.vega.modeling_vega import VegaModel
from .config import LoraSection


def lora_target_regex(experts, modules) -> str:
    """A full-match regex for peft's ``target_modules``: the named projections of the named experts only.

    Module names are ``layers.N.experts.<expert>.<q|k|v|o>_proj`` and ``...experts.<expert>.mlp.<gate|up|down>_proj``;
    a plain ``"q_proj"`` would match every expert's (peft matches names exactly or as a dotted suffix).
    """
    attn = [m for m in modules if m in ("q_proj", "k_proj", "v_proj", "o_proj")]
    mlp = [f"mlp\\.{m}" for m in modules if m in ("gate_proj", "up_proj", "down_proj")]
    return rf"(.*\.)?layers\.\d+\.experts\.({'|'.join(experts)})\.({'|'.join(attn + mlp)})"


def apply_lora(model: VegaModel, lora: LoraSection):
    """Wrap ``model`` in a peft ``PeftModel``: LoRA adapters on ``lora.modules`` of ``lora.experts``; every
    other weight frozen except ``lora.modules_to_save``. Returns the PeftModel."""
    from peft import LoraConfig, get_peft_model

    missing = [e for e in lora.experts if e not in model.config.expert_names]
    if missing:
        raise ValueError(f"lora.experts: the model has experts {list(model.config.expert_names)}, not {missing}")
    config = LoraConfig(r=lora.r, lora_alpha=lora.alpha, lora_dropout=lora.dropout,
                        target_modules=lora_target_regex(lora.experts, lora.modules),
                        modules_to_save=list(lora.modules_to_save) or None)
    return get_peft_model(model, config)


def count_parameters(model) -> dict[str, int]:
    """{"trainable": n, "total": n} parameter counts."""
    total = sum(p.numel() for p in model.parameters())
    return {"trainable": sum(p.numel() for p in model.parameters() if p.requires_grad), "total": total}
