"""Plan checks that use nothing but a :class:`~vega_hf.sim.geometry.SceneGeometry` (ego frame) and poses.

They are deliberately independent of the planner's internals (which work in the global frame on the sim's
own structures), so the tests can verify exported scenes: drivable-area compliance, collisions with the
object tracks, red-light compliance and 2 Hz comfort. The full PDM scorer lives in the evaluation package.
"""

from __future__ import annotations

import numpy as np

from vega_hf.utils.geometry2d import convex_polygons_overlap, oriented_box_corners, points_in_polygons
from vega_hf.utils.poses import wrap_angle

# NAVSIM comfort limits (navsim.md section 5), applied here to finite differences of 2 Hz poses.
COMFORT_LIMITS = {
    "lon_acc_min": -4.05, "lon_acc_max": 2.40, "lat_acc": 4.89, "lon_jerk": 4.13, "yaw_rate": 0.95, "yaw_acc": 1.93,
}


def kinematics_2hz(poses, dt: float = 0.5) -> dict[str, float]:
    """Extreme values of speed derivatives and yaw rates of a pose sequence sampled every ``dt`` seconds.

    Args:
        poses: (N, 3), N >= 4 (e.g. the 14 scene poses: history and future).
    Returns:
        dict with lon_acc_min, lon_acc_max, lat_acc, lon_jerk, yaw_rate, yaw_acc (absolute maxima except the
        signed acceleration extremes).
    """
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4:
        raise ValueError(f"poses must have shape (N >= 4, 3), got {p.shape}")
    step = np.diff(p[:, :2], axis=0)
    v = np.linalg.norm(step, axis=-1) / dt  # (N-1,) at interval midpoints
    omega = wrap_angle(np.diff(p[:, 2])) / dt
    acc = np.diff(v) / dt
    jerk = np.diff(acc) / dt
    return {
        "lon_acc_min": float(acc.min()), "lon_acc_max": float(acc.max()),
        "lat_acc": float(np.abs(v * omega).max()), "lon_jerk": float(np.abs(jerk).max()),
        "yaw_rate": float(np.abs(omega).max()), "yaw_acc": float(np.abs(np.diff(omega) / dt).max()),
    }


def comfort_ok(poses, dt: float = 0.5, margin: float = 1.0) -> bool:
    """All of :func:`kinematics_2hz` within ``margin`` times the NAVSIM comfort limits."""
    k = kinematics_2hz(poses, dt)
    lim = {n: margin * v for n, v in COMFORT_LIMITS.items()}
    return (lim["lon_acc_min"] < k["lon_acc_min"] and k["lon_acc_max"] < lim["lon_acc_max"]
            and all(k[n] < lim[n] for n in ("lat_acc", "lon_jerk", "yaw_rate", "yaw_acc")))


def interpolate_plan(plan, num_steps: int = 41, dt: float = 0.1, plan_dt: float = 0.5) -> np.ndarray:
    """(K, 3) poses at plan_dt, t = plan_dt ... -> (num_steps, 3) states at t = 0, dt, ... (from the origin).

    Linear in x, y and unwrapped heading; the last pose is held when the plan is shorter than the horizon.
    """
    plan = np.asarray(plan, dtype=np.float64)
    full = np.concatenate([np.zeros((1, 3)), plan])
    t_plan = np.arange(len(full)) * plan_dt
    heading = np.unwrap(full[:, 2])
    t = np.arange(num_steps) * dt
    out = np.stack([np.interp(t, t_plan, full[:, 0]), np.interp(t, t_plan, full[:, 1]),
                    np.interp(t, t_plan, heading)], -1)
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def ego_corners(geometry, states) -> np.ndarray:
    ep = geometry.ego_parameters
    return oriented_box_corners(states, ep.front_length + ep.rear_length, ep.width, rear=ep.rear_length)


def drivable_ok(geometry, states) -> bool:
    """Every ego-box corner at every state lies in some roadblock / intersection / car-park polygon."""
    pts = ego_corners(geometry, states).reshape(-1, 2)
    return bool(points_in_polygons(pts, [area.polygon for area in geometry.areas]).any(-1).all())


def collision_free(geometry, states) -> bool:
    """No overlap of the ego box with any object box at the same step (objects absent where NaN)."""
    n = min(len(states), geometry.num_steps)
    if not geometry.objects:
        return True
    ep = geometry.ego_parameters
    poses = np.stack([o.poses[:n] for o in geometry.objects])  # (A, n, 3)
    size = np.array([o.size[:2] for o in geometry.objects])
    # Only (object, step) pairs whose bounding circles touch need the exact separating-axis test.
    reach = np.hypot(size[:, 0], size[:, 1]) / 2 + np.hypot(max(ep.front_length, ep.rear_length), ep.width / 2)
    dist = np.linalg.norm(poses[..., :2] - states[None, :n, :2], axis=-1)
    ai, k = np.nonzero(np.isfinite(dist) & (dist < reach[:, None]))
    if not len(ai):
        return True
    ego = ego_corners(geometry, states[k])
    boxes = oriented_box_corners(poses[ai, k], size[ai, 0], size[ai, 1])
    return not bool(convex_polygons_overlap(ego, boxes).any())


def red_light_ok(geometry, states, route: str = "default") -> bool:
    """The ego does not enter an on-route lane connector while its light is red (NAVSIM v2 TLC, simplified:
    a connector the ego already occupies at t0 does not count)."""
    lanes = {ln.lane_id: ln for ln in geometry.lanes}
    on_route = set(geometry.routes[route].lane_ids)
    n = min(len(states), geometry.num_steps)
    corners = ego_corners(geometry, states[:n])
    for tl in geometry.traffic_lights:
        if tl.lane_id not in on_route or tl.lane_id not in lanes:
            continue
        inside = points_in_polygons(corners, [lanes[tl.lane_id].polygon])[..., 0].any(-1)  # (n,) corners (n, 4, 2)
        if inside[0]:
            continue
        if (inside & np.asarray(tl.is_red[:n], dtype=bool)).any():
            return False
    return True
