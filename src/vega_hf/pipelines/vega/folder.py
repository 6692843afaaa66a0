"""The on-disk format of a VegaPipeline folder: what ``model_index.json`` names, and the loader shim.

diffusers records a component defined outside its own libraries under its full module path
(``["vega_hf.models.vega.modeling_vega", "VegaModel"]``), so every internal move of a module would break every
saved folder. A VegaPipeline folder names its components by the package's public API instead
(``["vega_hf", "VegaModel"]``, :data:`vega_hf.__all__`), and loading maps the module paths of folders written
before that (``["vega_hf.modeling_vega", "VegaModel"]``) to the same public names.

``vega_pipeline.py`` is written beside ``model_index.json`` so that
``DiffusionPipeline.from_pretrained(folder, trust_remote_code=True)`` finds the pipeline class (diffusers
otherwise looks the class name up inside diffusers); ``VegaPipeline.from_pretrained(folder)`` does not need it.

Publishing: diffusers' ``save_pretrained(push_to_hub=True)`` uploads before this module rewrites
``model_index.json`` and writes the shim, and its ``push_to_hub`` replaces the card with a generic one read
from the Hub. :meth:`FolderFormatMixin.push_to_hub` instead uploads exactly the folder ``save_pretrained``
writes, with the pipeline's own card (a ``huggingface_hub.ModelCard``). A pushed folder loads by repo id,
also offline from the hub cache: ``VegaPipeline.from_pretrained("org/name")`` (diffusers resolves it with
``snapshot_download``).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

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


def pipeline_card(pipeline, model_card=None):
    """The ``ModelCard`` a pushed pipeline carries: ``model_card`` (a ``ModelCard`` or a card file) when
    given, else the ``README.md`` of the local folder the pipeline was loaded from (an exported run's card,
    with its model-index), else a short card with the library's metadata."""
    from huggingface_hub import ModelCard, ModelCardData

    from ...utils import hub

    if model_card is not None:
        if isinstance(model_card, ModelCard):
            return model_card
        hub.check_card(model_card)
        return ModelCard.load(Path(model_card))
    source = getattr(pipeline, "name_or_path", None) or pipeline.config.get("_name_or_path")
    if source and os.path.isfile(os.path.join(source, "README.md")):
        hub.check_card(os.path.join(source, "README.md"))
        return ModelCard.load(Path(source) / "README.md")
    data = ModelCardData(license=hub.LICENSE, library_name=hub.LIBRARY_NAME, pipeline_tag=hub.PIPELINE_TAG,
                         tags=list(hub.MODEL_TAGS))
    body = (f"# {type(pipeline).__name__}\n\nA Vega planner saved by vega-hf. Load it with "
            "`vega_hf.VegaPipeline.from_pretrained(<repo id or folder>)`; it plans 8 steps (0.5 s, 4 s) from 4 "
            "front-camera frames and an instruction. No training or evaluation record came with it.\n")
    return hub.model_card(data, body)


_HUB_ARGS = ("repo_id", "token", "private", "commit_message", "create_pr")


class FolderFormatMixin:
    """Save / load / publish hooks of :class:`~vega_hf.pipelines.vega.pipeline_vega.VegaPipeline` (before
    ``DiffusionPipeline`` in its bases)."""

    def save_pretrained(self, save_directory, push_to_hub: bool = False, model_card=None, **kwargs):
        """diffusers' folder (model/, vae/, scheduler/, tokenizer/, model_index.json) with components named
        ``["vega_hf", class]``, plus the loader shim. ``push_to_hub=True`` (with ``repo_id=``, default the
        folder's name, ``token``, ``private``, ``commit_message``, ``create_pr``) then uploads that folder
        with the pipeline's card (see :func:`pipeline_card`)."""
        hub_kwargs = {k: kwargs.pop(k) for k in _HUB_ARGS if k in kwargs}
        super().save_pretrained(save_directory, **kwargs)  # never diffusers' push: it uploads too early
        write_folder_files(save_directory, type(self).__name__)
        if push_to_hub:
            from ...utils.hub import upload_folder

            pipeline_card(self, model_card).save(os.path.join(save_directory, "README.md"))
            repo_id = hub_kwargs.pop("repo_id", Path(save_directory).name)
            return upload_folder(save_directory, repo_id, **hub_kwargs)
        return None

    def push_to_hub(self, repo_id: str, commit_message: str | None = None, private: bool | None = None,
                    token: str | None = None, create_pr: bool = False, model_card=None,
                    safe_serialization: bool = True, variant: str | None = None):
        """Upload this pipeline's folder (exactly what ``save_pretrained`` writes, plus ``README.md``: see
        :func:`pipeline_card`) to the Hub repo ``repo_id``; returns the ``CommitInfo``."""
        from ...utils.hub import upload_folder

        with tempfile.TemporaryDirectory(prefix="vega-push-") as tmp:
            self.save_pretrained(tmp, safe_serialization=safe_serialization, variant=variant)
            pipeline_card(self, model_card).save(os.path.join(tmp, "README.md"))
            return upload_folder(tmp, repo_id, token=token, private=private, create_pr=create_pr,
                                 commit_message=commit_message or f"Upload {type(self).__name__}")

    @classmethod
    def download(cls, pretrained_model_name, **kwargs) -> str:
        """A Hub repo id -> its local snapshot folder, through ``huggingface_hub.snapshot_download`` (with
        ``HF_HUB_OFFLINE=1`` or ``local_files_only=True``: from the hub cache alone).

        diffusers' own ``download`` reads ``["vega_hf", "VegaModel"]`` in ``model_index.json`` as a diffusers
        module name and refuses the repo, and would treat the shim as remote code; a VegaPipeline folder holds
        only the pipeline's files, so the whole snapshot is fetched."""
        from huggingface_hub import snapshot_download

        return snapshot_download(pretrained_model_name, revision=kwargs.get("revision"),
                                 cache_dir=kwargs.get("cache_dir"), token=kwargs.get("token"),
                                 local_files_only=bool(kwargs.get("local_files_only")),
                                 force_download=bool(kwargs.get("force_download")))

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
