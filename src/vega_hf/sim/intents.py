"""Intent planners: for each intent, candidate motions in order of preference; the first valid one wins.

``routes`` maps "default" (the careful driver's lane sequence) and, where they exist, "left" / "straight"
/ "right" (through the connector of that turn from the ego's lane) and "lane_left" / "lane_right" (the
neighbouring lane, for export) to :class:`~vega_hf.sim.expert.Route`. Lane changes and overtakes are
planned in the Frenet frame of the default route with a lateral target of one lane width.

Feasibility is the planner's own criterion, never the annotator's, but it is judged on the plan horizon
(+4 s, ``PLAN_INDEX``), the part of the future a plan covers, that the metric labels and that the row's
instruction describes: a turn is carried out when the heading has changed by >= 0.7 rad at +4 s (the
annotator calls 0.6 a turn), "go straight" when the front bumper has crossed the stop line by +4 s, a stop when
the car stands still by ``STOP_BY`` (+4 s), speed intents when the target speed differs from v0 by the
annotator-independent margin below.
(Before data version 1.1.0 these were judged at +5 s, so a stop at +4.5 s or a turn that only showed in the
5th second was asked for but not visible in the 4 s the plan and the metric see.)
"""

from __future__ import annotations

import numpy as np

from vega_hf.sim import config as C
from vega_hf.sim.expert import FRONT, Plan, PlanContext, Route, frenet_to_global, heading_change, validate
from vega_hf.sim.profiles import (T_FUT, comfortable, idm_rollout, quartic_speed, quintic_lateral, quintic_stop,
                                  standstill)
from vega_hf.sim.traffic import GREEN, allowed_speed

PLAN_INDEX = 40  # +4.0 s in the 0.1 s grid: the end of the plan horizon (8 poses at 2 Hz)
TURN_COMMIT = 0.7  # rad (40 deg) of heading change by +4 s for a turn to count as carried out
STOP_BY = 4.0  # s: a stop intent stands still by then (the end of the plan horizon)
SPEED_MARGIN = 0.8  # m/s beyond max(2, 0.2 v0) for accelerate / decelerate targets
LC_MIN_SPEED = 4.0  # m/s: slower than this the ego does not change lanes


def _speed_delta(v0: float) -> float:
    return max(2.0, 0.2 * v0) + SPEED_MARGIN


class _Obstacles:
    """What an IDM ego sees ahead at step k: the nearest lead on the route, the stop line when the light
    will be red before the ego could clear the connector (and it can still stop), and an optional wait point."""

    def __init__(self, ctx: PlanContext, route: Route, wait: tuple[float, float] | None = None):
        self.ctx, self.route, self.wait = ctx, route, wait
        rear, speed = ctx.leads(route)
        # Plain Python rows per step: the rollout asks 50 times about a handful of agents.
        self.rows = [[(float(r), float(v)) for r, v in zip(rear[:, k], speed[:, k]) if np.isfinite(r)]
                     for k in range(rear.shape[1])] if rear.size else [[] for _ in T_FUT]
        self.stopping: dict[str, bool] = {}

    def __call__(self, k: int, s_rel: float, v: float):
        s_abs = self.route.s0 + s_rel
        front = s_abs + FRONT
        gap, v_obs = np.inf, 0.0
        ahead = [rv for rv in self.rows[k] if rv[0] > front - 2.0]
        if ahead:
            r, v_obs = min(ahead)
            gap = r - front
        for s_in, s_out, group in self.route.signals:
            if front > s_in + 0.3 or self.ctx.signals is None:
                continue
            state, to_red = self.ctx.states[group][k], self.ctx.time_to_red[group][k]
            if state == GREEN and to_red > 15.0:
                self.stopping[group] = False
                break
            d = s_in - 1.0 - front
            clear_time = (s_out + 1.0 + FRONT + 1.2 - front) / max(v, 0.5)
            must_stop = to_red < clear_time + 0.5
            if self.stopping.get(group) or (must_stop and v * v <= 2 * 3.5 * max(d, 0.05)):
                self.stopping[group] = state != GREEN or must_stop
                if d < gap:
                    gap, v_obs = max(d, 0.05), 0.0
            break
        if self.wait is not None and T_FUT[k] < self.wait[1]:
            d = self.wait[0] - front
            if -1.0 < d < gap:
                gap, v_obs = max(d, 0.05), 0.0
        return gap, v_obs


def _idm(ctx: PlanContext, route: Route, v_target: float, headway: float = 1.5, a_max: float = 1.5, wait=None):
    # Routes that share lanes (keep_lane and the turn it takes) give the same rollout: compute it once.
    key = (tuple(route.lane_ids), round(route.s0, 6), v_target, headway, a_max, wait)
    cache = ctx.__dict__.setdefault("_idm_cache", {})
    if key not in cache:
        cache[key] = _idm_rollout(ctx, route, v_target, headway, a_max, wait)
    return cache[key]


