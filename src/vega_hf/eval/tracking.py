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

The velocity fit's regulariser (``LQRConfig.jerk_regularizer``): the devkit's
``_make_banded_difference_matrix`` writes the +1 band and then the -1 band over it, so every row but the
last keeps only -1 on its diagonal: the "jerk" penalty is in effect sum_{j < M-3} a_j^2 + (a_{M-2} - a_{M-3})^2
(a penalty on the size of the acceleration, plus one true difference at the end). ``"devkit"`` (default)
builds exactly that matrix; ``"difference"`` builds the textbook first-difference matrix (true jerk penalty).

Deviation from the devkit, numerically negligible: the regularised least-squares fits of the velocity and
curvature profiles solve the (symmetric positive-definite) normal equations with ``np.linalg.solve``
instead of forming ``pinv``; both give the same unique minimiser.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..sim.geometry import EgoParameters, EgoState
from ..utils.poses import wrap_angle

X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE, YAW_RATE, YAW_ACC = range(11)
STATE_SIZE = 11
JERK_REGULARIZERS = ("devkit", "difference")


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
    # "devkit": the devkit's banded matrix (see the module docstring); "difference": a true jerk penalty.
    jerk_regularizer: str = "devkit"

    def __post_init__(self):
        if self.jerk_regularizer not in JERK_REGULARIZERS:
            raise ValueError(f"jerk_regularizer: expected one of {JERK_REGULARIZERS}, got {self.jerk_regularizer!r}")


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


def interpolate_plan(plans, interval: float = 0.5, dt: float = 0.1, num_steps: int = 41,
                     time_us: int | None = None) -> np.ndarray:
    """Interpolate plans (without t0) to ``num_steps`` poses at ``dt``, the initial pose (0, 0, 0) first.

    Args:
        plans: (P, T, 3) or (T, 3) poses at t = interval, 2 * interval, ... in the ego frame at t0.
        time_us: the t0 timestamp (microseconds) to reproduce the devkit's integer-microsecond knot and query
            times (:func:`devkit_times`); None = exact times.
    Returns:
        (P, num_steps, 3) poses at t = 0, dt, ..., (num_steps - 1) * dt; headings wrapped to [-pi, pi).
    """
    plans = _check_plans(plans)
    p, t = plans.shape[:2]
    knots = np.concatenate([np.zeros((p, 1, 3)), plans], axis=1)  # (P, T + 1, 3)
    knot_t = np.concatenate([[0.0], devkit_times(time_us, interval, t, start=interval)])
    return interpolate_poses(knot_t, knots, devkit_times(time_us, dt, num_steps))


def sample_reference_trajectory(trajectory, dt: float = 0.1, num_steps: int = 41,
                                time_us: int | None = None) -> np.ndarray:
    """PDM-Closed's trajectory (N, 4) rows (t, x, y, heading), t from 0 -> (num_steps, 3) poses at ``dt``.

    The devkit's ``get_trajectory_as_array``: the trajectory is sampled at t = 0, dt, ..., clipped to its
    last time (the last pose is held), x, y linear and the heading on the unwrapped angle.
    """
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != 4 or len(traj) < 2 or not np.isfinite(traj).all():
        raise ValueError(f"reference_trajectory: expected finite (N >= 2, 4) rows (t, x, y, heading), got "
                         f"shape {traj.shape}")
    if np.any(np.diff(traj[:, 0]) <= 0):
        raise ValueError("reference_trajectory: expected strictly increasing times in column 0")
    return interpolate_poses(traj[:, 0], traj[:, 1:], devkit_times(time_us, dt, num_steps))


def initial_state(ego: EgoState, ego_parameters: EgoParameters = EgoParameters()) -> np.ndarray:
    """(11,) state array at t0 from an ``EgoState`` (pose (0, 0, 0) in its own frame).

    The devkit starts from ``ego_state_to_state_array(initial_ego_state)``: the logged yaw rate, yaw
    acceleration and steering rate (all 0 for NAVSIM logs, whose ego states are built without them). When
    ``ego.yaw_rate`` is None (sim scenes) the yaw rate starts at the bicycle model's own value
    vx * tan(steering) / wheelbase, so a car already turning at t0 shows no artificial yaw-acceleration spike.
    """
    s = np.zeros(STATE_SIZE)
    s[VX], s[VY] = ego.velocity
    s[AX], s[AY] = ego.acceleration
    s[STEER] = ego.steering_angle
    s[STEER_RATE] = float(getattr(ego, "steering_rate", 0.0) or 0.0)
    yaw_rate = getattr(ego, "yaw_rate", None)
    s[YAW_RATE] = s[VX] * np.tan(s[STEER]) / ego_parameters.wheelbase if yaw_rate is None else float(yaw_rate)
    s[YAW_ACC] = float(getattr(ego, "yaw_acceleration", 0.0) or 0.0)
    return s


