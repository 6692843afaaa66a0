"""``ScenePrimitives``: a ``SceneGeometry`` pre-digested once per (scene, intent) for the vectorised scorer.

Mirrors what NAVSIM's metric cache hands its ``PDMScorer`` (navsim.md §5):
- objects as oriented boxes over time (the "observation"), extended past the 41 geometry steps by constant
  velocity from the last state, because v1's TTC looks up to 0.9 s past t = 4 s (the devkit's observation
  holds 5 s of logged boxes; a standalone geometry has 4 s);
- the drivable-area polygons (roadblocks, intersections, car parks) for DAC;
- lane and lane-connector polygons for "in several lanes" and for the on-route test;
- the on-route red-light connectors with their per-step state (TLC);
- the route centerline (EP, LK) and the reference plan (PDM-Closed's role, EP normalisation).

On-route lanes: a lane is on route when its id is in ``route.lane_ids``, or when it is an ordinary lane
(not a connector) of a roadblock in ``route.area_ids``. The devkit's on-route set is every lane of every
on-route roadblock and roadblock connector, so a lane change inside an on-route roadblock is not "oncoming
traffic"; connectors are taken from ``lane_ids`` only because a sim intersection is one area holding the
connectors of every direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..utils.geometry2d import oriented_box_corners
from ..sim.geometry import STATIC_CATEGORIES, Route, SceneGeometry

# The devkit's observation covers the 4 s horizon plus the 1 s TTC look-ahead at 10 Hz.
OBSERVATION_STEPS = 51


@dataclass
class ScenePrimitives:
    """Arrays the metrics read; build with :func:`prepare_scene`. O objects, T observation steps."""

    geometry: SceneGeometry
    intent: str
    route: Route
    obj_corners: np.ndarray  # (O, T, 4, 2), NaN where absent
    obj_centers: np.ndarray  # (O, T, 2)
    obj_radius: np.ndarray  # (O,) half diagonal of the box
    obj_is_agent: np.ndarray  # (O,) vehicle / pedestrian / bicycle (NC penalty 0, may move)
    obj_stopped: np.ndarray  # (O,) static category or first-seen speed <= 0.05 m/s (the devkit's rule)
    area_polygons: list  # DAC: roadblock / intersection / car-park polygons
    intersection_polygons: list
    lane_polygons: list  # lanes and connectors
    lane_on_route: np.ndarray  # (L,) bool
    red_polygons: list  # on-route connectors that have a light
    red_states: np.ndarray  # (R, T) bool, True = red at that step
    centerline: np.ndarray  # (M, 2) route centerline
    reference_plan: np.ndarray | None  # (8, 3)


def _route(geometry: SceneGeometry, intent: str) -> Route:
    if intent not in geometry.routes:
        raise ValueError(f"intent: scene {geometry.token!r} has routes {sorted(geometry.routes)}, got {intent!r}")
    return geometry.routes[intent]


def _extend(values: np.ndarray, rates: np.ndarray | None, steps: int, dt: float) -> np.ndarray:
    """(O, N, C) per-step values -> (O, steps, C), continuing from the last row at constant rate."""
    n = values.shape[1]
    if steps <= n:
        return values[:, :steps]
    extra = np.arange(1, steps - n + 1) * dt  # (E,)
    last = values[:, -1:]
    tail = np.repeat(last, steps - n, axis=1)
    if rates is not None:
        tail = tail + rates[:, -1:, :] * extra[None, :, None]
    return np.concatenate([values, tail], axis=1)


def prepare_scene(geometry: SceneGeometry, intent: str = "default", steps: int = OBSERVATION_STEPS) -> ScenePrimitives:
    """Digest a ``SceneGeometry`` for scoring plans against the route of ``intent``."""
    if not isinstance(geometry, SceneGeometry):
        raise ValueError(f"geometry: expected a SceneGeometry, got {type(geometry).__name__}")
    route = _route(geometry, intent)
    dt = geometry.dt
    corners, centers, radius, is_agent, stopped = [], [], [], [], []
    for obj in geometry.objects:
        poses = np.asarray(obj.poses, dtype=np.float64).reshape(-1, 3)
        vel = np.asarray(obj.velocities, dtype=np.float64).reshape(-1, 2)
        rates = np.concatenate([vel, np.zeros((len(vel), 1))], axis=-1)
        poses = _extend(poses[None], rates[None], steps, dt)[0]
        length, width = float(obj.size[0]), float(obj.size[1])
        corners.append(oriented_box_corners(poses, length, width))
        centers.append(poses[:, :2])
        radius.append(0.5 * np.hypot(length, width))
        agent = obj.category not in STATIC_CATEGORIES
        is_agent.append(agent)
        valid = np.flatnonzero(np.isfinite(vel).all(-1) & np.isfinite(np.asarray(obj.poses)[:, 0]))
        first_speed = float(np.hypot(*vel[valid[0]])) if valid.size else 0.0
        stopped.append((not agent) or first_speed <= 0.05)
    o = len(geometry.objects)
    route_lanes = set(route.lane_ids)
    route_areas = set(route.area_ids)
    lane_on_route = np.array([ln.lane_id in route_lanes or (not ln.is_connector and ln.area_id in route_areas)
                              for ln in geometry.lanes], dtype=bool)
    lanes_by_id = {ln.lane_id: ln for ln in geometry.lanes}
    red_polygons, red_states = [], []
    for light in geometry.traffic_lights:
        lane = lanes_by_id.get(light.lane_id)
        if lane is None or light.lane_id not in route_lanes:
            continue  # the devkit only considers lights on on-route connectors
        is_red = np.asarray(light.is_red, dtype=bool)
        red_polygons.append(np.asarray(lane.polygon, dtype=np.float64))
        red_states.append(_extend(is_red[None, :, None].astype(float), None, steps, dt)[0, :, 0] > 0.5)
    return ScenePrimitives(
        geometry=geometry,
        intent=intent,
        route=route,
        obj_corners=np.stack(corners) if o else np.zeros((0, steps, 4, 2)),
        obj_centers=np.stack(centers) if o else np.zeros((0, steps, 2)),
        obj_radius=np.asarray(radius, dtype=np.float64),
        obj_is_agent=np.asarray(is_agent, dtype=bool),
        obj_stopped=np.asarray(stopped, dtype=bool),
        area_polygons=[np.asarray(a.polygon, dtype=np.float64) for a in geometry.areas],
        intersection_polygons=[np.asarray(a.polygon, dtype=np.float64) for a in geometry.areas
                               if a.area_type == "intersection"],
        lane_polygons=[np.asarray(ln.polygon, dtype=np.float64) for ln in geometry.lanes],
        lane_on_route=lane_on_route,
        red_polygons=red_polygons,
        red_states=np.stack(red_states) if red_states else np.zeros((0, steps), dtype=bool),
        centerline=np.asarray(route.centerline, dtype=np.float64)[:, :2],
        reference_plan=None if route.reference_plan is None else np.asarray(route.reference_plan, dtype=np.float64),
    )
