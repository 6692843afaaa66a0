"""``vega-hf convert bagel``: a BAGEL-7B-MoT download -> a VegaPipeline folder (act expert created fresh).

BAGEL has the und / gen experts, the ViT, connector, VAE embedders and heads; the act expert of every layer,
``norm.act``, ``act2embed``, ``embed2act``, ``action_time_embedder`` and ``action_pos_embed`` are created with
the documented init (:mod:`.convert`) at the paper's sizes (256 / 1024) unless ``act_sizes`` says otherwise.
"""

from __future__ import annotations

from .convert import ConversionResult, convert_release
from .release import PAPER_ACT_SIZES


def convert_bagel(src, out, *, act_sizes: tuple[int, int] = PAPER_ACT_SIZES, **kwargs) -> ConversionResult:
    """Convert a BAGEL-7B-MoT folder. ``kwargs``: see :func:`~vega_hf.conversion.convert.convert_release`."""
    return convert_release(src, out, "bagel", act_sizes=tuple(act_sizes), **kwargs)