def devkit_times(time_us: int | None, interval: float, count: int, start: float = 0.0) -> np.ndarray:
    """Times (s, relative to t0) of ``count`` samples at ``start + k * interval`` as the devkit makes them.

    The devkit adds the offsets to the absolute time in float seconds and truncates to integer microseconds
    (``int(t * 1e6)``); with ``time_us`` (the t0 timestamp, microseconds) this returns those truncated times
    relative to t0, else the exact offsets.
    """
    offsets = start + np.arange(count) * interval
    if time_us is None:
        return offsets
    t0_s = int(time_us) * 1e-6  # nuPlan's TimePoint.time_s
    absolute = (np.arange(0.0, count * interval - 0.5 * interval, interval)[:count] + start) + t0_s
    return np.array([int(t * 1e6) - int(time_us) for t in absolute], dtype=np.float64) * 1e-6


def interpolate_poses(knot_times, knots, query) -> np.ndarray:
    """Linear interpolation of poses (x, y linear, heading on the unwrapped angle, as nuPlan's
    ``InterpolatedTrajectory``), queries clipped to the knot range.

    Args:
        knot_times: (N,) increasing seconds.
        knots: (P, N, 3) or (N, 3) poses at ``knot_times``.
        query: (Q,) seconds.
    Returns:
        (P, Q, 3) (or (Q, 3)) poses, headings wrapped to [-pi, pi).
    """
    knots = np.asarray(knots, dtype=np.float64)
    single = knots.ndim == 2
    knots = knots[None] if single else knots
    knot_t = np.asarray(knot_times, dtype=np.float64)
    n = len(knot_t)
    query = np.clip(np.asarray(query, dtype=np.float64), knot_t[0], knot_t[-1])
    idx = np.clip(np.searchsorted(knot_t, query), 1, max(n - 1, 1)) - 1  # scipy interp1d's segment choice
    nxt = np.minimum(idx + 1, n - 1)
    span = knot_t[nxt] - knot_t[idx]
    span_safe = np.where(span > 0, span, np.inf)  # a repeated knot contributes nothing
    heading = np.unwrap(knots[..., 2], axis=-1)
    out = np.empty((knots.shape[0], len(query), 3))
    for c, values in enumerate((knots[..., 0], knots[..., 1], heading)):  # scipy interp1d's arithmetic
        out[..., c] = (values[:, nxt] - values[:, idx]) / span_safe * (query - knot_t[idx]) + values[:, idx]
    out[..., 2] = wrap_angle(out[..., 2])
    return out[0] if single else out


def jerk_regularizer_matrix(m: int, kind: str = "devkit") -> np.ndarray:
    """(m - 2, m) regulariser R of the velocity fit, unknowns (v0, a_0 .. a_{m-2}) for m displacements.

    ``"difference"``: row i is a_{i+1} - a_i. ``"devkit"``: the devkit's matrix, whose second band write
    erases the first except in the last row: row i < m - 3 is -a_i, the last row a_{m-2} - a_{m-3}.
    """
    n = m - 2
    band = np.zeros((n, m))
    if n <= 0:
        return band
    rows = np.arange(n)
    if kind == "difference":
        band[rows, rows + 1] = -1.0
        band[rows, rows + 2] = 1.0
    elif kind == "devkit":
        band[rows, rows + 1] = -1.0
        band[n - 1, m - 1] = 1.0
    else:
        raise ValueError(f"jerk_regularizer: expected one of {JERK_REGULARIZERS}, got {kind!r}")
    return band


