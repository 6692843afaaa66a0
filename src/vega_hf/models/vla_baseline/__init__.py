"""The VLA baseline of the paper (§4.3, "VLA Baseline"): a Qwen2.5-VL with a planning head that regresses the 8
future poses, trained on the same rows as Vega (issue 20, arm 5). See :mod:`.modeling_vla`."""

from .configuration_vla import VlaBaselineConfig
from .modeling_vla import VlaBaselineModel, VlaPlanner
from .training_vla import VlaTrainSettings, train_vla

__all__ = ["VlaBaselineConfig", "VlaBaselineModel", "VlaPlanner", "VlaTrainSettings", "train_vla"]
