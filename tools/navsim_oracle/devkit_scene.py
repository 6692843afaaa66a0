"""Scene JSON -> the devkit's metric-cache objects, with small stand-ins for the map and the scenario.

Runs inside a devkit virtualenv only (navsim v1.1 or main + nuplan-devkit); never imported by the package or
the tests. Nothing here re-implements a metric: the stand-ins answer the few queries the devkit's own
builders make, and the devkit's own code does the rest:

- ``StandInMap`` answers ``get_proximal_map_objects`` (what ``PDMDrivableMap.from_simulation`` queries:
  roadblocks, roadblock connectors with their ``interior_edges``, intersections, car parks) and
  ``get_map_object``. It returns every object of a layer (hand-made scenes are far smaller than the 100 m
  radius the devkit uses).
- ``StandInScenario`` answers ``database_interval`` (0.5 s, as ``NavSimScenario``),
  ``get_tracked_objects_at_iteration`` (the 2 Hz keyframe annotations as nuPlan ``Agent`` /
  ``StaticObject``) and ``get_traffic_light_status_at_iteration``; the devkit's own
  ``MetricCacheProcessor._interpolate_gt_observation`` turns those into the 10 Hz observation (v1.1: 5 s,
  51 steps; main: 4 s, 41 steps) and, on main, ``_interpolate_traffic_light_status`` /
  ``_build_pdm_observation`` add the red lights of the red-light lane set (``tl_lane_ids``).
- The PDM-Closed reference is an ``InterpolatedTrajectory`` of its 0.1 s poses (the initial ego state first),
  as the metric cache stores PDM-Closed's output; the ego history is an ``InterpolatedTrajectory`` of the 4
  logged ego states (main's ``past_human_trajectory``).
"""

from __future__ import annotations

import numpy as np
from navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import PDMDrivableMap
from navsim.planning.simulation.planner.pdm_planner.utils.pdm_path import PDMPath
from nuplan.common.actor_state.agent import Agent
from nuplan.common.actor_state.ego_state import EgoState
from nuplan.common.actor_state.oriented_box import OrientedBox
from nuplan.common.actor_state.scene_object import SceneObjectMetadata
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
from nuplan.common.actor_state.static_object import StaticObject
from nuplan.common.actor_state.tracked_objects import TrackedObjects
from nuplan.common.actor_state.tracked_objects_types import AGENT_TYPES, TrackedObjectType
from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
from nuplan.common.maps.maps_datatypes import SemanticMapLayer, TrafficLightStatusData, TrafficLightStatusType
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory
from shapely.geometry import Polygon

TYPES = {"vehicle": TrackedObjectType.VEHICLE, "pedestrian": TrackedObjectType.PEDESTRIAN,
         "bicycle": TrackedObjectType.BICYCLE, "traffic_cone": TrackedObjectType.TRAFFIC_CONE,
         "barrier": TrackedObjectType.BARRIER, "czone_sign": TrackedObjectType.CZONE_SIGN,
         "generic_object": TrackedObjectType.GENERIC_OBJECT}
MAP_RADIUS = 100.0


class StandInMapObject:
    """A map object: ``id``, shapely ``polygon``, ``interior_edges`` (lanes of a roadblock)."""

    def __init__(self, id_, polygon, interior_edges=()):
        self.id = str(id_)
        self.polygon = Polygon(polygon)
        self.interior_edges = list(interior_edges)


class StandInMap:
    """The map-api surface the devkit's builders query, from the scene's ``map`` block."""

    map_name = "oracle-stand-in"

    def __init__(self, scene_map):
        def blocks(key):
            return [StandInMapObject(b["id"], b["polygon"],
                                     [StandInMapObject(ln["id"], ln["polygon"]) for ln in b.get("lanes", [])])
                    for b in scene_map[key]]

        self.layers = {
            SemanticMapLayer.ROADBLOCK: blocks("roadblocks"),
            SemanticMapLayer.ROADBLOCK_CONNECTOR: blocks("roadblock_connectors"),
            SemanticMapLayer.INTERSECTION: blocks("intersections"),
            SemanticMapLayer.CARPARK_AREA: blocks("carparks"),
        }
        self.lanes = {ln.id: ln for layer in (SemanticMapLayer.ROADBLOCK, SemanticMapLayer.ROADBLOCK_CONNECTOR)
                      for rb in self.layers[layer] for ln in rb.interior_edges}

    def get_proximal_map_objects(self, point, radius, layers):
        return {layer: list(self.layers.get(layer, [])) for layer in layers}

    def get_map_object(self, object_id, layer):
        for obj in self.layers.get(layer, []):
            if obj.id == str(object_id):
                return obj
        return None


def time_point(scene, t_s):
    """TimePoint at ``t_s`` seconds from the scene's t0 (exact integer microseconds)."""
    return TimePoint(int(scene["t0_us"]) + round(t_s * 1e6))


def ego_state(row, tp):
    """An ``EgoState`` from one ego-history row (rear axle pose global; velocity, acceleration in its frame)."""
    return EgoState.build_from_rear_axle(
        rear_axle_pose=StateSE2(row["x"], row["y"], row["heading"]),
        rear_axle_velocity_2d=StateVector2D(row["vx"], row["vy"]),
        rear_axle_acceleration_2d=StateVector2D(row["ax"], row["ay"]),
        tire_steering_angle=row["steering_angle"],
        time_point=tp,
        vehicle_parameters=get_pacifica_parameters(),
        angular_vel=row["yaw_rate"],
        angular_accel=row["yaw_acceleration"],
    )


