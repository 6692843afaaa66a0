"""From a plan to simulated ego states: interpolation, the LQR tracker and the kinematic bicycle (NAVSIM §5).

This is what NAVSIM's ``PDMSimulator`` does before any metric is computed, re-implemented in numpy and
vectorised over P plans:

1. ``interpolate_plan``: the 8 poses (t = 0.5 ... 4.0 s, ego frame) plus the initial pose (0, 0, 0) at t = 0
   are linearly interpolated to 41 states at 10 Hz (x, y linear; heading linear on the unwrapped angle, as
   nuPlan's ``InterpolatedTrajectory``); times past the last pose hold it.
2. ``simulate``: 40 steps of (LQR tracker -> command) and (kinematic bicycle -> next state), both with the
   devkit's settings (``LQRConfig``, ``BicycleConfig``).

State layout (the devkit's ``StateIndex``; rear-axle referenced, ego frame at t0):
    0 x, 1 y, 2 heading, 3 vx, 4 vy, 5 ax, 6 ay, 7 steering angle, 8 steering rate,
    9 angular velocity, 10 angular acceleration.

Deviation from the devkit, numerically negligible: the regularised least-squares fits of the velocity and
curvature profiles solve the (symmetric positive-definite) normal equations with ``np.linalg.solve``
instead of forming ``pinv``; both give the same unique minimiser.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..utils.poses import wrap_angle
from ..sim.geometry import EgoParameters, EgoState

X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE, YAW_RATE, YAW_ACC = range(11)
STATE_SIZE = 11


@dataclass(frozen=True)
class LQRConfig:
    """The devkit's ``BatchLQRTracker`` defaults (navsim.md §5)."""

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering angle
    r_lateral: float = 1.0
    tracking_horizon: int = 10  # steps
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_proportional_gain: float = 0.5
    stopping_velocity: float = 0.2  # m/s


@dataclass(frozen=True)
class BicycleConfig:
    """The devkit's ``BatchKinematicBicycleModel`` defaults."""

    max_steering_angle: float = np.pi / 3
    accel_time_constant: float = 0.2  # s
    steering_angle_time_constant: float = 0.05  # s


def _check_plans(plans) -> np.ndarray:
    plans = np.asarray(plans, dtype=np.float64)
    if plans.ndim == 2:
        plans = plans[None]
    if plans.ndim != 3 or plans.shape[-1] != 3 or plans.shape[1] < 1:
        raise ValueError(f"plans: expected (P, T, 3) or (T, 3) poses (x, y, heading), got shape {plans.shape}")
    if not np.isfinite(plans).all():
        raise ValueError("plans: expected finite poses, got NaN or inf")
    return plans


def interpolate_plan(plans, interval: float = 0.5, dt: float = 0.1, num_steps: int = 41) -> np.ndarray:
    """Interpolate plans (without t0) to ``num_steps`` poses at ``dt``, the initial pose (0, 0, 0) first.

    Args:
        plans: (P, T, 3) or (T, 3) poses at t = interval, 2 * interval, ... in the ego frame at t0.
    Returns:
        (P, num_steps, 3) poses at t = 0, dt, ..., (num_steps - 1) * dt; headings wrapped to [-pi, pi).
    """
    plans = _check_plans(plans)
    p, t = plans.shape[:2]
    knots = np.concatenate([np.zeros((p, 1, 3)), plans], axis=1)  # (P, T + 1, 3)
    knot_t = np.arange(t + 1) * interval
    heading = np.unwrap(knots[..., 2], axis=-1)
    query = np.minimum(np.arange(num_steps) * dt, knot_t[-1])
    idx = np.clip(np.searchsorted(knot_t, query, side="right") - 1, 0, t - 1)
    w = (query - knot_t[idx]) / interval  # (num_steps,)
    out = np.empty((p, num_steps, 3))
    for c, values in enumerate((knots[..., 0], knots[..., 1], heading)):
        out[..., c] = values[:, idx] * (1.0 - w) + values[:, idx + 1] * w
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def initial_state(ego: EgoState, ego_parameters: EgoParameters = EgoParameters()) -> np.ndarray:
    """(11,) state array at t0 from an ``EgoState`` (pose (0, 0, 0) in its own frame).

    The scene carries no yaw rate (the devkit takes it from the logged ego state), so it starts at the
    bicycle model's own value vx * tan(steering) / wheelbase: a car already turning at t0 then shows no
    artificial yaw-acceleration spike in the first step. The yaw acceleration starts at 0.
    """
    s = np.zeros(STATE_SIZE)
    s[VX], s[VY] = ego.velocity
    s[AX], s[AY] = ego.acceleration
    s[STEER] = ego.steering_angle
    s[YAW_RATE] = s[VX] * np.tan(s[STEER]) / ego_parameters.wheelbase
    return s


