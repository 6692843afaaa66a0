"""The sampling grid of a VegaPipeline call, set on the pipeline's own scheduler (architecture.md §8).

Flow convention: t = 1 is noise, x_t = (1 - t) x0 + t eps, the network returns v = eps - x0, and an Euler
step from t_i to t_{i+1} is x <- x - v (t_i - t_{i+1}).

A call asks for N grid points: the scheduler is given t = linspace(1, 0, N)[:-1] (N - 1 model evaluations;
it appends t = 0) and the call's shift s. diffusers' ``FlowMatchEulerDiscreteScheduler`` as every VegaPipeline
folder saves it (no dynamic shifting, no Karras / exponential / beta sigmas, no terminal stretch) turns that
into the paper's grid t' = s t / (1 + (s - 1) t) and takes exactly the Euler step above. The scheduler is a
component like any other: swap it (``pipe.scheduler = FlowMatchEulerDiscreteScheduler.from_config(
pipe.scheduler.config, use_karras_sigmas=True)``) and the grid follows its options, as in diffusers pipelines.
"""

from __future__ import annotations

import inspect
import math

import torch


def retrieve_timesteps(scheduler, num_points: int, shift: float, device=None) -> torch.Tensor:
    """Set ``scheduler`` to an N-point grid with shift ``shift`` and return its timesteps.

    Args:
        scheduler: a diffusers flow-matching scheduler that accepts ``set_timesteps(sigmas=...)``.
        num_points: N >= 2 grid points, t = 1 ... 0.
        shift: s > 0 (3 in the paper); schedulers with dynamic shifting get the ``mu`` that gives this s.
    Returns:
        (N - 1,) timesteps; ``scheduler.sigmas`` holds the N grid points t'_0 = 1 > ... > t'_{N-1} = 0
        (for the default scheduler) and ``scheduler.step`` walks them.
    """
    if "sigmas" not in inspect.signature(scheduler.set_timesteps).parameters:
        raise ValueError(f"scheduler: {type(scheduler).__name__} does not take custom sigmas; use a flow-matching "
                         "scheduler such as diffusers' FlowMatchEulerDiscreteScheduler")
    kwargs = {}
    if scheduler.config.get("use_dynamic_shifting", False):
        # mu is the shift itself for the linear time shift and its log for the exponential one.
        kwargs["mu"] = shift if scheduler.config.get("time_shift_type") == "linear" else math.log(shift)
    elif hasattr(scheduler, "set_shift"):
        scheduler.set_shift(shift)
    elif not math.isclose(float(scheduler.config.get("shift", shift)), shift):
        raise ValueError(f"timestep_shift: {type(scheduler).__name__} cannot change its shift per call "
                         f"(its config has shift={scheduler.config.get('shift')}); pass that value or None")
    # torch's float32 linspace, as the model was validated with (a float64 grid differs in the last bit).
    scheduler.set_timesteps(sigmas=torch.linspace(1.0, 0.0, num_points)[:-1].tolist(), device=device, **kwargs)
    return scheduler.timesteps
