"""Motion profiles for the expert: polynomial speed / stop / lateral profiles and a jerk-limited IDM rollout.

Every profile is sampled on ``T_FUT`` = 0, 0.1, ..., 5.0 s (51 samples, index 0 = t0) and returns
(s, v, a): arclength travelled since t0 (m), speed (m/s), longitudinal acceleration (m/s^2). Polynomial
families follow Werling et al. (2010): quartic "velocity keeping" and quintic "stopping" in time, held
constant after their duration ``T``.
"""

from __future__ import annotations

import numpy as np

DT = 0.1
T_FUT = np.round(np.arange(51) * DT, 10)

# Expert comfort envelope (tighter than NAVSIM's comfort limits, navsim.md section 5).
A_MIN, A_MAX = -3.0, 2.0  # m/s^2
JERK_MAX = 3.0  # m/s^3


def _poly_eval(coef, t):
    """coef (c0..cn) of s(t) -> s, v, a at t."""
    c = np.asarray(coef)
    p = np.polynomial.polynomial
    return p.polyval(t, c), p.polyval(t, p.polyder(c)), p.polyval(t, p.polyder(c, 2))


def quartic_speed(v0: float, a0: float, v1: float, T: float):
    """Reach speed ``v1`` with zero acceleration at time ``T``, then cruise. Returns (s, v, a), each (51,)."""
    A = np.array([[3 * T ** 2, 4 * T ** 3], [6 * T, 12 * T ** 2]])
    c3, c4 = np.linalg.solve(A, [v1 - v0 - a0 * T, -a0])
    coef = [0.0, v0, a0 / 2, c3, c4]
    t = np.minimum(T_FUT, T)
    s, v, a = _poly_eval(coef, t)
    extra = np.maximum(T_FUT - T, 0.0)
    return s + v1 * extra, np.where(T_FUT > T, v1, v), np.where(T_FUT > T, 0.0, a)


def quintic_stop(v0: float, a0: float, distance: float, T: float):
    """Stop after ``distance`` metres at time ``T`` (v = a = 0 there), then stand still."""
    A = np.array([[T ** 3, T ** 4, T ** 5], [3 * T ** 2, 4 * T ** 3, 5 * T ** 4], [6 * T, 12 * T ** 2, 20 * T ** 3]])
    b = [distance - v0 * T - a0 * T ** 2 / 2, -v0 - a0 * T, -a0]
    c3, c4, c5 = np.linalg.solve(A, b)
    t = np.minimum(T_FUT, T)
    s, v, a = _poly_eval([0.0, v0, a0 / 2, c3, c4, c5], t)
    return s, np.where(T_FUT > T, 0.0, v), np.where(T_FUT > T, 0.0, a)


def standstill():
    z = np.zeros_like(T_FUT)
    return z, z.copy(), z.copy()


def quintic_lateral(d0: float, d1: float, T: float):
    """Lateral offset from ``d0`` (at rest laterally) to ``d1`` over ``T`` s: (d, d_dot), each (51,)."""
    u = np.clip(T_FUT / T, 0.0, 1.0)
    shape = 10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5
    rate = (30 * u ** 2 - 60 * u ** 3 + 30 * u ** 4) / T
    return d0 + (d1 - d0) * shape, (d1 - d0) * np.where(T_FUT < T, rate, 0.0)


def comfortable(s, v, a) -> bool:
    """Speed never negative, acceleration and jerk inside the expert envelope."""
    if v.min() < -0.05 or np.diff(s).min() < -1e-3:
        return False
    if a.min() < A_MIN - 1e-6 or a.max() > A_MAX + 1e-6:
        return False
    return bool(np.abs(np.diff(a) / DT).max() <= JERK_MAX + 1e-6)


def idm_rollout(v0: float, a0: float, v_des, obstacles, a_max: float = 1.5, headway: float = 1.5,
                gap0: float = 3.5, b_comf: float = 2.0, jerk: float = JERK_MAX):
    """Jerk-limited IDM for the ego along a route.

    Args:
        v0, a0: ego speed and acceleration at t0.
        v_des: callable ``s -> desired speed`` (road limit with curvature look-ahead).
        obstacles: callable ``(k, s, v) -> (gap, v_obstacle)`` with s the distance travelled since t0 and v
            the ego speed at step k: the free distance ahead of the front bumper and the obstacle's speed
            (``inf`` gap when nothing is ahead).
    Returns:
        (s, v, a) over T_FUT.
    """
    n = len(T_FUT)
    s, v, a = [0.0] * n, [float(v0)] * n, [float(a0)] * n
    root = 2 * np.sqrt(a_max * b_comf)
    for k in range(n - 1):
        sk, vk, ak = s[k], v[k], a[k]
        gap, v_obs = obstacles(k, sk, vk)
        vd = max(v_des(sk), 0.1)
        free = 1.0 - (vk / vd) ** 4
        inter = 0.0
        if gap != np.inf:
            s_star = gap0 + max(0.0, vk * headway + vk * (vk - v_obs) / root)
            inter = (s_star / max(gap, 0.05)) ** 2
        # Track the desired speed one second ahead as well: IDM's free-road term alone overshoots a speed
        # drop (a curve) by the time the jerk-limited acceleration has built up.
        v_ahead = max(v_des(sk + vk), 0.1)
        cmd = min(max(min(a_max * (free - inter), 1.5 * (v_ahead - vk)), A_MIN), A_MAX)
        acc = ak + min(max(cmd - ak, -jerk * DT), jerk * DT)
        if vk <= 1e-3 and acc < 0:
            acc = 0.0
        v_new = max(vk + acc * DT, 0.0)
        if v_new == 0.0:
            acc = max(acc, -vk / DT)
        s[k + 1] = sk + 0.5 * (vk + v_new) * DT
        v[k + 1], a[k + 1] = v_new, acc
    s, v, a = np.array(s), np.array(v), np.array(a)
    return s, v, a
