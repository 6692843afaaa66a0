"""Checks of what a call's denoising loops produce: the velocities of every step, what a step-end callback
hands back, and the final plans. A VegaPipeline never returns a non-finite plan; these say what went wrong."""

from __future__ import annotations

import torch


def check_callback(callback, tensor_inputs, allowed) -> list:
    """The tensor names a ``callback_on_step_end`` receives (default ``["latents"]``); diffusers'
    ``PipelineCallback`` objects name their own."""
    if callback is None:
        return []
    from diffusers.callbacks import MultiPipelineCallbacks, PipelineCallback

    if isinstance(callback, (PipelineCallback, MultiPipelineCallbacks)):
        tensor_inputs = callback.tensor_inputs
    elif not callable(callback):
        raise ValueError(f"callback_on_step_end: expected a callable fn(pipe, step, timestep, tensors) -> dict, got "
                         f"{type(callback).__name__}")
    names = ["latents"] if tensor_inputs is None else list(tensor_inputs)
    bad = [n for n in names if n not in allowed]
    if bad:
        raise ValueError(f"callback_on_step_end_tensor_inputs: {bad} are not tensors of this pipeline; expected a "
                         f"subset of {list(allowed)}")
    return names


# ------------------------------------------------------------------------------------------------ outputs
def check_velocity_output(kind: str, step: int, raw: torch.Tensor, guided: torch.Tensor) -> None:
    """After the model call of denoising step ``step``: the raw (B, contexts, ...) and the guided ``kind``
    velocities are finite (a NaN there would silently become a NaN plan / image)."""
    if torch.isfinite(guided).all():  # a non-finite raw velocity reaches the guided one: one device sync per step
        return
    if not torch.isfinite(raw).all():
        raise ValueError(f"the model's {kind} velocities are not finite at step {step}; check the weights (NaN / inf "
                         "parameters, or values beyond the range of the model's dtype)")
    raise ValueError(f"the guided {kind} velocities are not finite at step {step}; lower the guidance scales")


def check_callback_output(out: dict, tensors: dict, step: int) -> None:
    """The tensors a ``callback_on_step_end`` returned replace the loop's: same shape, finite values."""
    for name, value in out.items():
        want = tuple(tensors[name].shape)
        if not isinstance(value, torch.Tensor) or tuple(value.shape) != want:
            got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(f"callback_on_step_end: returned {name} {got} at step {step}, expected a tensor {want}")
        if not torch.isfinite(value).all():
            raise ValueError(f"callback_on_step_end: returned {name} that are not finite at step {step}")


def check_plan_output(actions: torch.Tensor, trajectories: torch.Tensor) -> None:
    """The last guard before plans are returned: (B, N, T, A) actions and poses are finite."""
    if not torch.isfinite(actions).all():
        raise ValueError("the sampled actions are not finite; check the weights and callback_on_step_end")
    if not torch.isfinite(trajectories).all():
        raise ValueError("the trajectories are not finite after de-normalising the actions; check "
                         "config.action_mean / config.action_std (and past_actions)")
