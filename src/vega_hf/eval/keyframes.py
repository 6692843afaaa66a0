"""From 2 Hz keyframe annotations to the scorer's 10 Hz tracks, as the NAVSIM metric cache builds them.

NAVSIM scenes annotate objects at 2 Hz; the devkit's metric-cache processor (``_interpolate_gt_observation``,
v1.1 and main alike) turns them into a 10 Hz observation. :func:`tracks_from_keyframes` reproduces it:

- per track, a state (t, x, y, heading, vx, vy) at every keyframe where it appears (vx = vy = 0 for static
  categories), interpolated linearly in time with the heading unwrapped (navsim's ``StateInterpolator``);
- a track is present only between its first and last keyframe, inclusive (compared in the devkit's float
  times, step k at ``k * 0.1`` and keyframe j at ``j * 0.5``; these agree at every keyframe up to 5 s);
- a track seen in ONE keyframe only is present, with that box, at EVERY step (before and after it);
- category and size come from the track's first occurrence (later sizes are ignored);
- only keyframes within ``horizon_s`` are read: v1.1 caches 5 s (11 keyframes, 51 steps, the TTC look-ahead
  needs them), navsim main 4 s (9 keyframes, 41 steps). The two observations can differ (a track first
  seen at 4.5 s is a one-keyframe track in v1.1 and absent in v2), so score v1.1 with
  ``tracks_from_keyframes(kf, 5.0)`` as ``SceneGeometry.objects`` and v2 with ``tracks_from_keyframes(kf, 4.0)``
  as ``SceneGeometry.objects_v2``.

:func:`traffic_light_from_keyframes` does the same for light states: each 2 Hz status holds for the five
0.1 s steps from its keyframe (the devkit repeats it five times and trims the list to 41).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..sim.geometry import (
    OBJECT_CATEGORIES,
    STATIC_CATEGORIES,
    ObjectTrack,
    TrafficLight,
)

KEYFRAME_INTERVAL = 0.5  # s
STEP = 0.1  # s


@dataclass(frozen=True)
class KeyframeObject:
    """One annotated box at one keyframe, in the ego frame at t0 (box centre, metres, rad, m/s)."""

    track_id: str
    category: str  # one of OBJECT_CATEGORIES
    x: float
    y: float
    heading: float
    length: float
    width: float
    height: float = 1.5
    vx: float = 0.0
    vy: float = 0.0


def _check(keyframes) -> list[list[KeyframeObject]]:
    if not isinstance(keyframes, (list, tuple)) or not keyframes:
        raise ValueError("keyframes: expected a non-empty list (one list of KeyframeObject per 0.5 s keyframe)")
    out = []
    for j, frame in enumerate(keyframes):
        seen = set()
        for obj in frame:
            if not isinstance(obj, KeyframeObject):
                raise ValueError(f"keyframes[{j}]: expected KeyframeObject items, got {type(obj).__name__}")
            if obj.category not in OBJECT_CATEGORIES:
                raise ValueError(f"keyframes[{j}]: category {obj.category!r} not in {OBJECT_CATEGORIES}")
            if obj.track_id in seen:
                raise ValueError(f"keyframes[{j}]: track {obj.track_id!r} appears twice")
            seen.add(obj.track_id)
        out.append(list(frame))
    return out


def tracks_from_keyframes(keyframes, horizon_s: float = 5.0) -> list[ObjectTrack]:
    """The devkit's 2 Hz -> 10 Hz object interpolation (see the module docstring).

    Args:
        keyframes: list over keyframes j = 0, 1, ... (t = 0.5 j s, j = 0 is t0) of lists of
            :class:`KeyframeObject`; keyframes past ``horizon_s`` are ignored.
        horizon_s: 5.0 (navsim v1.1's metric cache) or 4.0 (navsim main).
    Returns:
        ``ObjectTrack`` list in order of first appearance, each with (S, 3) poses and (S, 2) velocities
        at 0.1 s, S = horizon_s / 0.1 + 1, NaN rows where the track is absent.
    """
    frames = _check(keyframes)
    n_key = int(horizon_s / KEYFRAME_INTERVAL) + 1
    frames = frames[:n_key]
    key_t = np.arange(0, n_key, 1, dtype=float) * KEYFRAME_INTERVAL  # the devkit's float times
    step_t = np.arange(0, int(horizon_s / STEP) + 1, 1, dtype=float) * STEP
    states: dict[str, list] = {}
    first: dict[str, KeyframeObject] = {}
    for j, frame in enumerate(frames):
        for obj in frame:
            moving = obj.category not in STATIC_CATEGORIES
            row = (key_t[j], obj.x, obj.y, obj.heading, obj.vx if moving else 0.0, obj.vy if moving else 0.0)
            states.setdefault(obj.track_id, []).append(row)
            first.setdefault(obj.track_id, obj)
    tracks = []
    for track_id, rows in states.items():
        arr = np.asarray(rows, dtype=np.float64)
        poses = np.full((len(step_t), 3), np.nan)
        vel = np.full((len(step_t), 2), np.nan)
        if len(arr) == 1:  # one keyframe: the initial detection at every step
            poses[:] = arr[0, 1:4]
            vel[:] = arr[0, 4:6]
        else:
            t, values = arr[:, 0], arr[:, 1:].copy()
            values[:, 2] = np.unwrap(values[:, 2])
            present = (step_t >= t[0]) & (step_t <= t[-1])
            q = step_t[present]
            idx = np.clip(np.searchsorted(t, q), 1, len(t) - 1) - 1  # scipy interp1d's segment choice
            slope = (values[idx + 1] - values[idx]) / (t[idx + 1] - t[idx])[:, None]  # scipy interp1d
            inter = slope * (q - t[idx])[:, None] + values[idx]
            inter[:, 2] = (inter[:, 2] + np.pi) % (2 * np.pi) - np.pi
            poses[present], vel[present] = inter[:, :3], inter[:, 3:]
        obj = first[track_id]
        tracks.append(ObjectTrack(track_id, obj.category, (obj.length, obj.width, obj.height), poses, vel))
    return tracks


def traffic_light_from_keyframes(lane_id: str, is_red, num_steps: int = 41) -> TrafficLight:
    """A ``TrafficLight`` at 0.1 s from 2 Hz states: step k takes keyframe k // 5 (the devkit's repetition).

    Args:
        is_red: (J,) bool per keyframe (t = 0.5 j s), J >= (num_steps - 1) // 5 + 1 (9 for 41 steps).
    """
    red = np.asarray(is_red, dtype=bool).reshape(-1)
    need = (num_steps - 1) // 5 + 1
    if len(red) < need:
        raise ValueError(f"is_red: expected at least {need} keyframe states for {num_steps} steps, got {len(red)}")
    return TrafficLight(str(lane_id), red[np.arange(num_steps) // 5])
