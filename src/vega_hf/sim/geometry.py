"""``SceneGeometry``: everything the PDM scorer needs to know about one scene, and nothing else.

It holds the primitives a NAVSIM metric cache holds (navsim.md section 5), so the same scorer runs on sim
scenes (exported by :mod:`vega_hf.sim`) and on NAVSIM scenes whose metric cache was exported.

Conventions:
- Every coordinate is in the **current ego frame at t0** (rear axle, x forward, y left, metres; headings
  CCW radians). Plans are in this frame too, so the scorer needs no global transform.
- Time: object tracks and traffic-light states are sampled at ``dt`` = 0.1 s for ``num_steps`` = 41 states
  (t = 0.0 ... 4.0 s); index 0 is t0.
- Polygons are (K, 2) arrays of vertices, counter-clockwise, not closed (first vertex not repeated).
- Polylines (centerlines, routes) are (K, 2) or (K, 3) arrays ordered in the direction of travel.

Everything converts to plain JSON (``to_json`` / ``from_json``) so a dataset example can carry its geometry
as a string column.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import numpy as np

OBJECT_CATEGORIES = (
    "vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object",
)
# Collisions with these are "static object" hits (NC penalty 0.5); agents (vehicle, pedestrian, bicycle) give 0.
STATIC_CATEGORIES = ("traffic_cone", "barrier", "czone_sign", "generic_object")
AREA_TYPES = ("roadblock", "intersection", "carpark")


@dataclass
class EgoParameters:
    """Ego box relative to the rear axle (nuPlan Pacifica, navsim.md section 3)."""

    width: float = 2.297
    front_length: float = 4.049  # rear axle -> front bumper
    rear_length: float = 1.127  # rear axle -> rear bumper
    wheelbase: float = 3.089


@dataclass
class EgoState:
    """Ego state at t0 in the ego frame: the pose is (0, 0, 0) by construction; dynamics in the ego frame."""

    velocity: tuple[float, float] = (0.0, 0.0)  # (vx, vy) m/s
    acceleration: tuple[float, float] = (0.0, 0.0)  # (ax, ay) m/s^2
    steering_angle: float = 0.0  # rad
    # Past poses at 2 Hz ending with t0 (t = -1.5, -1.0, -0.5, 0.0 s), (4, 3); used by history comfort (HC).
    history_poses: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))
    # Optional logged dynamics (the devkit's ego state at t0). None = the bicycle model's vx tan(steer) / L.
    yaw_rate: float | None = None  # rad/s
    yaw_acceleration: float = 0.0  # rad/s^2
    steering_rate: float = 0.0  # rad/s
    # Optional logged ego states at the times of ``history_poses`` (K, 11) in the scorer's state layout
    # (x, y, heading, vx, vy, ax, ay, steering, steering rate, yaw rate, yaw acceleration); HC then pads with
    # the devkit's interpolation of them instead of dynamics re-estimated from the poses.
    history_states: np.ndarray | None = None
    # Optional t0 timestamp (microseconds): the scorer then reproduces the devkit's integer-microsecond times.
    time_us: int | None = None


@dataclass
class ObjectTrack:
    """One object over the scoring horizon. ``poses[k]`` is the box centre (x, y, heading) at t = k * dt."""

    track_id: str
    category: str  # one of OBJECT_CATEGORIES
    size: tuple[float, float, float]  # (length, width, height) metres
    poses: np.ndarray  # (num_steps, 3); NaN rows where the object is absent
    velocities: np.ndarray  # (num_steps, 2) (vx, vy) in the ego frame at t0, m/s


@dataclass
class MapArea:
    """A drivable area polygon: a roadblock (road section, all lanes of one direction), intersection or car park."""

    area_id: str
    area_type: str  # one of AREA_TYPES
    polygon: np.ndarray  # (K, 2)


@dataclass
class Lane:
    """A lane or lane connector (``is_connector``: inside an intersection, joining two lanes)."""

    lane_id: str
    area_id: str  # the roadblock / intersection it belongs to
    polygon: np.ndarray  # (K, 2)
    centerline: np.ndarray  # (M, 3) (x, y, heading) in the lane's direction of travel
    is_connector: bool = False
    speed_limit: float | None = None  # m/s


@dataclass
class TrafficLight:
    """The light governing one lane connector; ``is_red[k]`` at t = k * dt."""

    lane_id: str
    is_red: np.ndarray  # (num_steps,) bool


@dataclass
class Route:
    """The route the ego should follow for one intent."""

    area_ids: list[str]  # on-route roadblocks and intersections, in order
    lane_ids: list[str]  # on-route lanes and connectors, in order
    centerline: np.ndarray  # (M, 3) progress is measured along this polyline
    # The reference planner's plan (PDM-Closed's role; in the sim: the expert for this intent), (8, 3) poses
    # at 0.5 s in the ego frame. EP is normalised by its progress.
    reference_plan: np.ndarray | None = None
    # PDM-Closed's trajectory at its own sampling, (N, 4) rows (t, x, y, heading), t = 0 first (the devkit
    # samples it at 0.1 s); takes precedence over ``reference_plan``.
    reference_trajectory: np.ndarray | None = None
    # The red-light lane set (the devkit's route_lane_dict: every lane of the route roadblocks); a light counts
    # only on these lanes. None = ``lane_ids``.
    tl_lane_ids: list[str] | None = None


@dataclass
class SceneGeometry:
    """All the map and agent primitives of one scene (see the module docstring for conventions)."""

    token: str
    ego: EgoState
    objects: list[ObjectTrack]
    areas: list[MapArea]
    lanes: list[Lane]
    traffic_lights: list[TrafficLight]
    routes: dict[str, Route]  # intent name -> route; "default" is the route with no instruction
    ego_parameters: EgoParameters = field(default_factory=EgoParameters)
    dt: float = 0.1
    num_steps: int = 41
    # Optional v2 observation (navsim main builds it from the 9 keyframes of its 4 s horizon, v1.1 from 11);
    # None = ``objects`` for both versions.
    objects_v2: list[ObjectTrack] | None = None

    # -- serialisation -------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain-JSON dict (arrays become nested lists, NaN becomes None)."""
        return _to_plain(dataclasses.asdict(self))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict) -> "SceneGeometry":
        ego = d["ego"]
        return cls(
            token=d["token"],
            ego=EgoState(
                velocity=tuple(ego["velocity"]),
                acceleration=tuple(ego["acceleration"]),
                steering_angle=float(ego["steering_angle"]),
                history_poses=_arr(ego["history_poses"]),
                yaw_rate=None if ego.get("yaw_rate") is None else float(ego["yaw_rate"]),
                yaw_acceleration=float(ego.get("yaw_acceleration") or 0.0),
                steering_rate=float(ego.get("steering_rate") or 0.0),
                history_states=None if ego.get("history_states") is None else _arr(ego["history_states"]),
                time_us=None if ego.get("time_us") is None else int(ego["time_us"]),
            ),
            objects=_objects(d["objects"]),
            objects_v2=None if d.get("objects_v2") is None else _objects(d["objects_v2"]),
            areas=[MapArea(a["area_id"], a["area_type"], _arr(a["polygon"])) for a in d["areas"]],
            lanes=[
                Lane(ln["lane_id"], ln["area_id"], _arr(ln["polygon"]), _arr(ln["centerline"]),
                     bool(ln["is_connector"]), ln.get("speed_limit"))
                for ln in d["lanes"]
            ],
            traffic_lights=[TrafficLight(t["lane_id"], np.asarray(t["is_red"], dtype=bool)) for t in d["traffic_lights"]],
            routes={
                k: Route(list(r["area_ids"]), list(r["lane_ids"]), _arr(r["centerline"]),
                         None if r.get("reference_plan") is None else _arr(r["reference_plan"]),
                         None if r.get("reference_trajectory") is None else _arr(r["reference_trajectory"]),
                         None if r.get("tl_lane_ids") is None else [str(v) for v in r["tl_lane_ids"]])
                for k, r in d["routes"].items()
            },
            ego_parameters=EgoParameters(**d.get("ego_parameters", {})),
            dt=float(d.get("dt", 0.1)),
            num_steps=int(d.get("num_steps", 41)),
        )

    @classmethod
    def from_json(cls, s: str) -> "SceneGeometry":
        return cls.from_dict(json.loads(s))


def _objects(items) -> list[ObjectTrack]:
    return [ObjectTrack(o["track_id"], o["category"], tuple(o["size"]), _arr(o["poses"]), _arr(o["velocities"]))
            for o in items]


def _arr(x) -> np.ndarray:
    # None entries are NaN (absent object states).
    return np.array([[np.nan if v is None else v for v in row] for row in x] if x and isinstance(x[0], list)
                    else [np.nan if v is None else v for v in x], dtype=np.float64)


def _to_plain(x):
    if isinstance(x, dict):
        return {k: _to_plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        if x.dtype.kind in "biu" or (x.dtype.kind == "f" and np.isfinite(x).all()):
            # tolist() already gives plain Python numbers here; the element-wise walk (most of to_dict's
            # time) is only needed to turn NaN / inf into None.
            return x.tolist()
        return _to_plain(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
