"""vega-hf: a Hugging Face-native implementation of Vega (vision-language-world-action driving model).

Importing the package registers ``VegaConfig`` / ``VegaModel`` with ``AutoConfig`` / ``AutoModel``
(model_type ``"vega"``), so saved folders load without ``trust_remote_code``.
"""

__version__ = "0.1.0"

from transformers import AutoConfig, AutoModel

from .configuration_vega import VegaConfig, VegaExpertConfig
from .modeling_vega import VegaKVCache, VegaModel, VegaOutput, VegaPreTrainedModel
from .processing_vega import Block, PackedSequence, pack

AutoConfig.register(VegaConfig.model_type, VegaConfig, exist_ok=True)
AutoConfig.register(VegaExpertConfig.model_type, VegaExpertConfig, exist_ok=True)
AutoModel.register(VegaConfig, VegaModel, exist_ok=True)

__all__ = [
    "__version__",
    "Block",
    "PackedSequence",
    "VegaConfig",
    "VegaExpertConfig",
    "VegaKVCache",
    "VegaModel",
    "VegaOutput",
    "VegaPreTrainedModel",
    "pack",
]
