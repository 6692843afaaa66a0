"""``vega-hf convert vega``: the authors' Vega release (BAGEL layout plus the ``_moe_act`` expert,
``norm_moe_act``, ``act2embed``, ``embed2act``, ``action_time_embedder``, ``action_pos_embed``) -> a VegaPipeline
folder. Nothing is created fresh: every model tensor must come from the release (sizes read from it).
"""

from __future__ import annotations

from .convert import ConversionResult, convert_release


def convert_vega(src, out, **kwargs) -> ConversionResult:
    """Convert a Vega release folder. ``kwargs``: see :func:`~vega_hf.conversion.convert.convert_release`."""
    if kwargs.get("act_sizes") is not None:
        raise ValueError("act_sizes: the act expert's sizes are read from the Vega release; do not pass them")
    kwargs.pop("act_sizes", None)
    return convert_release(src, out, "vega", **kwargs)
