"""The model's action space: plans (poses) <-> normalised per-step deltas.

Actions are per-step deltas (dx, dy, dtheta) in metres / radians per 0.5 s step, each in the frame of the
previous pose (:mod:`vega_hf.utils.poses`), normalised as ``(delta - prior) / action_std``. The prior is
``action_mean`` (the paper) or, with ``action_prior="constant_velocity"``, the last past delta repeated, so that
an all-zero plan continues the ego's current speed and yaw rate (a stopped car stays exactly stopped). With
``action_dx_knee`` dx is companded first (:func:`to_action_space`) and mean / std / prior live in that space.

Legend: T = ``action_horizon`` future steps, K history frames (K - 1 past deltas), A = ``action_dim`` = 3.
"""

from __future__ import annotations

import numpy as np
import torch

from ...utils import poses as P
from .configuration_vega import VegaConfig


def to_action_space(deltas, config: VegaConfig):
    """(..., 3) raw deltas -> the space the mean / std apply in: dx companded when ``config.action_dx_knee``
    is set (``sqrt(|dx| k)`` below the knee k, ``(|dx| + k) / 2`` above: continuous, slope 1/2 at k)."""
    k = config.action_dx_knee
    if k is None:
        return deltas
    xp, a = P._lib(deltas), abs(deltas[..., :1])
    dx = xp.where(a < k, (a * k) ** 0.5, (a + k) / 2) * ((deltas[..., :1] > 0) * 2.0 - 1.0)
    return xp.concatenate([dx, deltas[..., 1:]], axis=-1)


def from_action_space(values, config: VegaConfig):
    """Inverse of :func:`to_action_space`."""
    k = config.action_dx_knee
    if k is None:
        return values
    xp, a = P._lib(values), abs(values[..., :1])
    dx = xp.where(a < k, a * a / k, 2 * a - k) * ((values[..., :1] > 0) * 2.0 - 1.0)
    return xp.concatenate([dx, values[..., 1:]], axis=-1)


def normalise(deltas, config: VegaConfig):
    """(..., 3) raw deltas (m, m, rad per 0.5 s step) -> normalised ``(space(delta) - mean) / std``."""
    return P.normalise_actions(to_action_space(deltas, config), config.action_mean, config.action_std)


def _prior(deltas, config: VegaConfig, past_deltas):
    """What the normalised actions are offsets from, in the action space (:func:`to_action_space`),
    broadcastable to ``deltas`` (..., T, 3): ``action_mean`` for ``action_prior="mean"``; the last of
    ``past_deltas`` (..., K-1, 3) (raw, oldest first) for ``"constant_velocity"``."""
    if config.action_prior == "mean":
        value = config.action_mean
    elif past_deltas is None:
        raise ValueError("past_deltas: required with config.action_prior='constant_velocity' (the plan is an "
                         "offset from the last past action); got None")
    else:
        value = past_deltas[..., -1:, :]
    if isinstance(deltas, torch.Tensor):
        value = torch.as_tensor(value, dtype=deltas.dtype, device=deltas.device)
    else:
        value = np.asarray(value, dtype=deltas.dtype)
    return value if config.action_prior == "mean" else to_action_space(value, config)


def plan_to_actions(plan_poses, config: VegaConfig, past_deltas=None):
    """(..., T, 3) future poses in the current ego frame -> (..., T, 3) normalised per-step deltas
    ``(space(delta) - prior) / action_std`` (prior: see :func:`_prior`; ``past_deltas`` (..., K-1, 3) raw)."""
    deltas = to_action_space(P.poses_to_deltas(plan_poses), config)
    return P.normalise_actions(deltas, _prior(deltas, config, past_deltas), config.action_std)


def actions_to_plan(actions, config: VegaConfig, past_deltas=None):
    """(..., T, 3) normalised deltas -> (..., T, 3) poses (x, y, heading) in the current ego frame; inverse
    of :func:`plan_to_actions` for the same ``past_deltas``."""
    zero = [0.0] * config.action_dim
    space = P.denormalise_actions(actions, zero, config.action_std) + _prior(actions, config, past_deltas)
    return P.deltas_to_poses(from_action_space(space, config))


def normalised_past_actions(history_poses, config: VegaConfig):
    """(..., K, 3) history poses (oldest first, ego frame) -> (..., K-1, 3) normalised deltas k -> k+1 (what the
    model reads; the pipeline takes the raw deltas, :func:`vega_hf.utils.poses.past_actions_from_poses`)."""
    return normalise(P.poses_to_deltas(history_poses[..., 1:, :], start=history_poses[..., 0, :]), config)
