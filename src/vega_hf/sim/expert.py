"""The expert's machinery: routes, the planning context, Frenet-to-global conversion and plan validation.

A plan is valid when it is comfortable (expert envelope at 10 Hz and NAVSIM's comfort limits at 2 Hz,
history included), keeps every ego-box corner on the drivable area, never enters a connector whose light
is red while the ego body overlaps it, and is collision-free with a TTC-style margin: the ego box moved
ahead by ``v * tau`` (tau in 0, 0.3, 0.6, 0.9 s) must not overlap any (slightly inflated) object box
``tau`` later, and the box of every same-direction moving object moved ahead by 0.6 s of its speed must not
overlap the ego (nobody is cut off). The intent planners (:mod:`vega_hf.sim.intents`) propose candidate
motions in order of preference; the first valid one is the expert future.

Frames: everything here is global (the sim's world frame). Times: ``T_FUT`` (0 ... 5 s, 0.1 s).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vega_hf.utils.geometry2d import convex_polygons_overlap, oriented_box_corners, points_in_polygons
from vega_hf.utils.poses import wrap_angle
from vega_hf.sim.checks import comfort_ok
from vega_hf.sim.geometry import EgoParameters
from vega_hf.sim.paths import Path
from vega_hf.sim.profiles import DT, T_FUT
from vega_hf.sim.traffic import RED, T0_INDEX, TIMES, SignalPlan, Tracks

EGO = EgoParameters()
FRONT, REAR, WIDTH = EGO.front_length, EGO.rear_length, EGO.width
YAW_RATE_MAX = 0.7  # rad/s (NAVSIM comfort: 0.95)
LAT_ACC_MAX = 3.0  # m/s^2 (NAVSIM comfort: 4.89)
TTC_TAUS = (0.0, 0.3, 0.6, 0.9)
INFLATE_LENGTH, INFLATE_WIDTH = 0.6, 0.3  # m added to object boxes in the planner's checks
SIBLING_OVERLAP = 12.0  # m
COMFORT_MARGIN = 0.85  # the expert keeps 15 % away from NAVSIM's comfort limits (at 2 Hz)


@dataclass
class Route:
    """A lane sequence the ego can drive, with the ego's arclength on it at t0."""

    name: str
    lanes: list  # SimLane
    path: Path
    s0: float
    signals: list[tuple[float, float, str]] = field(default_factory=list)  # (s_in, s_out, group) of connectors
    turn: str | None = None  # turn of the first connector ahead (or the one the ego is on)
    lane_end: float = np.inf  # end of the lane the ego is in (stop line on an approach)

    @property
    def lane_ids(self) -> list[str]:
        return [ln.lane_id for ln in self.lanes]


def make_route(name: str, lanes: list, s0: float | None = None, xy0=None) -> Route:
    """Build a :class:`Route`; ``s0`` given, or found by projecting the ego position ``xy0``."""
    path = Path.from_lanes(lanes)
    if s0 is None:
        s0 = float(path.project(np.asarray(xy0, float)[None])[0][0])
    signals, turn = [], None
    for lane, (_, a, b) in zip(lanes, path.spans):
        if lane.is_connector:
            if lane.signal is not None:
                signals.append((a, b, lane.signal))
            if turn is None and b > s0:
                turn = lane.turn
    lane_end = next((b for _, a, b in path.spans if a - 1e-6 <= s0 <= b), path.length)
    return Route(name, lanes, path, s0, signals, turn, lane_end)


@dataclass
class Plan:
    intent: str
    route: Route
    poses: np.ndarray  # (51, 3) global, t = 0 ... 5 s
    speed: np.ndarray  # (51,)
    accel: np.ndarray  # (51,)
    note: str = ""


