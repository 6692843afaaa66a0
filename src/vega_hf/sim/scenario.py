"""Sampling one consistent scene: world, lights, the ego's situation and history, other traffic, routes.

The ego's state is chosen at t0 (lane, arclength, speed v0, acceleration a0) and its 2 Hz history is
integrated backwards with constant acceleration (standing still before the start when it was accelerating
from rest), so manoeuvres under way (braking for a light, pulling away, a turn in progress) are in the
history. Agents are specified at t = -1.5 s and simulated forward (:mod:`vega_hf.sim.traffic`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vega_hf.utils.geometry2d import convex_polygons_overlap, oriented_box_corners
from vega_hf.sim import roads
from vega_hf.sim.expert import FRONT, REAR, WIDTH, Route, make_route
from vega_hf.sim.traffic import T0_INDEX, TIMES, Agent, SignalPlan, Tracks, simulate

CAR_PALETTE = [(200, 30, 30), (30, 60, 160), (235, 235, 235), (25, 25, 25), (130, 130, 140), (20, 110, 60),
               (230, 180, 40), (150, 80, 30), (90, 30, 110), (60, 150, 200)]


@dataclass
class EgoSetup:
    lane_ids: list[str]  # default route
    s0: float  # rear axle arclength on the default route at t0
    v0: float
    a0: float
    history: np.ndarray  # (4, 3) global poses, t = -1.5 ... 0
    situation: str
    lead: tuple[float, float, float] | None = None  # (gap, speed, desired speed) of a lead the situation needs


def continue_lanes(world, lane_id: str, rng=None, prefer: str = "straight") -> list:
    """The lane sequence starting at ``lane_id``: at a fork take ``prefer`` if possible, else a random
    (``rng``) or the first successor."""
    lanes = [world.lanes[lane_id]]
    while lanes[-1].successors and len(lanes) < 4:
        succ = [world.lanes[s] for s in lanes[-1].successors]
        pick = [s for s in succ if s.turn == prefer]
        nxt = pick[0] if pick else (succ[int(rng.integers(len(succ)))] if rng is not None else succ[0])
        lanes.append(nxt)
    return lanes


def _vehicle(rng, agent_id: str, kind: str | None = None):
    kind = kind or str(rng.choice(["car", "car", "car", "suv", "van", "truck", "bus"],
                                  p=[0.3, 0.2, 0.15, 0.17, 0.1, 0.05, 0.03]))
    dims = {"car": (4.6, 1.85, 1.45), "suv": (4.9, 2.0, 1.75), "van": (5.6, 2.05, 2.2), "truck": (7.5, 2.4, 3.0),
            "bus": (11.5, 2.55, 3.2)}[kind]
    scale = rng.uniform(0.95, 1.05)
    color = CAR_PALETTE[int(rng.integers(len(CAR_PALETTE)))] if kind != "bus" else (230, 200, 40)
    return Agent(agent_id, "vehicle", (dims[0] * scale, dims[1], dims[2]), color)


def _history(path, s0: float, v0: float, a0: float) -> np.ndarray:
    t = np.array([-1.5, -1.0, -0.5, 0.0])
    if a0 > 1e-6 and v0 < 1.5 * a0:  # accelerating from rest that began at t = -v0 / a0
        t = np.maximum(t, -v0 / a0)
    return path.pose_at(s0 + v0 * t + 0.5 * a0 * t ** 2)


def sample_signals(rng) -> SignalPlan:
    ga, gb = float(rng.uniform(8, 18)), float(rng.uniform(8, 18))
    plan = SignalPlan(ga, gb, 0.0)
    plan.offset = float(rng.uniform(0, plan.cycle))
    return plan


def sample_ego(rng, world, v_lim: float, signals: SignalPlan | None, default_turn: str) -> EgoSetup:
    """Choose the ego lane, route and (v0, a0) at t0 consistent with the light, then integrate its history."""
    lane_id = world.ego_lanes[int(rng.integers(len(world.ego_lanes)))]
    lanes = continue_lanes(world, lane_id, rng, prefer=default_turn)
    lane = world.lanes[lane_id]
    lane_len = float(np.linalg.norm(np.diff(lane.centerline[:, :2], axis=0), axis=-1).sum())
    if world.kind == "road":
        s0 = float(rng.uniform(60, 110))
        u = rng.random()
        lead = None
        if u < 0.08:
            v0, a0, situation = 0.0, 0.0, "standing"
        elif u < 0.2:
            v0, a0, situation = float(rng.uniform(0.5, 4.0)), float(rng.uniform(0.6, 1.5)), "pulling_away"
        elif u < 0.4:  # catching up with or following a slow vehicle (overtake / follow / change lane)
            v_slow = float(rng.uniform(3.0, 0.6 * v_lim))
            v0, a0, situation = v_slow + float(rng.uniform(0.0, 2.0)), float(rng.uniform(-0.6, 0.2)), "behind_slow_car"
            lead = (float(v0 * rng.uniform(1.3, 2.5) + 4.0), v_slow, v_slow)
        else:
            v0, a0, situation = float(v_lim * rng.uniform(0.45, 1.0)), float(rng.uniform(-1.0, 0.8)), "cruise"
    else:
        v0, a0, s0, situation = _junction_situation(rng, lanes, lane_len, v_lim, signals)
    if a0 < 0:  # keep the history speed below the limit
        a0 = max(a0, -(v_lim + 2.0 - v0) / 1.5)
    from vega_hf.sim.paths import Path

    path = Path.from_lanes(lanes)
    return EgoSetup([ln.lane_id for ln in lanes], s0, v0, a0, _history(path, s0, v0, a0), situation,
                    lead if world.kind == "road" else None)


def _junction_situation(rng, lanes, lane_len: float, v_lim: float, signals: SignalPlan):
    """Pick the ego's situation on the W approach and phase the lights to match it (mutates ``signals``).

    Group A's cycle position at t0 is ``tc``: green on [0, green_a), yellow for 3 s, then red until the cycle
    ends. Returns (v0, a0, s0, situation).
    """
    ga, cycle = signals.green_a, signals.cycle
    u = rng.random()
    if u < 0.2 and len(lanes) > 1 and ga > 9.0:
        situation, tc = "in_junction", float(rng.uniform(2.0, ga - 7.0))
        turn = lanes[1].turn
        v0 = float(rng.uniform(3.0, 4.5)) if turn != "straight" else float(v_lim * rng.uniform(0.5, 0.9))
        a0, s0 = 0.0, lane_len + float(rng.uniform(0.5, 4.0))
    elif u < 0.38:
        situation = "waiting_at_line"
        r = float(rng.uniform(0.3, 4.0)) if rng.random() < 0.6 else float(rng.uniform(4.0, cycle - ga - 3.5))
        tc, v0, a0 = cycle - r, 0.0, 0.0
        s0 = lane_len - FRONT - float(rng.uniform(0.8, 2.5))
    elif u < 0.52:
        situation, tc = "braking_for_light", float(rng.uniform(ga, cycle - 3.0))
        d = float(rng.uniform(15, 70))
        v0 = float(min(v_lim, rng.uniform(4.0, np.sqrt(2 * 2.2 * (d - 2)))))
        a0 = float(np.clip(-v0 * v0 / (2 * (d - 1)), -2.5, -0.3))
        s0 = lane_len - FRONT - d
    elif u < 0.63:
        situation, tc = "pulling_away", float(rng.uniform(0.5, 3.0))
        v0, a0 = float(rng.uniform(0.5, 3.0)), float(rng.uniform(0.8, 1.5))
        s0 = lane_len - FRONT - float(rng.uniform(0.5, 3.0)) - v0
    else:
        situation, tc = "approach", float(rng.uniform(0.0, max(ga - 1.0, 0.5)))
        v0 = float(v_lim * rng.uniform(0.5, 1.0))
        a0 = float(rng.uniform(-0.8, 0.6))
        s0 = lane_len - FRONT - float(rng.uniform(2.0, 1.5 * v0 + 8.0))
    signals.offset = tc % cycle
    return v0, a0, s0, situation


def sample_agents(rng, world, v_lim: float, ego: EgoSetup) -> list[Agent]:
    """Leads, neighbours, oncoming and crossing traffic, parked cars and cones (positions at t = -1.5 s)."""
    from vega_hf.sim.paths import Path

    agents: list[Agent] = []
    occupied: dict[str, list[tuple[float, float]]] = {}  # first lane id -> (s at t0, half length)

    def add(lanes, s_t0, v, v_des, kind=None, a_max=1.5, slow_down=None):
        a = _vehicle(rng, f"a{len(agents)}", kind)
        a.slow_down = slow_down
        key = lanes[0].lane_id
        for s_o, half in occupied.get(key, []):
            if abs(s_o - s_t0) < half + a.size[0] / 2 + 4.0 + 0.8 * v:
                return
        path = Path.from_lanes(lanes)
        if not 3.0 < s_t0 < path.length - 3.0:
            return
        a.path, a.v_init, a.v_des, a.a_max = path, v, v_des, a_max
        a.s_init = max(s_t0 - 1.5 * v, 0.0)
        a.stop_lines = [(s0, ln.signal) for ln, (_, s0, _) in zip(lanes, path.spans) if ln.signal is not None]
        occupied.setdefault(key, []).append((s_t0, a.size[0] / 2))
        agents.append(a)

    ego_lane = world.lanes[ego.lane_ids[0]]
    occupied[ego_lane.lane_id] = [(ego.s0 + (FRONT - REAR) / 2, (FRONT + REAR) / 2 + 2.0)]
    # lead vehicle(s) on the ego's route
    lane_len = float(np.linalg.norm(np.diff(ego_lane.centerline[:, :2], axis=0), axis=-1).sum())
    if ego.situation == "braking_for_light" and rng.random() < 0.5:
        # a queue: a car waiting at the red line ahead of the braking ego (it leaves when the light turns green)
        a_len = 4.8
        add([world.lanes[i] for i in ego.lane_ids], lane_len - 1.5 - a_len / 2, 0.0, v_lim, kind="car")
    elif ego.lead is not None:
        gap, v, v_des = ego.lead
        add([world.lanes[i] for i in ego.lane_ids], ego.s0 + FRONT + gap + 2.5, v, v_des, a_max=1.2)
    elif rng.random() < 0.6:
        gap = float(rng.uniform(6.0, 50.0))
        u = rng.random()
        if u < 0.25:
            v, v_des = 0.0, 0.0
        elif u < 0.55:
            v = float(rng.uniform(2.0, 0.6 * v_lim))
            v_des = v
        else:
            v = float(v_lim * rng.uniform(0.6, 1.0))
            v_des = v * float(rng.uniform(1.0, 1.1))
        # Some moving leads slow down or stop during the scene (traffic ahead): the expert has to react.
        slow = (float(rng.uniform(1.5, 3.0)), float(rng.choice([0.0, rng.uniform(0.2, 0.6) * v]))) \
            if v > 3.0 and rng.random() < 0.35 else None
        lead = [world.lanes[i] for i in ego.lane_ids]
        s_center = ego.s0 + FRONT + gap + 2.5
        add(lead, s_center, v, v_des, a_max=1.2, slow_down=slow)
    # neighbours in the same direction, oncoming and crossing traffic
    for lane_id, lane in world.lanes.items():
        if lane.is_connector or lane_id == ego_lane.lane_id:
            continue
        crossing = lane.approach is not None and lane.approach in "NS"
        n = int(rng.choice([0, 1, 1, 2, 2] if crossing else [0, 0, 1, 1, 2]))
        length = float(np.linalg.norm(np.diff(lane.centerline[:, :2], axis=0), axis=-1).sum())
        same_dir = lane.area_id == ego_lane.area_id
        for _ in range(n):
            if same_dir:
                s_t0 = ego.s0 + float(rng.uniform(-40, 60))
            elif crossing:  # crossing traffic mostly near the junction, where it matters
                s_t0 = length - float(rng.uniform(3.0, 60.0))
            else:
                s_t0 = float(rng.uniform(5, length - 5))
            v = float(v_lim * rng.uniform(0.6, 1.0))
            if rng.random() < 0.1:
                v = 0.0
            add(continue_lanes(world, lane_id, rng), s_t0, v, max(v, 0.1) * float(rng.uniform(1.0, 1.1)))
    # parked cars and cones on parking strips
    for pose in world.parking_spots:
        if rng.random() < 0.45:
            a = _vehicle(rng, f"a{len(agents)}", "car")
            a.pose = pose + np.array([0, 0, rng.uniform(-0.03, 0.03)])
            agents.append(a)
        elif rng.random() < 0.04:
            for k in range(3):
                off = np.array([np.cos(pose[2]), np.sin(pose[2])]) * (k * 2.0 - 2.0)
                cone = Agent(f"a{len(agents)}", "traffic_cone", (0.4, 0.4, 0.7), (255, 120, 0),
                             pose=np.array([pose[0] + off[0], pose[1] + off[1], 0.0]))
                agents.append(cone)
    return agents


def ego_history_states(path, ego: EgoSetup) -> np.ndarray:
    """Ego poses at the 0.1 s steps of t = -1.5 ... 0 (16, 3), integrated like the 2 Hz history."""
    t = TIMES[: T0_INDEX + 1]
    if ego.a0 > 1e-6 and ego.v0 < 1.5 * ego.a0:
        t = np.maximum(t, -ego.v0 / ego.a0)
    return path.pose_at(ego.s0 + ego.v0 * t + 0.5 * ego.a0 * t ** 2)


def conflicts(tracks: Tracks, ego_states: np.ndarray) -> set[int]:
    """Indices of agents that overlap the ego history or another agent at any time."""
    bad: set[int] = set()
    n = len(tracks.agents)
    if n == 0:
        return bad
    size = np.array([a.size[:2] for a in tracks.agents])
    ego = oriented_box_corners(ego_states, FRONT + REAR, WIDTH + 0.4, rear=REAR + 0.5)
    hist = tracks.poses[:, : T0_INDEX + 1]
    boxes = oriented_box_corners(hist, size[:, 0:1] + 0.5, size[:, 1:2] + 0.2)
    hit = convex_polygons_overlap(ego[None], boxes).any(-1)
    bad |= set(np.nonzero(hit)[0].tolist())
    step = tracks.poses[:, ::2]  # every 0.2 s is enough between agents
    radius = np.hypot(size[:, 0], size[:, 1]) / 2
    dist = np.linalg.norm(step[:, None, :, :2] - step[None, :, :, :2], axis=-1)  # (n, n, T)
    pairs = np.triu(np.ones((n, n), dtype=bool), 1)[..., None]
    i, j, k = np.nonzero((dist < (radius[:, None] + radius[None, :])[..., None]) & pairs)
    if len(i):
        hit = convex_polygons_overlap(oriented_box_corners(step[i, k], size[i, 0], size[i, 1]),
                                      oriented_box_corners(step[j, k], size[j, 0], size[j, 1]))
        bad |= set(np.maximum(i, j)[hit].tolist())
    return bad


def build_routes(world, ego: EgoSetup) -> dict[str, Route]:
    """The default route, turn routes from the ego's approach lane, and neighbour-lane routes."""
    lanes = [world.lanes[i] for i in ego.lane_ids]
    default = make_route("default", lanes, ego.s0)
    routes = {"default": default}
    first = lanes[0]
    in_junction = ego.s0 > default.path.spans[0][2]
    for conn_id in first.successors:
        conn = world.lanes[conn_id]
        if in_junction and conn_id != lanes[1].lane_id:
            continue
        rl = [first, conn] + continue_lanes(world, conn.successors[0])
        routes[conn.turn] = make_route(conn.turn, rl, ego.s0)
    if not in_junction:
        xy0 = ego.history[-1, :2]
        for side in ("left", "right"):
            nb = getattr(first, side)
            if nb is not None:
                prefer = default.turn or "straight"
                routes["lane_" + side] = make_route("lane_" + side, continue_lanes(world, nb, prefer=prefer), xy0=xy0)
    return routes


def sample_world(rng, cfg):
    u = rng.random()
    if u < cfg.p_intersection:
        world, v_lim = roads.build_intersection_world(rng, cfg, t_junction=False)
    elif u < cfg.p_intersection + cfg.p_t_junction:
        world, v_lim = roads.build_intersection_world(rng, cfg, t_junction=True)
    else:
        world, v_lim = roads.build_road_world(rng, cfg)
    signals = sample_signals(rng) if world.kind != "road" else None
    return world, v_lim, signals


def default_turn(rng, world) -> str:
    if world.kind == "road":
        return "straight"
    options = ["straight"] if "E" in world.arms else []
    if "N" in world.arms:
        options.append("left")
    if "S" in world.arms:
        options.append("right")
    if "straight" in options and rng.random() < 0.5:
        return "straight"
    return str(options[int(rng.integers(len(options)))])


def simulate_clean(agents, signals, ego_states) -> Tracks:
    """Simulate, drop agents that overlap the ego history or each other, and simulate again."""
    for _ in range(3):
        tracks = simulate(agents, signals)
        bad = conflicts(tracks, ego_states)
        if not bad:
            return tracks
        agents = [a for i, a in enumerate(agents) if i not in bad]
    return simulate(agents, signals)