def fit_velocity_curvature_profiles(poses, dt: float, config: LQRConfig = LQRConfig()):
    """Least-squares velocity and curvature profiles of pose sequences (the tracker's reference).

    Model: displacement k = (v0 + dt * sum_{j<k} a_j) * dt * (cos h_k, sin h_k) with a jerk penalty on
    a_{j+1} - a_j; heading change k = v_k * dt * (kappa0 + dt * sum_{j<k} kr_j) with a curvature-rate
    penalty (and a tiny one on kappa0 so a standing start stays well posed).

    Args:
        poses: (P, N, 3) poses at ``dt``.
    Returns:
        velocity (P, N-1), acceleration (P, N-2), curvature (P, N-1), curvature rate (P, N-2).
    """
    poses = np.asarray(poses, dtype=np.float64)
    p, n = poses.shape[:2]
    m = n - 1  # displacements
    diff = np.diff(poses, axis=1)
    dxy = diff[..., :2]
    dheading = wrap_angle(diff[..., 2])
    # Velocity fit: unknowns (v0, a_0 .. a_{m-2}); rows 2k, 2k+1 are the x/y displacement of step k. Each
    # pair of rows is (cos h_k, sin h_k) x coef[k], and cos^2 + sin^2 = 1, so the normal matrix is the same
    # for every plan and only the right-hand side (displacements projected on the heading) differs.
    lower = np.tri(m, m, dtype=np.float64)  # [k, j] = 1 for j <= k
    coef = np.concatenate([np.full((m, 1), dt), np.full((m, m - 1), dt * dt)], axis=1) * lower
    along = np.cos(poses[:, :-1, 2]) * dxy[..., 0] + np.sin(poses[:, :-1, 2]) * dxy[..., 1]  # (P, m)
    band = np.zeros((m - 2, m))
    band[np.arange(m - 2), np.arange(1, m - 1)] = -1.0
    band[np.arange(m - 2), np.arange(2, m)] = 1.0
    normal = coef.T @ coef + config.jerk_penalty * band.T @ band
    sol = np.linalg.solve(normal, (along @ coef).T).T
    accel = sol[:, 1:]
    velocity = sol[:, :1] + np.concatenate([np.zeros((p, 1)), np.cumsum(accel * dt, axis=1)], axis=1)
    # Curvature fit: unknowns (kappa0, kr_0 .. kr_{m-2}); row k scales with v_k.
    c = np.broadcast_to(lower, (p, m, m)).copy()
    c[:, :, 0] = velocity * dt
    c[:, 1:, 1:] *= (velocity[:, 1:] * dt * dt)[:, :, None]
    reg = config.curvature_rate_penalty * np.eye(m)
    reg[0, 0] = config.initial_curvature_penalty
    ct = c.transpose(0, 2, 1)
    sol = _solve_spd(np.matmul(ct, c) + reg, np.matmul(ct, dheading[..., None])[..., 0])
    curvature_rate = sol[:, 1:]
    curvature = sol[:, :1] + np.concatenate([np.zeros((p, 1)), np.cumsum(curvature_rate * dt, axis=1)], axis=1)
    return velocity, accel, curvature, curvature_rate


def _solve_spd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(a, b[..., None])[..., 0]
    except np.linalg.LinAlgError:  # pragma: no cover - the regularisation keeps the systems definite
        return np.einsum("pij,pj->pi", np.linalg.pinv(a), b)


def _lqr_commands(states, reference, step, velocity_profile, curvature_profile, dt, wheelbase, cfg: LQRConfig):
    """Acceleration and steering-rate commands (P,) for the current states (P, 11) at iteration ``step``."""
    p = len(states)
    n_profile = velocity_profile.shape[1]
    ref_idx = min(step + cfg.tracking_horizon, n_profile - 1)
    ref_velocity = velocity_profile[:, ref_idx]
    horizon = cfg.tracking_horizon
    curv = np.empty((p, horizon))
    length = ref_idx - step
    curv[:, :length] = curvature_profile[:, step:ref_idx]
    curv[:, length:] = curvature_profile[:, ref_idx, None]
    # Errors in the frame of the reference pose at this iteration.
    ref = reference[:, step]
    ex, ey = states[:, X] - ref[:, 0], states[:, Y] - ref[:, 1]
    lateral = -ex * np.sin(ref[:, 2]) + ey * np.cos(ref[:, 2])
    heading_err = wrap_angle(states[:, HEADING] - ref[:, 2])
    v0 = states[:, VX]
    stop = (ref_velocity <= cfg.stopping_velocity) & (v0 <= cfg.stopping_velocity)
    # Longitudinal: v_N = v0 + N dt a, one-step LQR towards the lookahead reference velocity.
    b_lon, q_lon = horizon * dt, cfg.q_longitudinal
    accel = -(b_lon * q_lon * (v0 - ref_velocity)) / (b_lon * q_lon * b_lon + cfg.r_longitudinal)
    # Lateral: compose the linear time-varying dynamics over the horizon with the input held constant. Only
    # A x0 + g and B are needed, so the state and input columns are propagated directly.
    vel = v0[:, None] + dt * accel[:, None] * np.arange(horizon)[None]  # (P, horizon)
    e0, e1, e2 = lateral, heading_err, states[:, STEER]
    b0, b1, b2 = np.zeros(p), np.zeros(p), np.zeros(p)
    for k in range(horizon):
        vdt = vel[:, k] * dt
        e0, e1 = e0 + vdt * e1, e1 + vdt / wheelbase * e2 - vdt * curv[:, k]
        b0, b1, b2 = b0 + vdt * b1, b1 + vdt / wheelbase * b2, b2 + dt
    e1, e2 = np.arctan2(np.sin(e1), np.cos(e1)), np.arctan2(np.sin(e2), np.cos(e2))  # the devkit wraps both
    q0, q1, q2 = cfg.q_lateral
    steer_rate = -(b0 * q0 * e0 + b1 * q1 * e1 + b2 * q2 * e2) / (b0 * q0 * b0 + b1 * q1 * b1 + b2 * q2 * b2
                                                                   + cfg.r_lateral)
    # Near standstill: a P-controller on speed, no steering.
    accel = np.where(stop, -cfg.stopping_proportional_gain * (v0 - ref_velocity), accel)
    steer_rate = np.where(stop, 0.0, steer_rate)
    return accel, steer_rate


