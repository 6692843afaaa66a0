"""Building blocks for the hand-made oracle scenes (numpy only; used by make_scenes.py, never by the package).

Every scene is authored in a *local* frame where the ego rear axle is at the origin, heading +x, at t0, and
is then placed in the world by a rigid transform (``place``), so the committed JSON is in global
coordinates like a NAVSIM metric cache. Conventions of the scene JSON are documented in README.md here.
"""

from __future__ import annotations

import numpy as np

LANE_W = 3.5
T_KEYFRAMES = np.arange(11) * 0.5  # 2 Hz annotations t = 0 ... 5 s (v1.1 reads 11, navsim main 9)
T_PLAN = np.arange(1, 9) * 0.5  # agent / human plans: 8 poses at 0.5 s
T_REF = np.arange(1, 41) * 0.1  # PDM-Closed: 40 poses at 0.1 s after its initial state


def _rect(x0, x1, y0, y1):
    return rect(x0, x1, y0, y1)


def rect(x0, x1, y0, y1):
    """Axis-aligned rectangle as a closed-free ring [[x, y], ...] (counter-clockwise)."""
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def poses_from_xy(fx, fy, times, eps=1e-4):
    """(N, 3) poses (x, y, heading) of the curve t -> (fx(t), fy(t)); heading from its derivative."""
    t = np.asarray(times, dtype=np.float64)
    x, y = fx(t), fy(t)
    dx = fx(t + eps) - fx(t - eps)
    dy = fy(t + eps) - fy(t - eps)
    heading = np.arctan2(dy, dx)
    still = np.hypot(dx, dy) < 1e-9
    heading = np.where(still, 0.0, heading)
    return np.stack([x * np.ones_like(t), y * np.ones_like(t), heading], axis=-1)


def speed_path(v0, accel=0.0, t_stop=None):
    """Distance along x for constant acceleration, held once the speed reaches 0."""
    def fx(t):
        t = np.asarray(t, dtype=np.float64)
        if accel < 0:
            ts = v0 / -accel
            tc = np.minimum(t, ts)
            return v0 * tc + 0.5 * accel * tc ** 2
        return v0 * t + 0.5 * accel * t ** 2
    return fx


def lateral_shift(offset, t_start, duration):
    """Smooth (cosine) lateral move by ``offset`` metres between t_start and t_start + duration."""
    def fy(t):
        t = np.asarray(t, dtype=np.float64)
        u = np.clip((t - t_start) / duration, 0.0, 1.0)
        return offset * 0.5 * (1.0 - np.cos(np.pi * u))
    return fy


def const(value):
    return lambda t: np.full_like(np.asarray(t, dtype=np.float64), value)


def add(*fns):
    return lambda t: sum(f(t) for f in fns)


def plan(fx, fy):
    """8 plan poses at 0.5 s in the ego frame at t0 (local frame == ego frame at t0)."""
    return poses_from_xy(fx, fy, T_PLAN)


def rigid(pose):
    """(apply, rotate) for the local -> world transform of ``pose`` (x, y, theta)."""
    gx, gy, th = pose
    c, s = np.cos(th), np.sin(th)

    def apply_xy(xy):
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([gx + c * xy[..., 0] - s * xy[..., 1], gy + s * xy[..., 0] + c * xy[..., 1]], -1)

    def rotate(v):
        v = np.asarray(v, dtype=np.float64)
        return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)

    return apply_xy, rotate


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def straight_map(x0=-40.0, x1=160.0, oncoming=True, y_shift=0.0):
    """Two same-direction lanes (ids 1101, 1102) in roadblock 11 and one oncoming lane (1201) in roadblock 12,
    all moved sideways by ``y_shift`` (e.g. -7 puts the ego in the oncoming lane at t0)."""
    def rect(x0, x1, y0, y1):
        return _rect(x0, x1, y0 + y_shift, y1 + y_shift)

    rbs = [{"id": "11", "polygon": rect(x0, x1, -LANE_W / 2, 1.5 * LANE_W),
            "lanes": [{"id": "1101", "polygon": rect(x0, x1, -LANE_W / 2, LANE_W / 2)},
                      {"id": "1102", "polygon": rect(x0, x1, LANE_W / 2, 1.5 * LANE_W)}]}]
    if oncoming:
        rbs.append({"id": "12", "polygon": rect(x0, x1, 1.5 * LANE_W, 2.5 * LANE_W),
                    "lanes": [{"id": "1201", "polygon": rect(x0, x1, 1.5 * LANE_W, 2.5 * LANE_W)}]})
    return {"roadblocks": rbs, "roadblock_connectors": [], "intersections": [], "carparks": []}