def _idm_rollout(ctx: PlanContext, route: Route, v_target: float, headway: float, a_max: float, wait):
    v_allow = allowed_speed(route.path, v_target, decel=1.2)

    s_grid = route.path.s

    def v_des(s_rel):
        return float(np.interp(route.s0 + s_rel, s_grid, v_allow))

    return idm_rollout(ctx.v0, ctx.a0, v_des, _Obstacles(ctx, route, wait), a_max=a_max, headway=headway)


def _first_valid(ctx, intent, route, candidates, accept=None) -> Plan | None:
    for s, v, a, d, d_dot, note, poly in candidates:
        if poly and not comfortable(s, v, a):
            continue
        poses = frenet_to_global(route, s, v, d, d_dot)
        if accept is not None and not accept(poses, s):
            continue
        if validate(ctx, route, poses, v, s) is None:
            return Plan(intent, route, poses, v, a, note)
    return None


def _idm_candidates(ctx, route, v_target, waits=()):
    for headway, a_max in ((1.5, 1.5), (2.0, 1.0)):
        yield (*_idm(ctx, route, v_target, headway, a_max), None, None, "idm", False)
    for wait in waits:
        yield (*_idm(ctx, route, v_target, 1.5, 1.5, wait), None, None, f"yield{wait[1]:.0f}", False)


def plan_keep_lane(ctx: PlanContext, routes) -> Plan | None:
    return _first_valid(ctx, C.KEEP_LANE, routes["default"], _idm_candidates(ctx, routes["default"], ctx.v_lim))


def plan_follow(ctx: PlanContext, routes) -> Plan | None:
    route = routes["default"]
    rear, speed = ctx.leads(route)
    if not rear.size:
        return None
    gap0 = rear[:, 0] - (route.s0 + FRONT)
    if not ((gap0 > 0) & (gap0 < max(50.0, 3.0 * ctx.v0)) & (speed[:, 0] > 1.0)).any():
        return None
    cands = ((*_idm(ctx, route, ctx.v_lim + 1.0, h, a), None, None, "follow", False)
             for h, a in ((1.2, 1.8), (1.6, 1.5)))
    return _first_valid(ctx, C.FOLLOW_LEAD, route, cands)


def _speed_candidates(ctx, targets, durations):
    for v1 in targets:
        for T in durations:
            yield (*quartic_speed(ctx.v0, ctx.a0, v1, T), None, None, f"v{v1:.1f}", True)


def plan_accelerate(ctx: PlanContext, routes) -> Plan | None:
    dv = _speed_delta(ctx.v0)
    cap = ctx.v_lim + 1.5
    targets = [v for v in (ctx.v0 + dv + 2.0, ctx.v0 + dv + 1.0, ctx.v0 + dv) if v <= cap]
    return _first_valid(ctx, C.ACCELERATE, routes["default"], _speed_candidates(ctx, targets, (3.0, 4.0, 2.5)))


def plan_decelerate(ctx: PlanContext, routes) -> Plan | None:
    dv = _speed_delta(ctx.v0)
    targets = [v for v in (ctx.v0 - dv - 1.0, ctx.v0 - dv) if v >= 1.5]
    return _first_valid(ctx, C.DECELERATE, routes["default"], _speed_candidates(ctx, targets, (3.0, 2.5, 4.0)))


def _stop_targets(ctx: PlanContext, route: Route) -> list[tuple[float, str]]:
    v0, base = ctx.v0, route.s0 + FRONT
    line = next(((s_in, g) for s_in, _, g in route.signals if s_in > base + 0.5), None)
    comfort = [(v0 * v0 / (2 * b) + 0.5, "request") for b in (2.0, 2.5, 1.5, 3.0)]
    out = []
    if line is not None:
        d_line = line[0] - 1.0 - base
        red_ahead = ctx.signals is not None and (ctx.signals.state(line[1], T_FUT) != GREEN).any()
        if v0 * v0 / (2 * 3.0) <= d_line <= v0 * v0 / (2 * 0.8) + 15.0:
            out.append((d_line, "stop_line"))
        if not red_ahead:
            out = out[::-1]
    rear, _ = ctx.leads(route)
    if rear.size:
        end = rear[:, -1][rear[:, -1] > base]
        if end.size:
            out.insert(0 if not out else 1, (float(end.min() - base - 3.5), "behind_lead"))
    return out + comfort


def plan_stop(ctx: PlanContext, routes) -> Plan | None:
    route = routes["default"]
    if ctx.v0 < 0.5:
        s, v, a = standstill()
        return _first_valid(ctx, C.STOP, route, [(s, v, a, None, None, "stay", False)])

    # Never come to rest inside an intersection: the whole body must be before the line or past the exit.
    blocked = [(a - 0.5, b + FRONT + 1.2) for a, b, _ in route.signals]
    blocked += [(a - 0.5, b + FRONT + 1.2) for lane, (_, a, b) in zip(route.lanes, route.path.spans)
                if lane.is_connector and lane.signal is None]

    def cands():
        for dist, note in _stop_targets(ctx, route):
            front = route.s0 + FRONT + dist
            if dist < 0.5 or any(a < front < b for a, b in blocked):
                continue
            t_ref = 1.15 * 2.0 * dist / max(ctx.v0, 0.5)  # a little longer than a constant-deceleration stop
            for T in sorted(np.arange(1.5, STOP_BY + 0.01, 0.5), key=lambda T: abs(T - t_ref))[:4]:
                yield (*quintic_stop(ctx.v0, ctx.a0, dist, float(T)), None, None, note, True)

    return _first_valid(ctx, C.STOP, route, cands())


