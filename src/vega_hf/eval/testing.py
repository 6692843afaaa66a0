"""Hand-built ``SceneGeometry`` objects with known PDM answers (tests, docs and the benchmark fallback).

Layout of :func:`straight_road` (ego frame, metres; the ego's rear axle at the origin, heading 0):

    y =  8.75 ┌──────────────────────────────────────────┐
              │  lane_opp  (oncoming, roadblock rb_back)  │  <- x decreasing
    y =  5.25 ├──────────────────────────────────────────┤
              │  lane_1    (same direction, rb_fwd)       │
    y =  1.75 ├──────────────────────────────────────────┤
              │  lane_0    ego lane, route centerline y=0 │  ->
    y = -1.75 └──────────────────────────────────────────┘
             x = -60                                  x = 160

With ``intersection_at`` the forward road is cut by an intersection area from that x over 20 m, crossed by
the on-route connector ``conn_0`` (the ego lane continued), which can carry a traffic light.
"""

from __future__ import annotations

import numpy as np

from ..sim.geometry import EgoState, Lane, MapArea, ObjectTrack, Route, SceneGeometry, TrafficLight

LANE_WIDTH = 3.5
X_MIN, X_MAX = -60.0, 160.0
NUM_STEPS = 41
DT = 0.1


def rectangle(x0, x1, y0, y1) -> np.ndarray:
    """Counter-clockwise (4, 2) rectangle."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def line(x0, x1, y, reverse=False, n=45) -> np.ndarray:
    """(n, 3) straight centerline along x at height y (heading 0, or pi when ``reverse``)."""
    xs = np.linspace(x1, x0, n) if reverse else np.linspace(x0, x1, n)
    return np.stack([xs, np.full(n, y), np.full(n, np.pi if reverse else 0.0)], -1)


def constant_speed_plan(speed: float, y: float = 0.0) -> np.ndarray:
    """(8, 3) plan at constant ``speed`` m/s along x (t = 0.5 ... 4.0 s)."""
    t = np.arange(1, 9) * 0.5
    return np.stack([speed * t, np.full(8, y), np.zeros(8)], -1)


def accelerating_plan(v0: float, accel: float) -> np.ndarray:
    """(8, 3) straight plan with constant acceleration, stopping (not reversing) at v = 0."""
    t = np.arange(1, 9) * 0.5
    if accel < 0:
        t_stop = v0 / -accel
        tt = np.minimum(t, t_stop)
        x = v0 * tt + 0.5 * accel * tt ** 2
    else:
        x = v0 * t + 0.5 * accel * t ** 2
    return np.stack([x, np.zeros(8), np.zeros(8)], -1)


def history_at_speed(speed: float) -> np.ndarray:
    """(4, 3) history poses at t = -1.5 ... 0 s for a car that drove straight at ``speed``."""
    t = np.array([-1.5, -1.0, -0.5, 0.0])
    return np.stack([speed * t, np.zeros(4), np.zeros(4)], -1)


def object_track(track_id, category, x, y, heading=0.0, speed=0.0, size=(4.5, 2.0, 1.6)) -> ObjectTrack:
    """An object moving at constant ``speed`` along its heading, present for all 41 steps."""
    t = np.arange(NUM_STEPS) * DT
    vx, vy = speed * np.cos(heading), speed * np.sin(heading)
    poses = np.stack([x + vx * t, y + vy * t, np.full(NUM_STEPS, heading)], -1)
    return ObjectTrack(track_id, category, tuple(size), poses, np.tile([vx, vy], (NUM_STEPS, 1)))


def straight_road(speed: float = 10.0, objects=(), reference_plan=None, intersection_at: float | None = None,
                  red_light: bool = False, y_shift: float = 0.0, token: str = "straight") -> SceneGeometry:
    """A three-lane straight road (two forward lanes, one oncoming); see the module docstring.

    ``y_shift`` moves the whole map (not the ego or the objects) sideways: -7 puts the ego in the middle of
    the oncoming lane.
    """
    areas = [MapArea("rb_back", "roadblock", rectangle(X_MIN, X_MAX, 5.25, 8.75))]
    lanes = [
        Lane("lane_opp", "rb_back", rectangle(X_MIN, X_MAX, 5.25, 8.75), line(X_MIN, X_MAX, 7.0, reverse=True)),
    ]
    lights = []
    route_areas, route_lanes = [], []
    if intersection_at is None:
        areas.append(MapArea("rb_fwd", "roadblock", rectangle(X_MIN, X_MAX, -1.75, 5.25)))
        lanes += [Lane("lane_0", "rb_fwd", rectangle(X_MIN, X_MAX, -1.75, 1.75), line(X_MIN, X_MAX, 0.0)),
                  Lane("lane_1", "rb_fwd", rectangle(X_MIN, X_MAX, 1.75, 5.25), line(X_MIN, X_MAX, 3.5))]
        route_areas, route_lanes = ["rb_fwd"], ["lane_0"]
    else:
        a, b = intersection_at, intersection_at + 20.0
        areas += [MapArea("rb_fwd", "roadblock", rectangle(X_MIN, a, -1.75, 5.25)),
                  MapArea("int_0", "intersection", rectangle(a, b, -1.75, 5.25)),
                  MapArea("rb_fwd2", "roadblock", rectangle(b, X_MAX, -1.75, 5.25))]
        lanes += [Lane("lane_0", "rb_fwd", rectangle(X_MIN, a, -1.75, 1.75), line(X_MIN, a, 0.0)),
                  Lane("lane_1", "rb_fwd", rectangle(X_MIN, a, 1.75, 5.25), line(X_MIN, a, 3.5)),
                  Lane("conn_0", "int_0", rectangle(a, b, -1.75, 1.75), line(a, b, 0.0), is_connector=True),
                  Lane("lane_2", "rb_fwd2", rectangle(b, X_MAX, -1.75, 1.75), line(b, X_MAX, 0.0))]
        route_areas, route_lanes = ["rb_fwd", "int_0", "rb_fwd2"], ["lane_0", "conn_0", "lane_2"]
        if red_light:
            lights.append(TrafficLight("conn_0", np.ones(NUM_STEPS, dtype=bool)))
    plan = constant_speed_plan(speed) if reference_plan is None else np.asarray(reference_plan, dtype=np.float64)
    route = Route(route_areas, route_lanes, line(X_MIN, X_MAX, 0.0), plan)
    ego = EgoState(velocity=(speed, 0.0), acceleration=(0.0, 0.0), steering_angle=0.0,
                   history_poses=history_at_speed(speed))
    scene = SceneGeometry(token=token, ego=ego, objects=list(objects), areas=areas, lanes=lanes,
                          traffic_lights=lights, routes={"default": route})
    if y_shift:
        for item in scene.areas + scene.lanes:
            item.polygon = item.polygon + [0.0, y_shift]
        for ln in scene.lanes:
            ln.centerline = ln.centerline + [0.0, y_shift, 0.0]
        route.centerline = route.centerline + [0.0, y_shift, 0.0]
    return scene
