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
connectors of every direction. (For NAVSIM scenes pass the devkit's ``route_lane_ids`` as ``lane_ids``: the
lanes of the route roadblocks are all in it, so the roadblock rule adds nothing.)

Per version (:meth:`ScenePrimitives.for_version`): v1.1 scores ``geometry.objects``; v2 scores
``geometry.objects_v2`` (or ``objects``) without the tracks whose box overlaps the ego box at t0 (navsim
main's ``LogReplayTrafficAgents`` drops them for the whole horizon; v1.1 keeps them and scores the contact).
Red lights count on ``route.tl_lane_ids`` (the devkit's route_lane_dict), or ``lane_ids`` without it. The
reference (PDM-Closed) is ``route.reference_trajectory`` sampled at 0.1 s, or ``reference_plan``
interpolated like an agent plan.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..sim.geometry import STATIC_CATEGORIES, Route, SceneGeometry
from ..utils.geometry2d import oriented_box_corners, rectangles_overlap
from .tracking import interpolate_plan, sample_reference_trajectory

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
    reference_poses: np.ndarray | None = None  # (num_steps, 3) the reference at 0.1 s (tracker input)
    obj_overlap_t0: np.ndarray | None = None  # (O,) box meets the ego box at t0
    version: str = "v1.1"
    _versions: dict = field(default_factory=dict, repr=False, compare=False)

    def for_version(self, version: str, drop_t0_overlaps: bool = True) -> "ScenePrimitives":
        """These primitives with the objects ``version`` ("v1.1" or "v2") scores (see the module docstring)."""
        if version == "v1.1":
            return self
        if version != "v2":
            raise ValueError(f"version: expected 'v1.1' or 'v2', got {version!r}")
        key = bool(drop_t0_overlaps)
        if key not in self._versions:
            base = self
            if self.geometry.objects_v2 is not None:
                arrays = _object_arrays(self.geometry.objects_v2, self.geometry, self.obj_corners.shape[1])
                base = replace(self, **arrays, _versions={})
            keep = ~base.obj_overlap_t0 if drop_t0_overlaps else np.ones(len(base.obj_radius), dtype=bool)
            if not keep.all():
                base = replace(base, obj_corners=base.obj_corners[keep], obj_centers=base.obj_centers[keep],
                               obj_radius=base.obj_radius[keep], obj_is_agent=base.obj_is_agent[keep],
                               obj_stopped=base.obj_stopped[keep], obj_overlap_t0=base.obj_overlap_t0[keep],
                               _versions={})
            self._versions[key] = base if base is self else replace(base, version="v2")
        return self._versions[key]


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


def _object_arrays(objects, geometry: SceneGeometry, steps: int) -> dict:
    """Object boxes over ``steps`` observation steps, extended by constant velocity past their last row."""
    dt = geometry.dt
    corners, centers, radius, is_agent, stopped = [], [], [], [], []
    for obj in objects:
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
        # The devkit classifies a track by its first occurrence (``unique_objects``).
        valid = np.flatnonzero(np.isfinite(vel).all(-1) & np.isfinite(np.asarray(obj.poses)[:, 0]))
        first_speed = float(np.hypot(*vel[valid[0]])) if valid.size else 0.0
        stopped.append((not agent) or first_speed <= 0.05)
    o = len(corners)
    obj_corners = np.stack(corners) if o else np.zeros((0, steps, 4, 2))
    p = geometry.ego_parameters
    ego_box = oriented_box_corners(np.zeros(3), p.front_length + p.rear_length, p.width, rear=p.rear_length)
    present = np.isfinite(obj_corners[:, 0]).all((-1, -2))
    overlap = np.zeros(o, dtype=bool)
    if o:
        overlap[present] = rectangles_overlap(obj_corners[present, 0], ego_box[None])
    return {"obj_corners": obj_corners, "obj_centers": np.stack(centers) if o else np.zeros((0, steps, 2)),
            "obj_radius": np.asarray(radius, dtype=np.float64), "obj_is_agent": np.asarray(is_agent, dtype=bool),
            "obj_stopped": np.asarray(stopped, dtype=bool), "obj_overlap_t0": overlap}


def _reference_poses(route: Route, geometry: SceneGeometry, from_trajectory: bool):
    """The reference's poses at 0.1 s (num_steps, 3), or None without a reference."""
    ego, n, dt = geometry.ego, geometry.num_steps, geometry.dt
    time_us = getattr(ego, "time_us", None)
    if route.reference_trajectory is not None:
        if from_trajectory:
            return sample_reference_trajectory(route.reference_trajectory, dt, n, time_us)
        # The old input: the trajectory cut to 8 poses at 0.5 s, then interpolated like an agent plan.
        plan = sample_reference_trajectory(route.reference_trajectory, 0.5, 9, None)[1:]
        return interpolate_plan(plan, dt=dt, num_steps=n, time_us=time_us)[0]
    if route.reference_plan is not None:
        return interpolate_plan(route.reference_plan, dt=dt, num_steps=n, time_us=time_us)[0]
    return None


def prepare_scene(geometry: SceneGeometry, intent: str = "default", steps: int = OBSERVATION_STEPS, *,
                  use_tl_lane_ids: bool = True, reference_from_trajectory: bool = True) -> ScenePrimitives:
    """Digest a ``SceneGeometry`` for scoring plans against the route of ``intent``.

    Args:
        use_tl_lane_ids: red lights count on ``route.tl_lane_ids`` when the route has them (the devkit);
            False: on ``route.lane_ids`` (the old rule).
        reference_from_trajectory: use ``route.reference_trajectory`` at its own sampling (the devkit);
            False: only its poses at 0.5 s (the old input).
    """
    if not isinstance(geometry, SceneGeometry):
        raise ValueError(f"geometry: expected a SceneGeometry, got {type(geometry).__name__}")
    route = _route(geometry, intent)
    dt = geometry.dt
    objects = _object_arrays(geometry.objects, geometry, steps)
    route_lanes = set(route.lane_ids)
    route_areas = set(route.area_ids)
    lane_on_route = np.array([ln.lane_id in route_lanes or (not ln.is_connector and ln.area_id in route_areas)
                              for ln in geometry.lanes], dtype=bool)
    lanes_by_id = {ln.lane_id: ln for ln in geometry.lanes}
    tl_lanes = set(route.tl_lane_ids) if use_tl_lane_ids and route.tl_lane_ids is not None else route_lanes
    red_polygons, red_states = [], []
    for light in geometry.traffic_lights:
        lane = lanes_by_id.get(light.lane_id)
        if lane is None or light.lane_id not in tl_lanes:
            continue  # the devkit only considers lights on its route lane set
        is_red = np.asarray(light.is_red, dtype=bool)
        red_polygons.append(np.asarray(lane.polygon, dtype=np.float64))
        red_states.append(_extend(is_red[None, :, None].astype(float), None, steps, dt)[0, :, 0] > 0.5)
    return ScenePrimitives(
        geometry=geometry,
        intent=intent,
        route=route,
        **{k: v for k, v in objects.items() if k != "obj_overlap_t0"},
        area_polygons=[np.asarray(a.polygon, dtype=np.float64) for a in geometry.areas],
        intersection_polygons=[np.asarray(a.polygon, dtype=np.float64) for a in geometry.areas
                               if a.area_type == "intersection"],
        lane_polygons=[np.asarray(ln.polygon, dtype=np.float64) for ln in geometry.lanes],
        lane_on_route=lane_on_route,
        red_polygons=red_polygons,
        red_states=np.stack(red_states) if red_states else np.zeros((0, steps), dtype=bool),
        centerline=np.asarray(route.centerline, dtype=np.float64)[:, :2],
        reference_plan=None if route.reference_plan is None else np.asarray(route.reference_plan, dtype=np.float64),
        reference_poses=_reference_poses(route, geometry, reference_from_trajectory),
        obj_overlap_t0=objects["obj_overlap_t0"],
    )
