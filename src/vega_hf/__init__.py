"""vega-hf: a Hugging Face-native implementation of Vega (vision-language-world-action driving model).

The public API, imported lazily (``import vega_hf`` loads neither torch nor transformers; a name is imported on
first use)::

    from vega_hf import VegaConfig, VegaModel, VegaPipeline, past_actions_from_poses

Where things live (one folder per part; each folder's ``__init__`` says what it owns):
``models/vega`` (config, network, attention, embeddings, KV cache, packing, action space), ``pipelines/vega``
(``VegaPipeline``), ``training``, ``data`` (NAVSIM reading, annotation, ``InstructScene``), ``sim``
(InstructScene-Sim), ``eval`` (PDM score, metrics, runner; ``eval/navsim``: the devkit agent), ``conversion``,
``commands`` (the ``vega-hf`` CLI), ``serve`` (the ``vega-hf serve`` web demo), ``distributed`` (Ray
scale-out, imported only with ``--ray-address``) and ``utils``.

Importing :class:`VegaConfig` / :class:`VegaModel` (or anything that uses them) registers them with
``AutoConfig`` / ``AutoModel`` (model_type ``"vega"``). When transformers is already imported, importing
``vega_hf`` registers them at once, so ``AutoModel.from_pretrained(folder)`` works without naming a class.
"""

# ruff: noqa: F401  (the TYPE_CHECKING imports below are the public API, listed in __all__ from _EXPORTS)
from __future__ import annotations

import importlib
import sys
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# public name -> module (relative to vega_hf) that defines it
_EXPORTS = {
    "VegaConfig": "models.vega.configuration_vega",
    "VegaExpertConfig": "models.vega.configuration_vega",
    "VegaModel": "models.vega.modeling_vega",
    "VegaOutput": "models.vega.modeling_vega",
    "VegaPreTrainedModel": "models.vega.modeling_vega",
    "VegaKVCache": "models.vega.kv_cache",
    "Block": "models.vega.packing",
    "PackedSequence": "models.vega.packing",
    "pack": "models.vega.packing",
    "VegaPipeline": "pipelines.vega.pipeline_vega",
    "VegaPipelineOutput": "pipelines.vega.pipeline_output",
    "past_actions_from_poses": "utils.poses",
    "InstructScene": "data.instructscene",
    "InstructSceneSim": "sim.dataset",
    "generate_scene": "sim.scene",
    "SceneGeometry": "sim.geometry",
    "PDMConfig": "eval.pdm",
    "score_plans": "eval.pdm",
    "VegaAgent": "eval.navsim.agent",
    "TrainConfig": "training.config",
    "load_train_config": "training.config",
    "train": "training.loop",
    "convert_release": "conversion.convert",
}
__all__ = ["__version__", *_EXPORTS]

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only (names re-exported through __all__)
    from .conversion.convert import convert_release
    from .data.instructscene import InstructScene
    from .eval.navsim.agent import VegaAgent
    from .eval.pdm import PDMConfig, score_plans
    from .models.vega.configuration_vega import VegaConfig, VegaExpertConfig
    from .models.vega.kv_cache import VegaKVCache
    from .models.vega.modeling_vega import VegaModel, VegaOutput, VegaPreTrainedModel
    from .models.vega.packing import Block, PackedSequence, pack
    from .pipelines.vega.pipeline_output import VegaPipelineOutput
    from .pipelines.vega.pipeline_vega import VegaPipeline
    from .sim.dataset import InstructSceneSim
    from .sim.geometry import SceneGeometry
    from .sim.scene import generate_scene
    from .training.config import TrainConfig, load_train_config
    from .training.loop import train
    from .utils.poses import past_actions_from_poses


# diffusers finds a component's load method by looking its base class up, by name, in the module that
# model_index.json names (["vega_hf", "VegaModel"] -> vega_hf.PreTrainedModel); not part of the public API.
_LOADER_BASES = {"PreTrainedModel": "transformers"}


def __getattr__(name: str):
    if name in _LOADER_BASES:
        return getattr(importlib.import_module(_LOADER_BASES[name]), name)
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'vega_hf' has no attribute {name!r}")
    # Not cached in globals(): the module (in sys.modules after the first use) stays the one source of truth.
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


class _LegacyModules:
    """Import hook for module paths that folders written before the package layout (0.1) import by name: the
    loader shim ``vega_pipeline.py`` of such a folder runs ``from vega_hf.pipeline_vega import VegaPipeline``.
    Each old path is served by the module that defines the class now; no file exists under the old name."""

    PATHS = {"vega_hf.pipeline_vega": "vega_hf.pipelines.vega.pipeline_vega"}

    @classmethod
    def find_spec(cls, fullname, path=None, target=None):
        if fullname not in cls.PATHS:
            return None
        import importlib.util

        return importlib.util.spec_from_loader(fullname, cls())

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        # importlib returns whatever sys.modules holds under the name after exec_module: the real module.
        sys.modules[module.__name__] = importlib.import_module(self.PATHS[module.__name__])


if not any(isinstance(f, type) and f.__name__ == "_LegacyModules" for f in sys.meta_path):
    sys.meta_path.append(_LegacyModules)

if "transformers" in sys.modules and "torch" in sys.modules:  # registering is cheap once both are loaded
    from .models.vega import modeling_vega  # noqa: F401
