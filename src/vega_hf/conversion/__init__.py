"""Conversion of released checkpoints (BAGEL-7B-MoT, the authors' Vega, FLUX VAE) to vega-hf folders.

``vega-hf convert bagel|vega --src DIR --out OUT`` (:mod:`.cli`); in Python::

    from vega_hf.conversion import convert_bagel, convert_vega
    result = convert_bagel("BAGEL-7B-MoT", "vega-7b-init")      # -> a VegaPipeline folder

Modules: :mod:`.keys` (rename tables), :mod:`.checkpoint` (streaming safetensors I/O), :mod:`.vae` (FLUX BFL
-> diffusers), :mod:`.tokenizer` (action markers), :mod:`.release` (release folder -> VegaConfig),
:mod:`.convert` (the end-to-end streaming conversion), :mod:`.output` (the ``--out`` folder: what a
conversion may replace or delete), :mod:`.bagel` / :mod:`.vega` (the two commands).
"""

from .bagel import convert_bagel
from .convert import ConversionResult, convert_release
from .vae import convert_flux_vae
from .vega import convert_vega

__all__ = ["ConversionResult", "convert_bagel", "convert_flux_vae", "convert_release", "convert_vega"]
