"""Comfort metrics: C (v1), HC (v2, with the human history prepended) and EC (v2, two-frame consistency).

Signals are taken from simulated states (P, T, 11) and smoothed / differentiated with Savitzky-Golay
filters with exactly the devkit's windows, which differ between the versions (and are partly not what
their docstrings say, e.g. yaw rates always use a window of 5):

| signal | v1 (C) | v2 (HC, EC) |
|---|---|---|
| longitudinal acceleration | rear-axle ax, window T, order 2 | centre ax = ax + l (w^2 + dw/dt), window 8 |
| lateral acceleration | ay (0 in the bicycle model), window T | centre ay (= ay), window 8 |
| jerk magnitude | d/dt of |a| (window 8), derivative window T | derivative window 15 |
| longitudinal jerk | d/dt of ax (window 8), window T | centre ax, derivative window 15 |
| yaw rate / yaw acceleration | window 5, order 2 / order 3 | same (EC's yaw acceleration: order 2) |

Bounds (strict): ax in (-4.05, 2.40), |ay| < 4.89, |jerk| < 8.37, |lon jerk| < 4.13, |yaw rate| < 0.95,
|yaw acc| < 1.93. Every value is rounded to 8 decimals before the test, as in the devkit.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter

from ..sim.geometry import EgoParameters, EgoState
from ..utils.poses import wrap_angle
from .tracking import (
    AX,
    AY,
    HEADING,
    STATE_SIZE,
    STEER,
    VX,
    VY,
    YAW_ACC,
    YAW_RATE,
    X,
    Y,
)

MIN_LON_ACCEL, MAX_LON_ACCEL = -4.05, 2.40
MAX_ABS_LAT_ACCEL = 4.89
MAX_ABS_JERK = 8.37
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_RATE = 0.95
MAX_ABS_YAW_ACCEL = 1.93
# Extended comfort: RMS of the frame-to-frame difference of each signal.
EC_THRESHOLDS = {"acceleration": 0.7, "jerk": 0.5, "yaw_rate": 0.1, "yaw_accel": 0.1}


@lru_cache(maxsize=64)
def _savgol_matrix(n: int, window: int, order: int, deriv: int, delta: float) -> np.ndarray:
    """The (n, n) linear map of scipy's ``savgol_filter`` (mode "interp") on length-n signals.

    The filter is linear: row i of the filtered identity is the response to an impulse at i, so
    ``x @ matrix`` filters every signal of a batch at once (the same numbers as calling scipy per signal).
    """
    eye = np.eye(n)
    return savgol_filter(eye, window_length=min(window, n), polyorder=order, deriv=deriv, delta=delta, axis=-1)


def _smooth(x, window, order=2):
    return np.round(x @ _savgol_matrix(x.shape[-1], window, order, 0, 1.0), 8)


def _derive(x, dt, window, order=2, deriv=1):
    return np.round(x @ _savgol_matrix(x.shape[-1], window, order, deriv, float(dt)), 8)


def _unwrap(heading):
    return np.unwrap(heading, axis=-1)


def _within(x, low, high):
    return ((x > low) & (x < high)).all(-1)


def _center_lon_accel(states, params: EgoParameters):
    # nuPlan's rigid-body shift to the box centre along x (its formula, sign conventions included).
    offset = (params.front_length + params.rear_length) / 2.0 - params.rear_length
    return states[..., AX] + offset * (states[..., YAW_RATE] ** 2 + states[..., YAW_ACC])


def comfort_v1(states: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """C (v1): (P, T, 11) simulated states -> (P, 6) bool, columns ``COMFORT_COLUMNS``."""
    n = states.shape[1]
    ax, ay = states[..., AX], states[..., AY]
    heading = _unwrap(states[..., HEADING])
    return np.stack([
        _within(_smooth(ax, n), MIN_LON_ACCEL, MAX_LON_ACCEL),
        _within(_smooth(ay, n), -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
        _within(_derive(_smooth(np.hypot(ax, ay), 8), dt, n), -MAX_ABS_JERK, MAX_ABS_JERK),
        _within(_derive(_smooth(ax, 8), dt, n), -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
        _within(_derive(heading, dt, 5, order=3, deriv=2), -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
        _within(_derive(heading, dt, 5), -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
    ], axis=-1)


def comfort_v2(states: np.ndarray, dt: float = 0.1, params: EgoParameters = EgoParameters()) -> np.ndarray:
    """The v2 comfort test (used by HC): (P, T, 11) -> (P, 6) bool, columns ``COMFORT_COLUMNS``."""
    lon = _center_lon_accel(states, params)
    ay = states[..., AY]
    heading = _unwrap(states[..., HEADING])
    return np.stack([
        _within(_smooth(lon, 8), MIN_LON_ACCEL, MAX_LON_ACCEL),
        _within(_smooth(ay, 8), -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
        _within(_derive(_smooth(np.hypot(states[..., AX], ay), 8), dt, 15), -MAX_ABS_JERK, MAX_ABS_JERK),
        _within(_derive(_smooth(lon, 8), dt, 15), -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
        _within(_derive(heading, dt, 5, order=3, deriv=2), -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
        _within(_derive(heading, dt, 5), -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
    ], axis=-1)


COMFORT_COLUMNS = ("lon_accel", "lat_accel", "jerk", "lon_jerk", "yaw_accel", "yaw_rate")


def history_states(ego: EgoState, dt: float = 0.1, interval: float = 0.5, from_states: bool = True) -> np.ndarray:
    """Human history states for HC: (K, 11) at t = -1.5, -1.4, ..., -0.2 s in the ego frame at t0.

    The devkit samples the logged past trajectory from its start to its end at 0.1 s, end excluded, and
    drops the last sample (so t = -0.1 s is missing; it then treats the padded sequence as uniform).

    With ``ego.history_states`` (and ``from_states``) those logged states are interpolated as nuPlan's
    ``InterpolatedTrajectory`` does: x, y, vx, vy, ax, ay and the steering angle linearly, the heading on
    the unwrapped angle; the yaw rate, yaw acceleration and steering rate come out 0 because nuPlan rebuilds
    interpolated ego states without them. Otherwise (sim scenes carry only the 2 Hz poses) the dynamic
    fields are estimated from the poses: speed from the displacements along the heading, acceleration and
    yaw rate / yaw acceleration by finite differences (t0 takes the known velocity and acceleration).
    """
    if from_states and getattr(ego, "history_states", None) is not None:
        return _history_from_states(np.asarray(ego.history_states, dtype=np.float64), dt, interval)
    poses = np.asarray(ego.history_poses, dtype=np.float64).reshape(-1, 3)
    k = len(poses)
    knot_t = (np.arange(k) - (k - 1)) * interval  # ..., -0.5, 0.0
    heading = np.unwrap(poses[:, 2])
    seg = np.diff(poses[:, :2], axis=0)
    seg_speed = (np.cos(heading[:-1]) * seg[:, 0] + np.sin(heading[:-1]) * seg[:, 1]) / interval
    speed = np.empty(k)
    speed[0] = seg_speed[0] if k > 1 else ego.velocity[0]
    speed[1:-1] = 0.5 * (seg_speed[:-1] + seg_speed[1:])
    speed[-1] = ego.velocity[0]
    accel = np.gradient(speed, interval) if k > 1 else np.zeros(k)
    accel[-1] = ego.acceleration[0]
    yaw_rate = np.gradient(heading, interval) if k > 1 else np.zeros(k)
    yaw_acc = np.gradient(yaw_rate, interval) if k > 1 else np.zeros(k)
    n = int(round((knot_t[-1] - knot_t[0]) / dt))  # samples from the start, end excluded
    query = knot_t[0] + np.arange(n) * dt
    query = query[:-1]  # the devkit drops the last sample
    out = np.zeros((len(query), STATE_SIZE))
    out[:, X] = np.interp(query, knot_t, poses[:, 0])
    out[:, Y] = np.interp(query, knot_t, poses[:, 1])
    out[:, HEADING] = np.interp(query, knot_t, heading)
    out[:, VX] = np.interp(query, knot_t, speed)
    out[:, AX] = np.interp(query, knot_t, accel)
    out[:, YAW_RATE] = np.interp(query, knot_t, yaw_rate)
    out[:, YAW_ACC] = np.interp(query, knot_t, yaw_acc)
    return out


def _history_from_states(states: np.ndarray, dt: float, interval: float) -> np.ndarray:
    if states.ndim != 2 or states.shape[1] != STATE_SIZE or len(states) < 2 or not np.isfinite(states).all():
        raise ValueError(f"history_states: expected finite (K >= 2, {STATE_SIZE}) states, got shape {states.shape}")
    k = len(states)
    knot_us = (np.arange(k) - (k - 1)) * round(interval * 1e6)  # integer microseconds, as the devkit
    step_us = round(dt * 1e6)
    query_us = np.arange(knot_us[0], knot_us[-1], step_us)[:-1]  # end excluded, then the last one dropped
    out = np.zeros((len(query_us), STATE_SIZE))
    for c in (X, Y, VX, VY, AX, AY, STEER):
        out[:, c] = np.interp(query_us, knot_us, states[:, c])
    out[:, HEADING] = wrap_angle(np.interp(query_us, knot_us, np.unwrap(states[:, HEADING])))
    return out


def history_comfort(states: np.ndarray, history: np.ndarray | None, dt: float = 0.1,
                    params: EgoParameters = EgoParameters()) -> np.ndarray:
    """HC (v2): the v2 comfort test on [history (K, 11); simulated states (T, 11)] per plan -> (P,) float."""
    if history is None or len(history) == 0:
        padded = states
    else:
        padded = np.concatenate([np.broadcast_to(history, (states.shape[0],) + history.shape), states], axis=1)
    return comfort_v2(padded, dt, params).all(-1).astype(np.float64)


def _ec_features(states, dt):
    acc = _smooth(np.hypot(states[..., AX], states[..., AY]), 8)
    heading = _unwrap(states[..., HEADING])
    return {
        "acceleration": acc,
        "jerk": _derive(acc, dt, 15),
        "yaw_rate": _derive(heading, dt, 5),
        "yaw_accel": _derive(heading, dt, 5, deriv=2),
    }


def extended_comfort(states: np.ndarray, previous_states: np.ndarray, dt: float = 0.1,
                     frame_interval: float = 0.5) -> np.ndarray:
    """EC (v2): consistency of this frame's simulated plan with the previous frame's.

    Args:
        states: (P, T, 11) this frame's simulated states.
        previous_states: (T, 11) or (P, T, 11) the previous frame's (``frame_interval`` s earlier), in any
            common frame (only accelerations and heading changes are compared).
    Returns:
        (P,) 1.0 where the RMS differences over the overlap stay within ``EC_THRESHOLDS``.
    """
    prev = np.broadcast_to(np.asarray(previous_states, dtype=np.float64), states.shape)
    shift = int(round(frame_interval / dt))
    now_f, prev_f = _ec_features(states[:, :-shift], dt), _ec_features(prev[:, shift:], dt)
    ok = np.ones(states.shape[0], dtype=bool)
    for name, limit in EC_THRESHOLDS.items():
        ok &= np.sqrt(np.mean((now_f[name] - prev_f[name]) ** 2, axis=-1)) <= limit
    return ok.astype(np.float64)
