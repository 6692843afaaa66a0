"""The road network of one scene: roads, lanes, intersections, connectors, markings and roadside dressing.

Everything is in the sim's global frame. Traffic drives on the right. A road is a *spine* polyline (the
centre divider); its forward lanes lie right of the spine in the spine's direction, its backward lanes
left of it travelling the other way. Lane index 0 is the innermost lane (next to the divider), so a
lane's ``left`` neighbour has index - 1. Each travel direction of a road is one roadblock area.

Intersections are axis-aligned in their own frame (centre at the origin): arms W (the ego approaches from
here, travelling +x), E, N, S. The W/E road has ``n_a`` lanes per direction, the N/S road ``n_b``. The
intersection polygon is the rectangle ``|x| <= n_b w + m``, ``|y| <= n_a w + m`` (``m`` = corner margin),
so right-turn connectors are quarter circles of radius ``m + w / 2``. Connectors: straight from every
inbound lane, right turns from the rightmost, left turns from the innermost lane. Signal group "A"
governs the W/E approaches, "B" the N/S ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vega_hf.sim.paths import bezier_connector, headings, normals, offset, resample, strip_polygon

INTERSECTION_ID = "int0"
ARM_ANGLES = {"W": np.pi, "E": 0.0, "N": np.pi / 2, "S": -np.pi / 2}
PARKING_WIDTH = 2.5
SIDEWALK_WIDTH = 3.0


@dataclass
class SimLane:
    lane_id: str
    area_id: str
    centerline: np.ndarray  # (M, 3) dense (about 1 m), direction of travel
    width: float
    polygon: np.ndarray  # (K, 2) counter-clockwise
    speed_limit: float
    is_connector: bool = False
    successors: list[str] = field(default_factory=list)
    left: str | None = None  # same-direction neighbours
    right: str | None = None
    turn: str | None = None  # connectors: "left" / "straight" / "right"
    signal: str | None = None  # connectors: signal group id
    approach: str | None = None  # intersection approach arm of an inbound lane / connector


@dataclass
class SimArea:
    area_id: str
    area_type: str  # "roadblock" | "intersection" | "carpark"
    polygon: np.ndarray


@dataclass
class Paint:
    """A ground polygon drawn by the renderers (markings, sidewalks); not part of the drivable geometry."""

    kind: str  # "white" | "yellow" | "stop_line" | "sidewalk"
    polygon: np.ndarray


@dataclass
class Building:
    pose: np.ndarray  # (3,) centre x, y, heading
    size: tuple[float, float, float]  # length, width, height
    color: tuple[int, int, int]


@dataclass
class LightHead:
    signal: str
    position: np.ndarray  # (3,) x, y, z of the head centre
    facing: float  # heading the lamps face (towards the approaching traffic)
    pole: np.ndarray  # (2,) x, y of the pole foot


@dataclass
class World:
    kind: str  # "road" | "intersection" | "t_junction"
    lanes: dict[str, SimLane] = field(default_factory=dict)
    areas: list[SimArea] = field(default_factory=list)
    paint: list[Paint] = field(default_factory=list)
    buildings: list[Building] = field(default_factory=list)
    light_heads: list[LightHead] = field(default_factory=list)
    parking_spots: list[np.ndarray] = field(default_factory=list)  # (3,) poses of free parking places
    ego_lanes: list[str] = field(default_factory=list)  # lanes the ego may start in (innermost first)
    arms: tuple[str, ...] = ()
    # Paint and buildings only matter for pictures: they are made on demand by decorate(), with their own
    # random stream, so geometry-only generation skips them and stays identical either way.
    _decor: list = field(default_factory=list, repr=False)

    def decorate(self, rng: np.random.Generator) -> "World":
        """Build the paint (markings, sidewalks, stop lines) and the buildings once."""
        todo, self._decor = self._decor, []
        for fn in todo:
            fn(rng)
        return self


def _pose_line(xy: np.ndarray, h: np.ndarray | None = None) -> np.ndarray:
    return np.concatenate([xy, (headings(xy) if h is None else h)[:, None]], -1)


def _line_paint(world: World, xy, off: float, width: float, kind: str, dash: tuple[float, float] | None = None,
                nrm=None):
    """A painted line ``width`` wide at lateral offset ``off`` of polyline ``xy``; dashed if ``dash``=(on, off)."""
    if dash is None:
        world.paint.append(Paint(kind, strip_polygon(xy, off + width / 2, off - width / 2, nrm=nrm)))
        return
    # Dashes are short enough to be straight quads between two points of the offset line.
    line = offset(xy, off, nrm)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=-1))])
    on, gap = dash
    a = np.arange(1.0, s[-1] - on, on + gap)
    if not len(a):
        return
    p0 = np.stack([np.interp(a, s, line[:, 0]), np.interp(a, s, line[:, 1])], -1)
    p1 = np.stack([np.interp(a + on, s, line[:, 0]), np.interp(a + on, s, line[:, 1])], -1)
    t = (p1 - p0) / np.maximum(np.linalg.norm(p1 - p0, axis=-1, keepdims=True), 1e-9)
    n = np.stack([-t[:, 1], t[:, 0]], -1) * (width / 2)
    quads = np.stack([p0 - n, p1 - n, p1 + n, p0 + n], 1)  # counter-clockwise
    world.paint.extend(Paint(kind, q) for q in quads)


def add_road(world: World, road_id: str, spine: np.ndarray, n_fwd: int, n_bwd: int, width: float,
             speed_limit: float, parking: tuple[bool, bool] = (False, False)) -> None:
    """Add the lanes, roadblocks, markings, parking strips and sidewalks of one road along ``spine``."""
    spine = resample(spine, 1.0)
    rev = spine[::-1]
    edges = {}
    for direction, n, base in (("f", n_fwd, spine), ("b", n_bwd, rev)):
        if n == 0:
            continue
        h, nrm = headings(base), normals(base)  # shared by every parallel offset of this side
        area_id = f"{road_id}_{direction}"
        world.areas.append(SimArea(area_id, "roadblock", strip_polygon(base, 0.0, -n * width, nrm=nrm)))
        for i in range(n):
            c = offset(base, -(i + 0.5) * width, nrm)
            lane = SimLane(f"{road_id}_{direction}{i}", area_id, _pose_line(c, h), width,
                           strip_polygon(base, -i * width, -(i + 1) * width, nrm=nrm), speed_limit)
            lane.left = f"{road_id}_{direction}{i - 1}" if i > 0 else None
            lane.right = f"{road_id}_{direction}{i + 1}" if i < n - 1 else None
            world.lanes[lane.lane_id] = lane
        edge = -n * width
        side = 0 if direction == "f" else 1
        if parking[side]:
            world.areas.append(SimArea(f"{road_id}_{direction}_park", "carpark",
                                       strip_polygon(base, edge, edge - PARKING_WIDTH, nrm=nrm)))
            park_line = _pose_line(offset(base, edge - PARKING_WIDTH / 2, nrm), h)
            for a in np.arange(8.0, len(base) - 8.0, 6.5):
                world.parking_spots.append(park_line[int(a)].copy())
        edges[direction] = (n, base, nrm, parking[side])

    def paint(rng):
        for n, base, nrm, park in edges.values():
            for k in range(1, n):
                _line_paint(world, base, -k * width, 0.12, "white", dash=(3.0, 6.0), nrm=nrm)
            edge = -n * width
            _line_paint(world, base, edge + 0.2, 0.15, "white", nrm=nrm)
            edge -= PARKING_WIDTH if park else 0.0
            world.paint.append(Paint("sidewalk", strip_polygon(base, edge, edge - SIDEWALK_WIDTH, nrm=nrm)))
        if n_fwd and n_bwd:
            nrm = normals(spine)
            for off in (0.12, -0.12):
                _line_paint(world, spine, off, 0.1, "yellow", nrm=nrm)

    world._decor.append(paint)


def road_spine(rng: np.random.Generator, speed_limit: float, length: float = 420.0, start=(0.0, 0.0)):
    """A spine of straight and curved pieces with clothoid transitions.

    Curvature is bounded by the speed limit, ``|k| <= 8 * 0.9 / (5 v)^2``, so that a curve entered
    mid-horizon bends a 5 s path by less than 0.9 m from the constant-curvature arc that the rule-based
    lane-change test assumes (see vega_hf.data.instructions).
    """
    k_max = 8 * 0.9 / (5.0 * max(speed_limit, 6.0)) ** 2
    pieces = []  # (length, curvature at end); curvature ramps linearly over each piece
    k = 0.0
    s = 0.0
    while s < length:
        if rng.random() < 0.45:
            target = 0.0
        else:
            target = float(rng.choice([-1, 1]) * rng.uniform(0.35, 1.0) * k_max)
        ramp = 30.0 if target != k else 0.0
        hold = float(rng.uniform(40.0, 140.0))
        if ramp:
            pieces.append((ramp, k, target))
        pieces.append((hold, target, target))
        k = target
        s += ramp + hold
    ks = np.concatenate([np.linspace(a, b, max(int(n), 1), endpoint=False) for n, a, b in pieces])[: int(length)]
    heading = np.concatenate([[0.0], np.cumsum(ks)])
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(heading[:-1]), np.sin(heading[:-1])], -1), 0)])
    return xy + np.asarray(start)


def build_road_world(rng: np.random.Generator, cfg) -> tuple[World, float]:
    """A road section: 1-3 lanes per direction (sometimes one-way), straight and curved. Returns (world, v_lim)."""
    world = World("road")
    width = float(rng.uniform(*cfg.lane_width_range))
    v_lim = float(rng.choice([11.1, 13.9, 16.7, 19.4]))
    n_fwd = int(rng.choice(np.arange(1, cfg.max_lanes + 1)))
    n_bwd = 0 if rng.random() < 0.1 else int(rng.choice(np.arange(1, cfg.max_lanes + 1)))
    spine = road_spine(rng, v_lim)
    park = (bool(rng.random() < cfg.p_parking), bool(n_bwd and rng.random() < cfg.p_parking * 0.6))
    add_road(world, "r0", spine, n_fwd, n_bwd, width, v_lim, park)
    world.ego_lanes = [f"r0_f{i}" for i in range(n_fwd)]
    right = n_fwd * width + PARKING_WIDTH * park[0] + SIDEWALK_WIDTH
    left = n_bwd * width + PARKING_WIDTH * park[1] + SIDEWALK_WIDTH
    world._decor.append(lambda r: _add_buildings(world, r, spine, right, left))
    return world, v_lim


def _add_buildings(world: World, rng, spine, right_clear: float, left_clear: float, skip=None):
    spine = resample(spine, 1.0)
    pose = _pose_line(spine)
    for side, clear in ((-1, right_clear), (1, left_clear)):
        a = float(rng.uniform(0, 10))
        while a < len(spine) - 10:
            length = float(rng.uniform(8, 25))
            depth = float(rng.uniform(6, 14))
            mid = int(min(a + length / 2, len(spine) - 1))
            p = pose[mid]
            lateral = side * (clear + 2.0 + depth / 2 + rng.uniform(0, 4))
            c = p[:2] + lateral * np.array([-np.sin(p[2]), np.cos(p[2])])
            if skip is None or not skip(c, max(length, depth)):
                shade = int(rng.integers(120, 210))
                tint = rng.integers(-20, 21, size=3)
                color = tuple(int(np.clip(shade + t, 60, 235)) for t in tint)
                height = float(rng.uniform(4, 18))
                world.buildings.append(Building(np.array([c[0], c[1], p[2]]), (length, depth, height), color))
            a += length + float(rng.uniform(2, 12))


def build_intersection_world(rng: np.random.Generator, cfg, t_junction: bool) -> tuple[World, float]:
    """A signalised 4-way or T intersection; the ego approaches from the W arm. Returns (world, v_lim)."""
    world = World("t_junction" if t_junction else "intersection")
    width = float(rng.uniform(*cfg.lane_width_range))
    n_a = int(rng.choice(np.arange(1, cfg.max_lanes + 1)))
    n_b = int(rng.choice(np.arange(1, cfg.max_lanes + 1)))
    margin = float(rng.uniform(5.0, 8.0))
    v_lim = float(rng.choice([8.3, 11.1, 13.9]))
    hx, hy = n_b * width + margin, n_a * width + margin
    arms = ["W", "E", "N", "S"]
    if t_junction:
        arms.remove(str(rng.choice(["E", "N", "S"])))
    world.arms = tuple(arms)
    lengths = {"W": 190.0, "E": 130.0, "N": 110.0, "S": 110.0}
    for arm in arms:
        phi = ARM_ANGLES[arm]
        u = np.array([np.cos(phi), np.sin(phi)])
        h = hx if arm in "WE" else hy
        n = n_a if arm in "WE" else n_b
        spine = np.stack([u * h, u * (h + lengths[arm])])
        park = (bool(rng.random() < cfg.p_parking * 0.5), bool(rng.random() < cfg.p_parking * 0.5))
        add_road(world, arm, spine, n, n, width, v_lim, park)
        for i in range(n):  # inbound lanes ("b") end at the intersection boundary
            world.lanes[f"{arm}_b{i}"].approach = arm
    world.areas.append(SimArea(INTERSECTION_ID, "intersection",
                               np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]], dtype=float)))
    _add_connectors(world, arms, n_a, n_b, width, v_lim)
    _add_stop_lines_and_lights(world, arms, n_a, n_b, width, hx, hy)
    world.ego_lanes = [f"W_b{i}" for i in range(n_a)]

    def in_corridor(c, size):  # keep buildings off the cross road near the junction
        return abs(c[0]) < hx + 3.0 + size / 2 and abs(c[1]) < hy + 3.0 + size / 2

    def buildings(r):
        for arm in arms:
            phi = ARM_ANGLES[arm]
            u = np.array([np.cos(phi), np.sin(phi)])
            h = hx if arm in "WE" else hy
            n = n_a if arm in "WE" else n_b
            clear = n * width + PARKING_WIDTH + SIDEWALK_WIDTH
            _add_buildings(world, r, np.stack([u * h, u * (h + lengths[arm])]), clear, clear, skip=in_corridor)

    world._decor.append(buildings)
    return world, v_lim


def _turn_of(a: str, b: str) -> str | None:
    d = (ARM_ANGLES[b] - ARM_ANGLES[a]) % (2 * np.pi)
    return {round(np.pi, 3): "straight", round(np.pi / 2, 3): "right", round(3 * np.pi / 2, 3): "left"}.get(round(d, 3))


def _add_connectors(world: World, arms, n_a, n_b, width, v_lim):
    for a in arms:
        na = n_a if a in "WE" else n_b
        for b in arms:
            if a == b:
                continue
            turn = _turn_of(a, b)
            nb = n_a if b in "WE" else n_b
            pairs = {"straight": [(i, i) for i in range(na)], "right": [(na - 1, nb - 1)], "left": [(0, 0)]}[turn]
            for i, j in pairs:
                src, dst = world.lanes[f"{a}_b{i}"], world.lanes[f"{b}_f{j}"]
                p0, p3 = src.centerline[-1], dst.centerline[0]
                c = bezier_connector(p0[:2], p0[2], p3[:2], p3[2])
                lane_id = f"c_{a}{i}_{b}{j}"
                limit = v_lim if turn == "straight" else min(v_lim, 6.0 if turn == "right" else 8.0)
                world.lanes[lane_id] = SimLane(lane_id, INTERSECTION_ID, _pose_line(c), width,
                                               strip_polygon(c, width / 2, -width / 2), limit, True,
                                               [dst.lane_id], turn=turn, signal="A" if a in "WE" else "B",
                                               approach=a)
                src.successors.append(lane_id)


def _add_stop_lines_and_lights(world: World, arms, n_a, n_b, width, hx, hy):
    for a in arms:
        phi = ARM_ANGLES[a]
        u = np.array([np.cos(phi), np.sin(phi)])
        d = -u  # inbound travel direction
        right = np.array([d[1], -d[0]])
        h = hx if a in "WE" else hy
        n = n_a if a in "WE" else n_b
        base = u * h  # spine point at the boundary
        line = np.stack([base + u * 0.6, base + u * 0.6 + right * n * width])
        world.paint.append(Paint("stop_line", strip_polygon(resample(line, 0.5), 0.3, -0.3)))
        # The head hangs over the far side of the junction, above the lanes' continuation, facing the approach.
        head_xy = d * h + d * 1.0 + right * (n * width / 2)
        pole_xy = d * h + d * 1.0 + right * (n * width + 1.0)
        world.light_heads.append(LightHead("A" if a in "WE" else "B", np.array([head_xy[0], head_xy[1], 5.2]),
                                           float(np.arctan2(u[1], u[0])), pole_xy))