def fit_velocity_curvature_profiles(poses, dt: float, config: LQRConfig = LQRConfig()):
    """Least-squares velocity and curvature profiles of pose sequences (the tracker's reference).

    Model: displacement k = (v0 + dt * sum_{j<k} a_j) * dt * (cos h_k, sin h_k) with the penalty
    ``config.jerk_penalty`` x |R a|^2 (R: :func:`jerk_regularizer_matrix`); heading change k =
    v_k * dt * (kappa0 + dt * sum_{j<k} kr_j) with a curvature-rate penalty (and a tiny one on kappa0 so a
    standing start stays well posed).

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
    band = jerk_regularizer_matrix(m, config.jerk_regularizer)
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


def _exclusive_cumsum(x: np.ndarray) -> np.ndarray:
    """(P, H) -> (P, H) sums of the entries before each column (0 for the first)."""
    out = np.zeros_like(x)
    np.cumsum(x[:, :-1], axis=1, out=out[:, 1:])
    return out


def _tracker_inputs(reference, velocity_profile, curvature_profile, horizon: int) -> dict:
    """Per-iteration reference quantities of the LQR, computed once for all steps (S = N - 1 iterations).

    At iteration ``step`` the devkit looks ``horizon`` steps ahead: the reference velocity at
    min(step + horizon, last) and the curvatures step ... step + horizon - 1, each index capped at that
    same lookahead index (the last one is repeated near the end of the profile).
    """
    n_profile = velocity_profile.shape[1]
    steps = np.arange(n_profile)
    ref_idx = np.minimum(steps + horizon, n_profile - 1)  # (S,)
    window = np.minimum(steps[:, None] + np.arange(horizon)[None], ref_idx[:, None])  # (S, horizon)
    heading = reference[:, :n_profile, 2]
    return {"ref_velocity": velocity_profile[:, ref_idx], "curvature": curvature_profile[:, window],
            "x": reference[:, :n_profile, 0], "y": reference[:, :n_profile, 1], "heading": heading,
            "sin": np.sin(heading), "cos": np.cos(heading)}


def _lqr_commands(states, pre: dict, step: int, dt, wheelbase, cfg: LQRConfig):
    """Acceleration and steering-rate commands (P,) for the current states (P, 11) at iteration ``step``
    (``pre`` from :func:`_tracker_inputs`)."""
    p = len(states)
    ref_velocity = pre["ref_velocity"][:, step]
    horizon = cfg.tracking_horizon
    curv = pre["curvature"][:, step]  # (P, horizon)
    # Errors in the frame of the reference pose at this iteration.
    ex, ey = states[:, X] - pre["x"][:, step], states[:, Y] - pre["y"][:, step]
    lateral = -ex * pre["sin"][:, step] + ey * pre["cos"][:, step]
    heading_err = wrap_angle(states[:, HEADING] - pre["heading"][:, step])
    v0 = states[:, VX]
    stop = (ref_velocity <= cfg.stopping_velocity) & (v0 <= cfg.stopping_velocity)
    # Longitudinal: v_N = v0 + N dt a, one-step LQR towards the lookahead reference velocity.
    b_lon, q_lon = horizon * dt, cfg.q_longitudinal
    accel = -(b_lon * q_lon * (v0 - ref_velocity)) / (b_lon * q_lon * b_lon + cfg.r_longitudinal)
    # Lateral: compose the linear time-varying dynamics over the horizon with the input held constant. Only
    # A x0 + g and B are needed, so the state and input columns are propagated directly.
    # Step k: e0 += vdt_k e1; e1 += vdt_k (e2 / L - curv_k); e2 held. Input column: b2 = k dt before step k,
    # b1 += vdt_k b2 / L, b0 += vdt_k b1. Both recursions are prefix sums over the horizon, so they are
    # evaluated with cumulative sums instead of a loop (same values up to summation order).
    vdt = (v0[:, None] + dt * accel[:, None] * np.arange(horizon)[None]) * dt  # (P, horizon)
    e2 = states[:, STEER]
    turn = vdt * (e2[:, None] / wheelbase - curv)  # heading-error increments
    e1_before = heading_err[:, None] + _exclusive_cumsum(turn)  # e1 entering each step
    e0 = lateral + (vdt * e1_before).sum(-1)
    e1 = heading_err + turn.sum(-1)
    b1_steps = vdt * (np.arange(horizon) * dt / wheelbase)[None]
    b0 = (vdt * _exclusive_cumsum(b1_steps)).sum(-1)
    b1 = b1_steps.sum(-1)
    b2 = np.full(p, horizon * dt)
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
    pre = _tracker_inputs(reference, velocity, curvature, lqr.tracking_horizon)
    for step in range(1, n):
        accel, steer_rate = _lqr_commands(states[:, step - 1], pre, step - 1, dt, wheelbase, lqr)
        states[:, step] = _bicycle_step(states[:, step - 1], accel, steer_rate, dt, wheelbase, bicycle)
    return states


def simulate_plans(plans, ego: EgoState, ego_parameters: EgoParameters = EgoParameters(), dt: float = 0.1,
                   num_steps: int = 41, lqr: LQRConfig = LQRConfig(), bicycle: BicycleConfig = BicycleConfig()):
    """Plans (P, 8, 3) at 0.5 s in the ego frame -> simulated states (P, num_steps, 11) (steps 1 and 2 above)."""
    # ego.time_us reproduces the devkit's integer-microsecond sample times, as score_plans does.
    reference = interpolate_plan(plans, dt=dt, num_steps=num_steps, time_us=getattr(ego, "time_us", None))
    return simulate(reference, initial_state(ego, ego_parameters), ego_parameters, dt, lqr, bicycle)
