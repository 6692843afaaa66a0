"""Sampling grid, classifier-free guidance and the consensus plan choice of the Vega pipeline (architecture.md §8).

Flow convention: t = 1 is noise, x_t = (1 - t) x0 + t eps, the network returns v = eps - x0, and an Euler
step from t_i to t_{i+1} is x <- x - v (t_i - t_{i+1}).

Grid: t = linspace(1, 0, N), shifted t' = s t / (1 + (s - 1) t), N - 1 model evaluations. diffusers'
``FlowMatchEulerDiscreteScheduler`` with ``shift=s`` given the N - 1 unshifted sigmas (it appends t = 0)
produces exactly this grid and this Euler step.

Guidance is nested, not additive. Actions (per-token renorm after the text stage):
    v_txt = v_notext + s_text (v_cond - v_notext)
    v_txt <- v_txt * clamp(|v_cond| / |v_txt|, renorm_min, 1)      norms over the A channels of each step
    v     = v_noimg + s_img (v_txt - v_noimg)
Future image (contexts cond / no-text / no-image / no-action, all continuing the clean planned action except
no-action), one more nesting level, then a global renorm over each image (BAGEL's image-generation default):
    v_txt = v_notext + s_text (v_cond - v_notext)
    v_img = v_noimg + s_img (v_txt - v_noimg)
    v     = v_noact + s_act (v_img - v_noact)
    v    <- v * clamp(||v_cond|| / ||v||, renorm_min, 1)              norm over all tokens and channels
A scale of exactly 1 removes its stage (its context is then not evaluated at all).
"""

from __future__ import annotations

import numpy as np
import torch
from diffusers import FlowMatchEulerDiscreteScheduler


_PLAIN_GRID = dict(use_dynamic_shifting=False, shift_terminal=None, use_karras_sigmas=False, use_exponential_sigmas=False,
                   use_beta_sigmas=False, invert_sigmas=False, stochastic_sampling=False)


def make_scheduler(scheduler, num_points: int, shift: float, device=None) -> FlowMatchEulerDiscreteScheduler:
    """A fresh scheduler (the pipeline's config, ``shift`` overridden) set to the N-point shifted grid.

    ``sigmas`` of the result holds the N grid points t'_0 = 1 > ... > t'_{N-1} = 0; one instance per
    denoised quantity because ``step`` advances an internal index. Options of the component's config that
    would bend this grid (dynamic shifting, Karras / exponential / beta sigmas, terminal stretch, stochastic
    steps) are switched off: the model was trained for, and is sampled on, this one grid.
    """
    sched = FlowMatchEulerDiscreteScheduler.from_config(scheduler.config, **_PLAIN_GRID, shift=shift)
    sched.set_timesteps(sigmas=torch.linspace(1.0, 0.0, num_points)[:-1].tolist(), device=device)
    return sched


def _renorm(v: torch.Tensor, v_ref: torch.Tensor, dims, renorm_min: float) -> torch.Tensor:
    """Scale ``v`` down so its norm over ``dims`` does not exceed that of ``v_ref`` (never up)."""
    n_ref = torch.linalg.vector_norm(v_ref, dim=dims, keepdim=True)
    n = torch.linalg.vector_norm(v, dim=dims, keepdim=True)
    ratio = torch.where(n > 0, n_ref / n.clamp_min(torch.finfo(n.dtype).tiny), torch.ones_like(n))
    return v * ratio.clamp(min=renorm_min, max=1.0)


def guide_actions(v_cond, v_notext=None, v_noimg=None, text_scale: float = 4.0, image_scale: float = 2.0,
                  renorm_min: float = 0.0) -> torch.Tensor:
    """Nested text / image CFG for action velocities (..., T, A); a ``None`` branch skips its stage."""
    v = v_cond
    if v_notext is not None:
        v = _renorm(v_notext + text_scale * (v_cond - v_notext), v_cond, -1, renorm_min)
    if v_noimg is not None:
        v = v_noimg + image_scale * (v - v_noimg)
    return v


def guide_image(v_cond, v_notext=None, v_noimg=None, v_noact=None, text_scale: float = 4.0,
                image_scale: float = 2.0, action_scale: float = 2.0, renorm_min: float = 0.0) -> torch.Tensor:
    """Nested text / image / action CFG for image token velocities (B, N_tok, D_lat), global renorm per image."""
    v = v_cond
    if v_notext is not None:
        v = v_notext + text_scale * (v - v_notext)
    if v_noimg is not None:
        v = v_noimg + image_scale * (v - v_noimg)
    if v_noact is not None:
        v = v_noact + action_scale * (v - v_noact)
    if v is v_cond:
        return v
    return _renorm(v, v_cond, tuple(range(1, v.ndim)), renorm_min)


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
