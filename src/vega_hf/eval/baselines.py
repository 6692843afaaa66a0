"""Planners the evaluation runner compares: the expert, constant velocity, and a ``VegaPipeline`` adapter.

Every planner is a callable ``plan_fn(examples, instructions, num_trajectories) -> np.ndarray``
(B, N, 8, 3) of poses at t = 0.5 ... 4.0 s in the ego frame, where ``examples`` are rows of the example
schema (:mod:`vega_hf.data.schema`) and ``instructions`` the texts to follow (the runner passes the
default instruction for the "default instruction" baseline). A planner may instead return a
``(plans, selected_index (B,))`` pair when it picks one of its N plans itself.
"""

from __future__ import annotations

import numpy as np

from ..data.schema import NUM_HISTORY, PLAN_SLICE
from ..utils.poses import past_actions_from_poses

PLAN_TIMES = np.arange(1, 9) * 0.5  # s


def example_poses(example) -> np.ndarray:
    """(14, 3) float64 poses of an example (t = -1.5 ... +5.0 s, ego frame)."""
    poses = np.asarray(example["poses"], dtype=np.float64)
    if poses.shape != (14, 3):
        raise ValueError(f"example['poses']: expected (14, 3), got {poses.shape}")
    return poses


def example_past_actions(example) -> np.ndarray:
    """(3, 3) raw past ego deltas of an example, oldest first: t = -1.5 -> -1.0 -> -0.5 -> 0.0 s, each
    (dx, dy, dtheta) in m, m, rad in the frame of the earlier pose (what ``VegaPipeline(past_actions=)``
    takes for a model trained with ``history_actions="interleave"``)."""
    return past_actions_from_poses(example_poses(example)[:NUM_HISTORY])


def pipeline_past_actions(pipe, examples):
    """``past_actions`` for ``pipe`` on ``examples``: (B, 3, 3) raw deltas when its model was trained with
    interleaved past actions, else None (the model takes none)."""
    config = getattr(getattr(pipe, "model", None), "config", None)
    if getattr(config, "history_actions", "none") == "none":
        return None
    return np.stack([example_past_actions(ex) for ex in examples])


def example_velocity(example) -> np.ndarray:
    """(2,) ego velocity at t0 (m/s, ego frame) from ``ego_status``."""
    return np.asarray(example["ego_status"]["velocity"], dtype=np.float64)[:2]


def expert_planner(examples, instructions, num_trajectories: int = 1) -> np.ndarray:
    """The logged / expert future (poses 4..11): the upper bound of every table. N is always 1."""
    return np.stack([example_poses(ex)[PLAN_SLICE] for ex in examples])[:, None]


def constant_velocity_plan(speed: float) -> np.ndarray:
    """(8, 3) straight plan at ``speed`` m/s along the current heading (NAVSIM's ConstantVelocityAgent)."""
    return np.stack([speed * PLAN_TIMES, np.zeros(8), np.zeros(8)], -1)


def constant_velocity_planner(examples, instructions, num_trajectories: int = 1) -> np.ndarray:
    """Constant speed |v0| straight ahead, ignoring the instruction. N is always 1."""
    return np.stack([constant_velocity_plan(float(np.hypot(*example_velocity(ex)))) for ex in examples])[:, None]


class PipelinePlanner:
    """Adapter from a ``VegaPipeline`` to the planner protocol.

    Calls ``pipe(images=[history frames per example], instruction=[texts], num_trajectories=N,
    generator=torch.Generator().manual_seed(seed + call index), **pipe_kwargs)`` and returns
    ``(out.trajectories, out.selected_index)`` (the latter when the pipeline reports one). A model trained
    with interleaved past actions also gets each example's past ego deltas (:func:`example_past_actions`),
    unless ``past_actions=False``: then it plans from frames and instruction alone (models trained with
    ``past_actions_droppable``; the pipeline refuses the call for others). A pipeline without a frame cache gets
    one (16 frames): examples of one scene come in a row and share history frames, and the cache is exact
    (``VegaPipeline.enable_frame_cache``).
    """

    def __init__(self, pipe, seed: int = 0, past_actions: bool = True, **pipe_kwargs):
        self.pipe = pipe
        self.past_actions = bool(past_actions)
        if hasattr(pipe, "enable_frame_cache") and getattr(pipe, "frame_cache", None) is None:
            pipe.enable_frame_cache(max_frames=16)
        self.seed = int(seed)
        self.pipe_kwargs = pipe_kwargs
        self.calls = 0  # call k is seeded with seed + k; the evaluate runner sets it from the batch index

    def __call__(self, examples, instructions, num_trajectories: int = 1):
        import torch

        device = getattr(self.pipe, "device", None)
        gen_device = device if isinstance(device, torch.device) and device.type == "cuda" else "cpu"
        generator = torch.Generator(gen_device).manual_seed(self.seed + self.calls)
        self.calls += 1
        images = [list(ex["history_images"]) for ex in examples]
        out = self.pipe(images=images, instruction=list(instructions), num_trajectories=num_trajectories,
                        past_actions=pipeline_past_actions(self.pipe, examples) if self.past_actions else None,
                        generator=generator,
                        **self.pipe_kwargs)
        traj = getattr(out, "trajectories", None)
        if traj is None and isinstance(out, (tuple, list)):
            traj = out[0]
        if traj is None:
            raise ValueError("pipe: expected an output with `trajectories` (B, N, 8, 3)")
        if hasattr(traj, "detach"):
            traj = traj.detach().float().cpu().numpy()
        traj = np.asarray(traj, dtype=np.float64)
        if traj.ndim == 3:  # (B, 8, 3) from a pipeline that drops N = 1
            traj = traj[:, None]
        selected = getattr(out, "selected_index", None)
        if selected is None:
            return traj
        if hasattr(selected, "detach"):
            selected = selected.detach().cpu().numpy()
        return traj, np.asarray(selected, dtype=np.int64).reshape(-1)
