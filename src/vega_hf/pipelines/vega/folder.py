"""The on-disk format of a VegaPipeline folder: what ``model_index.json`` names, and the loader shim.

diffusers records a component defined outside its own libraries under its full module path
(``["vega_hf.models.vega.modeling_vega", "VegaModel"]``), so every internal move of a module would break every
saved folder. A VegaPipeline folder names its components by the package's public API instead
(``["vega_hf", "VegaModel"]``, :data:`vega_hf.__all__`), and loading maps the module paths of folders written
before that (``["vega_hf.modeling_vega", "VegaModel"]``) to the same public names.

``vega_pipeline.py`` is written beside ``model_index.json`` so that
``DiffusionPipeline.from_pretrained(folder, trust_remote_code=True)`` finds the pipeline class (diffusers
otherwise looks the class name up inside diffusers); ``VegaPipeline.from_pretrained(folder)`` does not need it.
"""

from __future__ import annotations

import json
import os

from ...utils.io import atomic_write_text

PACKAGE = "vega_hf"
SHIM_MODULE = "vega_pipeline"
SHIM_SOURCE = '''"""Loader shim written by vega_hf.VegaPipeline.save_pretrained (needs the vega-hf package installed).

diffusers.DiffusionPipeline.from_pretrained(this_folder, trust_remote_code=True) imports this file to find
the pipeline class; vega_hf.VegaPipeline.from_pretrained(this_folder) does not need it.
"""

from vega_hf import VegaPipeline  # noqa: F401
'''


def _public(entry):
    """``[library, class]`` of one component with any ``vega_hf.*`` module path replaced by ``vega_hf``."""
    import vega_hf

    if (isinstance(entry, (list, tuple)) and len(entry) == 2 and isinstance(entry[0], str)
            and entry[0].startswith(PACKAGE + ".") and entry[1] in vega_hf.__all__):
        return [PACKAGE, entry[1]]
    return entry


def portable_index(index: dict) -> dict:
    """``model_index.json`` contents with components named by the public API (see the module docstring)."""
    return {k: v if k.startswith("_") else _public(v) for k, v in index.items()}


def write_folder_files(folder, pipeline_class_name: str) -> None:
    """Rewrite ``folder/model_index.json`` in the portable form and add the loader shim (atomically)."""
    atomic_write_text(os.path.join(folder, f"{SHIM_MODULE}.py"), SHIM_SOURCE)
    path = os.path.join(folder, "model_index.json")
    with open(path, encoding="utf-8") as f:
        index = portable_index(json.load(f))
    index["_class_name"] = [SHIM_MODULE, pipeline_class_name]
    atomic_write_text(path, json.dumps(index, indent=2, sort_keys=True) + "\n")


class FolderFormatMixin:
    """Save / load hooks of :class:`~vega_hf.pipelines.vega.pipeline_vega.VegaPipeline` (before
    ``DiffusionPipeline`` in its bases)."""

    def save_pretrained(self, save_directory, **kwargs):
        """diffusers' folder (model/, vae/, scheduler/, tokenizer/, model_index.json) with components named
        ``["vega_hf", class]``, plus the loader shim."""
        super().save_pretrained(save_directory, **kwargs)
        write_folder_files(save_directory, type(self).__name__)

    @classmethod
    def load_config(cls, *args, **kwargs):
        # Loading through this class needs no shim: turn ["vega_pipeline", "VegaPipeline"] back into the plain
        # class name so diffusers does not import (and ask trust for) the shim module.
        out = super().load_config(*args, **kwargs)
        config = out[0] if isinstance(out, tuple) else out
        if isinstance(config.get("_class_name"), (list, tuple)):
            config["_class_name"] = config["_class_name"][-1]
        return out

    @classmethod
    def extract_init_dict(cls, config_dict, **kwargs):
        # Both loading routes (this class, DiffusionPipeline + shim) pass through here: map old module paths.
        return super().extract_init_dict(portable_index(config_dict), **kwargs)