def initial_ego_state(scene):
    return ego_state(scene["ego_history"][-1], time_point(scene, 0.0))


def history_trajectory(scene):
    """main's ``past_human_trajectory``: the 4 logged states at -1.5 ... 0 s."""
    return InterpolatedTrajectory([ego_state(r, time_point(scene, r["t"])) for r in scene["ego_history"]])


def pdm_closed_trajectory(scene, ego):
    """PDM-Closed's output as the metric cache holds it: initial state, then its 0.1 s poses."""
    states = [ego]
    for k, pose in enumerate(scene["pdm_closed"], start=1):
        states.append(EgoState.build_from_rear_axle(
            StateSE2(*pose), StateVector2D(0.0, 0.0), StateVector2D(0.0, 0.0), 0.0,
            time_point(scene, 0.1 * k), get_pacifica_parameters()))
    return InterpolatedTrajectory(states)


def tracked_object(obj, tp):
    """One keyframe annotation as a nuPlan tracked object (global box centre, global velocity)."""
    kind = TYPES[obj["type"]]
    box = OrientedBox(StateSE2(obj["x"], obj["y"], obj["heading"]), obj["length"], obj["width"], obj["height"])
    meta = SceneObjectMetadata(tp.time_us, token=f"{obj['token']}@{tp.time_us}", track_id=None,
                               track_token=obj["token"])
    if kind in AGENT_TYPES:
        return Agent(tracked_object_type=kind, oriented_box=box, velocity=StateVector2D(obj["vx"], obj["vy"]),
                     metadata=meta)
    return StaticObject(tracked_object_type=kind, oriented_box=box, metadata=meta)


class StandInScenario:
    """The scenario surface ``MetricCacheProcessor`` reads for objects and traffic lights."""

    database_interval = 0.5

    def __init__(self, scene):
        self.scene = scene

    def get_tracked_objects_at_iteration(self, iteration, future_trajectory_sampling=None):
        frames = self.scene["keyframes"]
        if iteration >= len(frames):
            raise AssertionError(f"Iteration is out of scenario: {iteration}!")
        tp = time_point(self.scene, 0.5 * iteration)
        return DetectionsTracks(TrackedObjects([tracked_object(o, tp) for o in frames[iteration]]))

    def get_traffic_light_status_at_iteration(self, iteration):
        tp = time_point(self.scene, 0.5 * iteration)
        for light in self.scene["traffic_lights"][iteration]:
            status = TrafficLightStatusType.RED if light["red"] else TrafficLightStatusType.GREEN
            yield TrafficLightStatusData(status=status, lane_connector_id=int(light["lane_id"]),
                                         timestamp=tp.time_us)


def drivable_map(scene, ego):
    """``PDMDrivableMap`` built by the devkit's own ``from_simulation`` on the stand-in map."""
    return PDMDrivableMap.from_simulation(StandInMap(scene["map"]), ego, MAP_RADIUS)


def centerline_path(scene):
    return PDMPath([StateSE2(*p) for p in scene["centerline"]])


def red_light_lane_dict(scene):
    """main's ``route_lane_dict`` for traffic lights: lane id -> lane object, for ``tl_lane_ids``."""
    lanes = StandInMap(scene["map"]).lanes
    missing = [i for i in scene["tl_lane_ids"] if i not in lanes]
    if missing:
        raise ValueError(f"tl_lane_ids: {missing} are not lanes of scene {scene['name']!r}")
    return {i: lanes[i] for i in scene["tl_lane_ids"]}


def observation_record(detections_tracks):
    """{token: [[x, y, heading, vx, vy] or None per 10 Hz step]} of an observation's tracks (for the fixture)."""
    steps = len(detections_tracks)
    out = {}
    for k, dt in enumerate(detections_tracks):
        for obj in dt.tracked_objects.tracked_objects:
            rows = out.setdefault(obj.track_token, [None] * steps)
            v = obj.velocity if isinstance(obj, Agent) else StateVector2D(0.0, 0.0)
            rows[k] = [obj.center.x, obj.center.y, obj.center.heading, v.x, v.y, obj.box.length, obj.box.width]
    return out


def check_sample_times(scene):
    """The devkit turns float seconds into ``int(t * 1e6)`` microseconds; make sure every time it samples in
    these scenes lands exactly on the intended microsecond (else a 1 us truncation moves poses by ~1e-5 m).
    Scenes with ``exact_times: false`` opt out on purpose (they test the scorer's ``EgoState.time_us``)."""
    if not scene.get("exact_times", True):
        return
    t0 = TimePoint(int(scene["t0_us"]))
    for start in (t0, TimePoint(t0.time_us - 500_000)):
        for interval, horizon in ((0.1, 4.0), (0.5, 4.0)):
            times_s = np.arange(0.0, horizon + interval, interval) + start.time_s
            got = [int(t * 1e6) for t in times_s]
            want = [start.time_us + round(k * interval * 1e6) for k in range(len(got))]
            if got != want:
                raise ValueError(f"t0_us: {scene['t0_us']} makes the devkit sample {got} instead of {want}")
        plan_times = np.arange(0.0, 4.0, 0.5) + 0.5 + start.time_s
        got = [int(t * 1e6) for t in plan_times]
        want = [start.time_us + 500_000 * (k + 1) for k in range(8)]
        if got != want:
            raise ValueError(f"t0_us: {scene['t0_us']} makes plan time points {got} instead of {want}")
