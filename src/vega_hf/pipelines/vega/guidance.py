"""Classifier-free guidance and the consensus plan choice of the Vega pipeline (architecture.md §8).

Velocities v = eps - x0 (t = 1 is noise; the grid is in :mod:`.scheduling`).

Guidance is nested, not additive. Actions (per-token renorm after the text stage; the past-action stage
only for a ``config.past_actions_droppable`` model called with past actions, in the release's order text,
action, image: its ``_forward_flow_action`` with ``cfg_act_scale``):
    v_txt = v_notext + s_text (v_cond - v_notext)
    v_txt <- v_txt * clamp(|v_cond| / |v_txt|, renorm_min, 1)      norms over the A channels of each step
    v_act = v_nopast + s_act (v_txt - v_nopast)                   no-past-action context: past actions dropped
    v     = v_noimg + s_img (v_act - v_noimg)
Future image (contexts cond / no-text / no-image, each continuing the clean planned action, and no-action,
the prefix before the action), nested as the release's ``cfg_renorm_type="text_channel"``: the text stage is
renormed per token against v_cond as for actions, then the action stage, then the image stage:
    v_txt = v_notext + s_text (v_cond - v_notext)
    v_txt <- v_txt * clamp(|v_cond| / |v_txt|, renorm_min, 1)      norms over the D_lat channels of each token
    v_act = v_noact + s_act (v_txt - v_noact)
    v     = v_noimg + s_img (v_act - v_noimg)
A scale of exactly 1 removes its stage (its context is then not evaluated at all).
"""

from __future__ import annotations

import operator

import numpy as np
import torch


def as_velocity(raw: torch.Tensor, x_t: torch.Tensor, sigma, loss_type: str) -> torch.Tensor:
    """Head outputs of the CFG branches -> velocities v = eps - x0, before guidance (which compares norms):
    unchanged for ``loss_type="velocity"``; for ``"epsilon"``, :func:`~vega_hf.models.vega.modeling_vega.
    prediction_to_velocity` at the branches' input ``x_t`` (broadcast) and noise level ``sigma`` (the one the
    model was fed)."""
    if loss_type == "velocity":
        return raw
    from ...models.vega.modeling_vega import prediction_to_velocity

    t = torch.as_tensor(float(sigma), dtype=raw.dtype, device=raw.device)
    return prediction_to_velocity(raw, x_t.to(raw), t, loss_type)


def _renorm(v: torch.Tensor, v_ref: torch.Tensor, dims, renorm_min: float) -> torch.Tensor:
    """Scale ``v`` down so its norm over ``dims`` does not exceed that of ``v_ref`` (never up)."""
    n_ref = torch.linalg.vector_norm(v_ref, dim=dims, keepdim=True)
    n = torch.linalg.vector_norm(v, dim=dims, keepdim=True)
    ratio = torch.where(n > 0, n_ref / n.clamp_min(torch.finfo(n.dtype).tiny), torch.ones_like(n))
    return v * ratio.clamp(min=renorm_min, max=1.0)


def guide_actions(v_cond, v_notext=None, v_noimg=None, text_scale: float = 4.0, image_scale: float = 2.0,
                  renorm_min: float = 0.0, v_nopast=None, action_scale: float = 2.0) -> torch.Tensor:
    """Nested text / past-action / image CFG for action velocities (..., T, A); a ``None`` branch skips its
    stage. (The release skips every stage when text guidance is off, and its past-action stage when image
    guidance is off; here each stage depends only on its own branch.)"""
    v = v_cond
    if v_notext is not None:
        v = _renorm(v_notext + text_scale * (v_cond - v_notext), v_cond, -1, renorm_min)
    if v_nopast is not None:
        v = v_nopast + action_scale * (v - v_nopast)
    if v_noimg is not None:
        v = v_noimg + image_scale * (v - v_noimg)
    return v


def guide_image(v_cond, v_notext=None, v_noimg=None, v_noact=None, text_scale: float = 4.0,
                image_scale: float = 2.0, action_scale: float = 2.0, renorm_min: float = 0.0) -> torch.Tensor:
    """Nested text / action / image CFG for image token velocities (B, N_tok, D_lat), the release's
    ``text_channel`` order: per-token renorm after the text stage (module docstring); ``None`` skips a stage.
    (When text guidance is off the release skips every stage; here the others still apply.)"""
    v = v_cond
    if v_notext is not None:
        v = _renorm(v_notext + text_scale * (v_cond - v_notext), v_cond, -1, renorm_min)
    if v_noact is not None:
        v = v_noact + action_scale * (v - v_noact)
    if v_noimg is not None:
        v = v_noimg + image_scale * (v - v_noimg)
    return v


def medoid_index(plans) -> int:
    """Consensus choice among N sampled plans (N, T, >=2) poses: the plan whose mean distance over the T
    waypoints (x, y) to the other plans is smallest (the first on ties; 0 for N = 1).

    It uses nothing but the samples (no map, no ground truth): a plan in the bulk of the sampled distribution
    is preferred to an outlier draw, a minimum-Bayes-risk choice under the average-displacement loss.
    """
    p = np.asarray(plans, dtype=np.float64)
    if p.ndim != 3 or p.shape[0] < 1 or p.shape[-1] < 2:
        raise ValueError(f"plans: expected (N, T, >=2) poses with N >= 1, got shape {p.shape}")
    dist = np.linalg.norm(p[:, None, :, :2] - p[None, :, :, :2], axis=-1).mean(-1)  # (N, N) mean waypoint distance
    return int(np.argmin(dist.sum(1)))


def choose_plans(select, scenes: list, plans: torch.Tensor) -> torch.Tensor:
    """Best-of-N: the (B,) plan index per scene, 0 without ``select``.

    Args:
        select: None, "medoid" (:func:`medoid_index`) or ``select(scene, plans) -> int``.
        scenes: B per-scene objects handed to ``select`` (a caller's scene, or {"index", "instruction", "images"}).
        plans: (B, N, T, 3) poses; ``select`` sees one scene's (N, T, 3) as numpy.
    """
    b, n = plans.shape[:2]
    chosen = torch.zeros(b, dtype=torch.long)
    if select == "medoid":  # the built-in by name goes through the same per-scene path as any callable
        select = lambda scene, p: medoid_index(p)  # noqa: E731
    if select is not None:
        for i in range(b):
            chosen[i] = _check_index(select(scenes[i], plans[i].numpy()), n)
    return chosen


def _check_index(value, n: int) -> int:
    try:
        index = operator.index(value)
    except TypeError:
        raise ValueError(f"select: must return an integer plan index, got {type(value).__name__}") from None
    if not 0 <= index < n:
        raise ValueError(f"select: returned index {index}, expected 0 <= index < num_trajectories={n}")
    return index