class PlanContext:
    """What the planner knows about a scene: map, other agents' futures, lights, ego state and history."""

    def __init__(self, world, tracks: Tracks, signals: SignalPlan | None, v_lim: float, v0: float, a0: float,
                 history: np.ndarray):
        self.world, self.tracks, self.signals, self.v_lim = world, tracks, signals, v_lim
        self.v0, self.a0 = v0, a0
        self.history = history  # (4, 3) global ego poses at t = -1.5 ... 0
        sl = slice(T0_INDEX, T0_INDEX + len(T_FUT))
        self.obj_poses = tracks.poses[:, sl]
        self.obj_speeds = tracks.speeds[:, sl]
        self.obj_len = np.array([a.size[0] for a in tracks.agents]) + INFLATE_LENGTH
        self.obj_wid = np.array([a.size[1] for a in tracks.agents]) + INFLATE_WIDTH
        self.polys = [a.polygon for a in world.areas]
        self.poly_boxes = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p in self.polys])
        self._leads: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.siblings: dict[str, list[str]] = {}  # connector -> the other connectors from its source lane
        for lane in world.lanes.values():
            for c in lane.successors:
                self.siblings[c] = [o for o in lane.successors if o != c]
        # Light states on the planner's steps (k = 0 ... 50) and, per step, the time until the next red
        # (looking 20 s ahead), precomputed because the IDM rollout asks at every step.
        self.states: dict[str, np.ndarray] = {}
        self.time_to_red: dict[str, np.ndarray] = {}
        if signals is not None:
            t = np.round(np.arange(0, len(T_FUT) + 200) * DT, 10)
            for group in ("A", "B"):
                st = signals.state(group, t)
                red_idx = np.nonzero(st == RED)[0]
                if not len(red_idx):
                    red_idx = np.array([10 ** 9])
                nxt = red_idx[np.minimum(np.searchsorted(red_idx, np.arange(len(t))), len(red_idx) - 1)]
                ttr = np.where(nxt >= np.arange(len(t)), (nxt - np.arange(len(t))) * DT, np.inf)
                self.states[group] = st[: len(T_FUT)]
                self.time_to_red[group] = ttr[: len(T_FUT)]

    def leads(self, route: Route) -> tuple[np.ndarray, np.ndarray]:
        """Agents on the route's lanes: rear-bumper arclength on the route (A, 51) (NaN when off the route)
        and speed (A, 51).

        An agent on a *sibling* connector (another turn from the same approach lane) counts as on the route
        for its first ``SIBLING_OVERLAP`` metres, where the two connectors still overlap.
        """
        if route.name in self._leads:
            return self._leads[route.name]
        spans = {lid: a for lid, a, _ in route.path.spans}
        for lid, a, _ in route.path.spans:
            lane = self.world.lanes[lid]
            if lane.is_connector:
                for sib in self.siblings.get(lid, ()):
                    spans.setdefault(sib, a)
        rears, speeds = [], []
        for i, agent in enumerate(self.tracks.agents):
            if agent.path is None:
                continue
            starts = np.array([a for _, a, _ in agent.path.spans])
            offs = np.array([spans[lid] - a if lid in spans else np.nan for lid, a, _ in agent.path.spans])
            if np.isnan(offs).all():
                continue
            sib = np.array([lid not in route.lane_ids and lid in spans for lid, _, _ in agent.path.spans])
            s_a = self.tracks.s[i, T0_INDEX:T0_INDEX + len(T_FUT)]
            idx = np.clip(np.searchsorted(starts, s_a, side="right") - 1, 0, len(starts) - 1)
            rear = s_a + offs[idx] - agent.size[0] / 2
            rear[sib[idx] & (s_a - starts[idx] > SIBLING_OVERLAP)] = np.nan
            rears.append(rear)
            speeds.append(self.obj_speeds[i])
        out = (np.array(rears).reshape(-1, len(T_FUT)), np.array(speeds).reshape(-1, len(T_FUT)))
        self._leads[route.name] = out
        return out


def frenet_to_global(route: Route, s, v, d=None, d_dot=None) -> np.ndarray:
    """Ego rear-axle poses (51, 3) from travelled arclength ``s`` (since t0), speed and lateral offset."""
    s_abs = route.s0 + np.asarray(s)
    base = route.path.pose_at(s_abs)
    if d is None:
        return base
    theta = route.path.heading_at(s_abs)
    k = route.path.curvature_at(s_abs)
    xy = base[:, :2] + d[:, None] * np.stack([-np.sin(theta), np.cos(theta)], -1)
    heading = theta + np.arctan2(d_dot, np.maximum(v * (1 - k * d), 1e-3))
    return np.concatenate([xy, wrap_angle(heading)[:, None]], -1)


def validate(ctx: PlanContext, route: Route, poses: np.ndarray, speed: np.ndarray, s_travel=None) -> str | None:
    """None when the plan passes every check, else the name of the first failed check.

    ``s_travel`` (51,): distance along the route since t0 when known (Frenet plans); else poses are projected.
    """
    heading = np.unwrap(poses[:, 2])
    omega = np.diff(heading) / DT
    if np.abs(omega).max() > YAW_RATE_MAX or np.abs(omega * speed[1:]).max() > LAT_ACC_MAX:
        return "yaw"
    if not comfort_ok(np.concatenate([ctx.history, poses[5::5]]), margin=COMFORT_MARGIN):
        return "comfort"
    if not _on_road(ctx, poses[1:]):
        return "drivable"
    if not _lights_ok(ctx, route, poses, s_travel):
        return "red_light"
    if not _collision_free(ctx, poses, speed):
        return "collision"
    return None