def _bicycle_step(states, accel_cmd, steer_rate_cmd, dt, wheelbase, cfg: BicycleConfig):
    """One Euler step of the rear-axle kinematic bicycle with first-order actuator lags."""
    accel = states[:, AX] + dt / (dt + cfg.accel_time_constant) * (accel_cmd - states[:, AX])
    steer = states[:, STEER]
    ideal_steer = steer + dt * steer_rate_cmd
    new_steer_unclipped = steer + dt / (dt + cfg.steering_angle_time_constant) * (ideal_steer - steer)
    steer_rate = (new_steer_unclipped - steer) / dt
    v = states[:, VX]
    out = states.copy()
    out[:, X] = states[:, X] + dt * v * np.cos(states[:, HEADING])
    out[:, Y] = states[:, Y] + dt * v * np.sin(states[:, HEADING])
    out[:, HEADING] = wrap_angle(states[:, HEADING] + dt * v * np.tan(steer) / wheelbase)
    out[:, VX] = v + dt * accel
    out[:, VY] = 0.0
    out[:, STEER] = np.clip(steer + dt * steer_rate, -cfg.max_steering_angle, cfg.max_steering_angle)
    out[:, YAW_RATE] = out[:, VX] * np.tan(out[:, STEER]) / wheelbase
    out[:, AX] = accel
    out[:, AY] = 0.0
    out[:, YAW_ACC] = (out[:, YAW_RATE] - states[:, YAW_RATE]) / dt
    out[:, STEER_RATE] = steer_rate
    return out


def simulate(reference, start: np.ndarray, ego_parameters: EgoParameters = EgoParameters(), dt: float = 0.1,
             lqr: LQRConfig = LQRConfig(), bicycle: BicycleConfig = BicycleConfig()) -> np.ndarray:
    """Track interpolated reference poses with the LQR controller and the kinematic bicycle.

    Args:
        reference: (P, N, 3) reference poses at ``dt`` (from :func:`interpolate_plan`), index 0 at t0.
        start: (11,) or (P, 11) initial state (see the module docstring for the layout).
    Returns:
        (P, N, 11) simulated states; index 0 is ``start``.
    """
    reference = np.asarray(reference, dtype=np.float64)
    p, n = reference.shape[:2]
    start = np.broadcast_to(np.asarray(start, dtype=np.float64), (p, STATE_SIZE))
    velocity, _, curvature, _ = fit_velocity_curvature_profiles(reference, dt, lqr)
    states = np.empty((p, n, STATE_SIZE))
    states[:, 0] = start
    wheelbase = ego_parameters.wheelbase
    for step in range(1, n):
        accel, steer_rate = _lqr_commands(states[:, step - 1], reference, step - 1, velocity, curvature, dt,
                                          wheelbase, lqr)
        states[:, step] = _bicycle_step(states[:, step - 1], accel, steer_rate, dt, wheelbase, bicycle)
    return states


def simulate_plans(plans, ego: EgoState, ego_parameters: EgoParameters = EgoParameters(), dt: float = 0.1,
                   num_steps: int = 41, lqr: LQRConfig = LQRConfig(), bicycle: BicycleConfig = BicycleConfig()):
    """Plans (P, 8, 3) at 0.5 s in the ego frame -> simulated states (P, num_steps, 11) (steps 1 and 2 above)."""
    reference = interpolate_plan(plans, dt=dt, num_steps=num_steps)
    return simulate(reference, initial_state(ego, ego_parameters), ego_parameters, dt, lqr, bicycle)