def _plan_turn(ctx: PlanContext, routes, turn: str, intent: str) -> Plan | None:
    route = routes.get(turn)
    if route is None:
        return None
    line = next((s_in for s_in, _, _ in route.signals if s_in > route.s0 + FRONT - 0.5), None)
    wait_at = (line - 1.0) if line is not None else route.s0 + FRONT + 1.0
    waits = [(wait_at, t) for t in (1.0, 2.0, 3.0)]
    if turn == "straight":
        s_in = next((a for a, _, _ in route.signals), None)
        entry = s_in if s_in is not None else route.lane_end

        def accept(poses, s):
            crossed = route.s0 + s[PLAN_INDEX] + FRONT > entry + 1.0
            straight = max(abs(heading_change(poses[: PLAN_INDEX + 1])), abs(heading_change(poses))) < 0.3
            return crossed and straight
    else:
        sign = 1.0 if turn == "left" else -1.0

        def accept(poses, s):
            return sign * heading_change(poses[: PLAN_INDEX + 1]) >= TURN_COMMIT
    return _first_valid(ctx, intent, route, _idm_candidates(ctx, route, ctx.v_lim, waits), accept)


def plan_turn_left(ctx, routes):
    return _plan_turn(ctx, routes, "left", C.TURN_LEFT)


def plan_turn_right(ctx, routes):
    return _plan_turn(ctx, routes, "right", C.TURN_RIGHT)


def plan_go_straight(ctx, routes):
    return _plan_turn(ctx, routes, "straight", C.GO_STRAIGHT)


def _lateral_plan(ctx, routes, side: str, intent: str, long_candidates) -> Plan | None:
    base = routes["default"]
    target = routes.get("lane_" + side)
    if target is None or ctx.v0 < LC_MIN_SPEED:
        return None
    width = target.lanes[0].width
    d1 = width if side == "left" else -width

    def cands():
        for s, v, a, _, _, note, _ in long_candidates:
            if not comfortable(s, v, a):
                continue
            for T in (3.0, 3.5, 4.0, 4.5, 2.5):
                k = int(round(T / 0.1))
                if base.s0 + s[min(k, len(s) - 1)] + FRONT > base.lane_end - 5.0:
                    continue
                d, d_dot = quintic_lateral(0.0, d1, T)
                yield s, v, a, d, d_dot, f"{note}_lat{T:.1f}", False

    plan = _first_valid(ctx, intent, base, cands())
    if plan is not None:
        plan.route = target  # exported route: the lane the ego ends up in
    return plan


def plan_change_lane(ctx, routes, side: str) -> Plan | None:
    v_keep = max(ctx.v0 + 0.5 * ctx.a0, 0.0)
    targets = [v_keep, v_keep - 1.5, min(v_keep + 1.5, ctx.v_lim + 1.0)]
    intent = C.CHANGE_LANE_LEFT if side == "left" else C.CHANGE_LANE_RIGHT
    return _lateral_plan(ctx, routes, side, intent, _speed_candidates(ctx, targets, (2.0, 3.0)))


def plan_overtake(ctx: PlanContext, routes) -> Plan | None:
    route = routes["default"]
    rear, speed = ctx.leads(route)
    if not rear.size:
        return None
    gap0 = rear[:, 0] - (route.s0 + FRONT)
    slow = (gap0 > 0) & (gap0 < 50.0) & (speed[:, 0] <= min(ctx.v0 + 1.0, ctx.v_lim - 2.0))
    if not slow.any():
        return None
    dv = _speed_delta(ctx.v0)
    targets = [v for v in (ctx.v0 + dv + 1.5, ctx.v0 + dv + 0.5) if v <= ctx.v_lim + 1.5]
    return _lateral_plan(ctx, routes, "left", C.OVERTAKE, _speed_candidates(ctx, targets, (3.0, 4.0)))


PLANNERS = {
    C.KEEP_LANE: plan_keep_lane,
    C.ACCELERATE: plan_accelerate,
    C.DECELERATE: plan_decelerate,
    C.STOP: plan_stop,
    C.TURN_LEFT: plan_turn_left,
    C.TURN_RIGHT: plan_turn_right,
    C.GO_STRAIGHT: plan_go_straight,
    C.CHANGE_LANE_LEFT: lambda ctx, routes: plan_change_lane(ctx, routes, "left"),
    C.CHANGE_LANE_RIGHT: lambda ctx, routes: plan_change_lane(ctx, routes, "right"),
    C.FOLLOW_LEAD: plan_follow,
    C.OVERTAKE: plan_overtake,
}


def plan_intents(ctx: PlanContext, routes, intents) -> dict[str, Plan]:
    """Expert plans of every feasible intent among ``intents`` (in the order given)."""
    plans = {}
    for intent in intents:
        plan = PLANNERS[intent](ctx, routes)
        if plan is not None:
            plans[intent] = plan
    return plans