def _on_road(ctx: PlanContext, poses) -> bool:
    corners = oriented_box_corners(poses, FRONT + REAR, WIDTH, rear=REAR).reshape(-1, 2)
    lo, hi = corners.min(0), corners.max(0)
    b = ctx.poly_boxes
    near = np.nonzero((b[:, 0] <= hi[0]) & (b[:, 2] >= lo[0]) & (b[:, 1] <= hi[1]) & (b[:, 3] >= lo[1]))[0]
    return bool(points_in_polygons(corners, [ctx.polys[i] for i in near]).any(-1).all())


def _lights_ok(ctx: PlanContext, route: Route, poses, s_travel) -> bool:
    if ctx.signals is None or not route.signals:
        return True
    if s_travel is None:
        s_axle = route.path.project(poses[:, :2])[0]
    else:
        s_axle = route.s0 + np.asarray(s_travel)
    s_rear = s_axle - REAR
    s_front = s_rear + REAR + FRONT
    for s_in, s_out, group in route.signals:
        occupied = (s_front > s_in - 0.1) & (s_rear < s_out)  # conservative: the line itself counts
        if occupied[0]:
            continue  # already inside at t0
        # Entering on yellow is fine if the body has left the connector before red.
        if (occupied & (ctx.states[group] == RED)).any():
            return False
    return True


def _collision_free(ctx: PlanContext, poses, speed) -> bool:
    n = len(T_FUT)
    if len(ctx.obj_poses) == 0:
        return True
    obj, obj_v = ctx.obj_poses, ctx.obj_speeds  # (A, 51, 3), (A, 51)
    r_obj = np.hypot(ctx.obj_len, ctx.obj_wid) / 2
    r_ego = np.hypot((FRONT + REAR) / 2, WIDTH / 2)
    ks = np.arange(1, n)
    heading = np.stack([np.cos(poses[ks, 2]), np.sin(poses[ks, 2])], -1)  # (50, 2)
    center = poses[ks, :2] + heading * (FRONT - REAR) / 2  # ego box centres
    for tau in TTC_TAUS:
        later = np.minimum(ks + int(round(tau / DT)), n - 1)
        ahead = center + heading * (speed[ks] * tau)[:, None]
        # Exact separating-axis tests only where the bounding circles touch.
        dist = np.linalg.norm(obj[:, later, :2] - ahead[None], axis=-1)  # (A, 50)
        ai, kj = np.nonzero(dist < r_obj[:, None] + r_ego + 0.1)
        if not len(ai):
            continue
        p = poses[ks[kj]].copy()
        p[:, :2] += heading[kj] * (speed[ks[kj]] * tau)[:, None]
        ego_boxes = oriented_box_corners(p, FRONT + REAR, WIDTH, rear=REAR)
        boxes = oriented_box_corners(obj[ai, later[kj]], ctx.obj_len[ai], ctx.obj_wid[ai])
        if convex_polygons_overlap(ego_boxes, boxes).any():
            return False
    # Same-direction moving objects: their box extended 0.6 s ahead must stay clear of the ego.
    ext = 0.6 * obj_v[:, ks]  # (A, 50)
    o_head = np.stack([np.cos(obj[:, ks, 2]), np.sin(obj[:, ks, 2])], -1)
    o_center = obj[:, ks, :2] + o_head * (ext / 2)[..., None]
    dist = np.linalg.norm(o_center - center[None], axis=-1)
    rel = np.abs(wrap_angle(obj[:, ks, 2] - poses[None, ks, 2]))
    close = (dist < np.hypot((ctx.obj_len[:, None] + ext) / 2, ctx.obj_wid[:, None] / 2) + r_ego + 0.1)
    ai, kj = np.nonzero(close & (obj_v[:, ks] > 0.5) & (rel < 0.5))
    if len(ai):
        k = ks[kj]
        length = ctx.obj_len[ai]
        ext_boxes = oriented_box_corners(obj[ai, k], length + ext[ai, kj], ctx.obj_wid[ai], rear=length / 2)
        ego_boxes = oriented_box_corners(poses[k], FRONT + REAR, WIDTH, rear=REAR)
        if convex_polygons_overlap(ego_boxes, ext_boxes).any():
            return False
    return True


def heading_change(poses) -> float:
    """Heading at t = 5 s relative to t0 (rad)."""
    return float(wrap_angle(poses[-1, 2] - poses[0, 2]))


def time_index(t: float) -> int:
    return int(round(t / DT))


__all__ = ["Route", "Plan", "PlanContext", "make_route", "frenet_to_global", "validate", "heading_change",
           "FRONT", "REAR", "WIDTH", "TIMES"]
