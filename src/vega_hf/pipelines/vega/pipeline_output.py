"""The output of a :class:`~vega_hf.VegaPipeline` call (diffusers' ``BaseOutput``: a dataclass and a tuple)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from diffusers.utils import BaseOutput


@dataclass
class VegaPipelineOutput(BaseOutput):
    """Output of :class:`VegaPipeline`.

    Attributes:
        trajectories: (B, N, T, 3) poses (x m, y m, heading rad) in the current ego frame, 0.5 s apart
            (numpy float64; torch float32 for ``output_type`` "pt" / "latent").
        actions: (B, N, T, 3) the same plans as normalised per-step deltas (the model's action space: offsets
            from ``config.action_prior``, see :func:`vega_hf.models.vega.action_space.plan_to_actions`).
        selected_index: (B,) the plan ``select`` chose per scene (0 without ``select``); the future image
            continues that plan.
        future_images: with ``generate_future_image``: the predicted front image at the world-model frame
            (``config.world_model``; plan end by default) - list of PIL, (B, H, W, 3) numpy / (B, 3, H, W)
            torch in [0, 1], or (B, C, h, w) model latents for ``output_type="latent"``.
    """

    trajectories: np.ndarray | torch.Tensor
    actions: np.ndarray | torch.Tensor
    selected_index: np.ndarray | torch.Tensor
    future_images: list | np.ndarray | torch.Tensor | None = None
