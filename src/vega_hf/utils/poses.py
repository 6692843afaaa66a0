"""SE(2) pose conventions shared by the sim, the NAVSIM reader, the model's action space and the scorer.

Conventions (NAVSIM, architecture.md section 6):
- A pose is (x, y, heading): metres and radians, x forward, y left, heading counter-clockwise, wrapped to
  [-pi, pi).
- "Ego frame" = the frame of the current ego pose at t0 (rear axle), so the current pose is (0, 0, 0).
- An action step is the delta (dx, dy, dtheta) from pose k-1 to pose k, expressed in the frame of pose k-1.
  A plan of 8 steps integrates from the origin: the first delta is relative to (0, 0, 0).

Every function accepts numpy arrays or torch tensors of shape (..., N, 3) and returns the same kind.
Use float64 for global coordinates (NAVSIM's are ~1e5 m; float32 loses centimetres there).
"""

from __future__ import annotations

import math
import sys

import numpy as np

# torch is never imported here: a tensor argument means torch is already loaded, so the module is found in
# sys.modules. The sim, the rule-based annotator and their worker processes use only numpy and so start
# without paying torch's import (about 1.5 s of CPU each).


def _is_torch(x) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _lib(x):
    return sys.modules["torch"] if _is_torch(x) else np


def wrap_angle(angle):
    """Wrap angles (any shape, radians) to [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _stack(xp, parts):
    return xp.stack(parts, -1) if xp is not np else np.stack(parts, axis=-1)


def global_to_local(poses, origin):
    """Express poses in the frame of ``origin``.

    Args:
        poses: (..., N, 3) global (x, y, heading).
        origin: (..., 3) global pose of the new frame's origin.
    Returns:
        (..., N, 3) poses relative to ``origin``, heading wrapped.
    """
    xp = _lib(poses)
    origin = origin[..., None, :]
    dx = poses[..., 0] - origin[..., 0]
    dy = poses[..., 1] - origin[..., 1]
    c, s = xp.cos(origin[..., 2]), xp.sin(origin[..., 2])
    return _stack(xp, [c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[..., 2] - origin[..., 2])])


def local_to_global(poses, origin):
    """Inverse of :func:`global_to_local`: (..., N, 3) local poses -> (..., N, 3) global poses."""
    xp = _lib(poses)
    origin = origin[..., None, :]
    c, s = xp.cos(origin[..., 2]), xp.sin(origin[..., 2])
    x = origin[..., 0] + c * poses[..., 0] - s * poses[..., 1]
    y = origin[..., 1] + s * poses[..., 0] + c * poses[..., 1]
    return _stack(xp, [x, y, wrap_angle(poses[..., 2] + origin[..., 2])])


def poses_to_deltas(poses, start=None):
    """Per-step deltas of a pose sequence, each in the frame of the previous pose.

    Args:
        poses: (..., N, 3) poses in one frame (e.g. the 8 future poses in the ego frame).
        start: (..., 3) pose before ``poses[..., 0, :]``; defaults to the origin (0, 0, 0).
    Returns:
        (..., N, 3) deltas (dx, dy, dtheta); ``deltas_to_poses(deltas, start)`` recovers ``poses``.
    """
    xp = _lib(poses)
    if start is None:
        start = xp.zeros_like(poses[..., 0, :])
    prev = xp.cat([start[..., None, :], poses[..., :-1, :]], -2) if xp is not np else np.concatenate(
        [start[..., None, :], poses[..., :-1, :]], axis=-2)
    dx = poses[..., 0] - prev[..., 0]
    dy = poses[..., 1] - prev[..., 1]
    c, s = xp.cos(prev[..., 2]), xp.sin(prev[..., 2])
    return _stack(xp, [c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[..., 2] - prev[..., 2])])


def deltas_to_poses(deltas, start=None):
    """Integrate per-step deltas into poses (heading first, then rotate the delta by the heading so far).

    Args:
        deltas: (..., N, 3) steps, each in the frame of the previous pose.
        start: (..., 3) initial pose; defaults to the origin.
    Returns:
        (..., N, 3) poses in the frame of ``start``'s parent (the ego frame when ``start`` is None).
    """
    xp = _lib(deltas)
    if start is None:
        start = xp.zeros_like(deltas[..., 0, :])
    # Heading of the pose *before* each step: start heading + cumulative dtheta of the earlier steps.
    cum = xp.cumsum(deltas[..., 2], -1) if xp is not np else np.cumsum(deltas[..., 2], axis=-1)
    theta_prev = start[..., 2:3] + cum - deltas[..., 2]
    c, s = xp.cos(theta_prev), xp.sin(theta_prev)
    gx = c * deltas[..., 0] - s * deltas[..., 1]
    gy = s * deltas[..., 0] + c * deltas[..., 1]
    x = start[..., 0:1] + (xp.cumsum(gx, -1) if xp is not np else np.cumsum(gx, axis=-1))
    y = start[..., 1:2] + (xp.cumsum(gy, -1) if xp is not np else np.cumsum(gy, axis=-1))
    return _stack(xp, [x, y, wrap_angle(start[..., 2:3] + cum)])


def past_actions_from_poses(past_poses) -> np.ndarray:
    """The ``past_actions`` a ``VegaPipeline`` call takes, from the ego's past poses.

    Args:
        past_poses: (K, 3) or (B, K, 3) poses (x m, y m, heading rad) of the K history frames, oldest first
            (t = -1.5, -1.0, -0.5, 0 s for K = 4), all in one frame: the current ego frame (the last pose is
            then (0, 0, 0)) or a global one (UTM, the log's frame); the deltas do not depend on which.
    Returns:
        (K-1, 3) or (B, K-1, 3) float64 raw deltas (dx m, dy m, dtheta rad) from pose k to k+1, each in the
        frame of pose k: pass them as ``pipe(images, instruction, past_actions=...)``.

    Example: an ego driving straight at 10 m/s, 0.5 s between frames::

        >>> past_actions_from_poses([[-15, 0, 0], [-10, 0, 0], [-5, 0, 0], [0, 0, 0]])
        array([[5., 0., 0.],
               [5., 0., 0.],
               [5., 0., 0.]])
    """
    try:
        poses = np.asarray(past_poses.detach().cpu() if _is_torch(past_poses) else past_poses, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"past_poses: expected (K, 3) or (B, K, 3) numbers (x, y, heading), got {err}") from None
    if poses.ndim not in (2, 3) or poses.shape[-1] != 3 or poses.shape[-2] < 2:
        raise ValueError(f"past_poses: expected shape (K, 3) or (B, K, 3) with K >= 2 (x, y, heading per frame, "
                         f"oldest first), got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError("past_poses: expected finite values")
    return poses_to_deltas(poses[..., 1:, :], start=poses[..., 0, :])


def normalise_actions(deltas, mean, std):
    """(..., 3) raw deltas -> normalised ``(delta - mean) / std`` per channel."""
    xp = _lib(deltas)
    mean = xp.as_tensor(mean, dtype=deltas.dtype, device=deltas.device) if xp is not np else np.asarray(mean)
    std = xp.as_tensor(std, dtype=deltas.dtype, device=deltas.device) if xp is not np else np.asarray(std)
    return (deltas - mean) / std


def denormalise_actions(actions, mean, std):
    """(..., 3) normalised actions -> raw deltas ``action * std + mean``."""
    xp = _lib(actions)
    mean = xp.as_tensor(mean, dtype=actions.dtype, device=actions.device) if xp is not np else np.asarray(mean)
    std = xp.as_tensor(std, dtype=actions.dtype, device=actions.device) if xp is not np else np.asarray(std)
    return actions * std + mean
