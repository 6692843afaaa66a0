"""Loader shim written by vega_hf.VegaPipeline.save_pretrained (needs the vega-hf package installed).

diffusers.DiffusionPipeline.from_pretrained(this_folder, trust_remote_code=True) imports this file to find
the pipeline class; vega_hf.VegaPipeline.from_pretrained(this_folder) does not need it.
"""

from vega_hf import VegaPipeline  # noqa: F401