def junction_map(xa=30.0, xb=55.0):
    """Straight road through an intersection [xa, xb]: roadblocks 11/12 before, 13/14 after, connector
    roadblocks 21 (lane connectors 2101 right, 2102 left, same direction) and 22 (oncoming connector 2201)."""
    w = LANE_W
    m = {"roadblocks": [], "roadblock_connectors": [], "intersections": [], "carparks": []}
    for rid, (x0, x1) in (("11", (-40.0, xa)), ("13", (xb, 160.0))):
        base = int(rid) * 100
        m["roadblocks"].append({"id": rid, "polygon": rect(x0, x1, -w / 2, 1.5 * w),
                                "lanes": [{"id": str(base + 1), "polygon": rect(x0, x1, -w / 2, w / 2)},
                                          {"id": str(base + 2), "polygon": rect(x0, x1, w / 2, 1.5 * w)}]})
    for rid, (x0, x1) in (("12", (-40.0, xa)), ("14", (xb, 160.0))):
        base = int(rid) * 100
        m["roadblocks"].append({"id": rid, "polygon": rect(x0, x1, 1.5 * w, 2.5 * w),
                                "lanes": [{"id": str(base + 1), "polygon": rect(x0, x1, 1.5 * w, 2.5 * w)}]})
    m["roadblock_connectors"].append({"id": "21", "polygon": rect(xa, xb, -w / 2, 1.5 * w),
                                      "lanes": [{"id": "2101", "polygon": rect(xa, xb, -w / 2, w / 2)},
                                                {"id": "2102", "polygon": rect(xa, xb, w / 2, 1.5 * w)}]})
    m["roadblock_connectors"].append({"id": "22", "polygon": rect(xa, xb, 1.5 * w, 2.5 * w),
                                      "lanes": [{"id": "2201", "polygon": rect(xa, xb, 1.5 * w, 2.5 * w)}]})
    m["intersections"].append({"id": "31", "polygon": rect(xa, xb, -12.0, 16.0)})
    return m


def route_lanes(m, roadblock_ids):
    out = []
    for rb in m["roadblocks"] + m["roadblock_connectors"]:
        if rb["id"] in roadblock_ids:
            out += [ln["id"] for ln in rb["lanes"]]
    return out


def centerline(x0=-40.0, x1=160.0, y=0.0, step=2.0):
    xs = np.arange(x0, x1 + 1e-9, step)
    return np.stack([xs, np.full_like(xs, y), np.zeros_like(xs)], -1)


def ego_history(v0, ax=0.0, accel_fields=None, yaw_rates=None, steer=0.0):
    """4 ego states at t = -1.5, -1.0, -0.5, 0 in the local frame (straight line along x, speed v0 at t0
    with constant acceleration ``ax``). ``accel_fields`` overrides the logged acceleration values (the
    devkit reads them, it does not re-derive them from the poses)."""
    rows = []
    for i, t in enumerate((-1.5, -1.0, -0.5, 0.0)):
        v = v0 + ax * t
        x = v0 * t + 0.5 * ax * t * t
        a = ax if accel_fields is None else accel_fields[i]
        yr = 0.0 if yaw_rates is None else yaw_rates[i]
        rows.append({"t": t, "x": x, "y": 0.0, "heading": 0.0, "vx": v, "vy": 0.0, "ax": a, "ay": 0.0,
                     "steering_angle": steer, "yaw_rate": yr, "yaw_acceleration": 0.0})
    return rows


class Obj:
    """An object's local-frame motion: poses at keyframe times; present at ``keyframes`` (indices)."""

    def __init__(self, token, kind, x, y, heading=0.0, vx=0.0, vy=0.0, size=(4.5, 2.0, 1.6), keyframes=None,
                 heading_fn=None, size_fn=None, pose_fn=None):
        self.token, self.kind = token, kind
        self.x, self.y, self.heading, self.vx, self.vy = x, y, heading, vx, vy
        self.size, self.keyframes = size, keyframes
        self.heading_fn, self.size_fn, self.pose_fn = heading_fn, size_fn, pose_fn

    def at(self, k):
        t = T_KEYFRAMES[k]
        if self.pose_fn is not None:
            x, y, h, vx, vy = self.pose_fn(t)
        else:
            x, y, vx, vy = self.x + self.vx * t, self.y + self.vy * t, self.vx, self.vy
            h = self.heading if self.heading_fn is None else self.heading_fn(k)
        size = self.size if self.size_fn is None else self.size_fn(k)
        return x, y, h, vx, vy, size
