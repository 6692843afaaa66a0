"""The non-model parts of a converted VegaPipeline folder: scheduler, tokenizer, ``model_index.json``, loader shim.

The model itself is streamed by :mod:`.convert` (a 7B model is never built in memory), so
``VegaPipeline.save_pretrained`` cannot be called as a whole. Instead the real ``VegaPipeline`` is constructed
with a meta-device model (its constructor checks tokenizer ids and VAE geometry against the config), its
``save_config`` writes ``model_index.json``, and the loader shim is added the way its ``save_pretrained``
adds it; the result is the folder ``VegaPipeline.save_pretrained`` would write.
"""

from __future__ import annotations

from pathlib import Path

import torch



def default_scheduler():
    """The pipeline's flow-matching scheduler; its shift is set per call (3.0 for actions and images, §8)."""
    from diffusers import FlowMatchEulerDiscreteScheduler

    return FlowMatchEulerDiscreteScheduler(shift=3.0)


def write_pipeline_files(out, config, tokenizer, vae_dir: str = "vae") -> None:
    """Write ``scheduler/``, ``tokenizer/``, ``model_index.json`` and the loader shim into ``out``
    (``model/`` and ``vae/`` are written by the caller; ``vae/config.json`` must exist)."""
    from diffusers import AutoencoderKL

    from ..pipelines.vega import pipeline_vega
    from ..pipelines.vega.folder import write_folder_files
    from ..models.vega.modeling_vega import VegaModel

    out = Path(out)
    scheduler = default_scheduler()
    with torch.device("meta"):
        model = VegaModel(config)
        vae = AutoencoderKL.from_config(AutoencoderKL.load_config(out / vae_dir))
    pipe = pipeline_vega.VegaPipeline(model=model, vae=vae, scheduler=scheduler, tokenizer=tokenizer)
    scheduler.save_pretrained(out / "scheduler")
    tokenizer.save_pretrained(out / "tokenizer")
    pipe.save_config(out)
    write_folder_files(out, type(pipe).__name__)  # as VegaPipeline.save_pretrained does
