"""Export a scene's world, traffic and expert plans as a :class:`~vega_hf.sim.geometry.SceneGeometry`.

Everything is expressed in the ego frame at t0 and rounded to millimetres (1e-4 rad) so the JSON stays
small; polylines are simplified to 5 cm. Objects and light states cover t = 0 ... 4 s at 0.1 s (41 steps).
Oncoming lanes are those whose roadblock is not on the route and whose direction opposes it (they belong
to the other roadblock of the same road).
"""

from __future__ import annotations

import numpy as np

from vega_hf.utils.poses import global_to_local
from vega_hf.sim.geometry import (EgoState, Lane, MapArea, ObjectTrack, Route, SceneGeometry, TrafficLight)
from vega_hf.sim.paths import simplify_mask
from vega_hf.sim.traffic import RED, T0_INDEX

NUM_STEPS = 41


def _xy(points, origin):
    p = np.asarray(points, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = p[:, 0] - origin[0], p[:, 1] - origin[1]
    return np.round(np.stack([c * dx + s * dy, -s * dx + c * dy], -1), 3)


def _poses(poses, origin):
    out = global_to_local(np.asarray(poses, dtype=np.float64), origin)
    return np.concatenate([np.round(out[:, :2], 3), np.round(out[:, 2:], 4)], -1)


def _polyline(poses, origin, tol=0.05):
    keep = simplify_mask(poses[:, :2], tol)
    return _poses(poses[keep], origin)


def export_geometry(token, world, tracks, signals, routes, plans, default_intent, origin, history, velocity,
                    acceleration, steering) -> SceneGeometry:
    ego = EgoState(tuple(float(v) for v in np.round(velocity, 4)), tuple(float(v) for v in np.round(acceleration, 4)),
                   float(round(steering, 5)), np.round(history, 4))
    objects = []
    sl = slice(T0_INDEX, T0_INDEX + NUM_STEPS)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    for i, agent in enumerate(tracks.agents):
        vel = tracks.velocities[i, sl]
        vel_ego = np.stack([c * vel[:, 0] + s * vel[:, 1], -s * vel[:, 0] + c * vel[:, 1]], -1)
        objects.append(ObjectTrack(agent.agent_id, agent.category, tuple(float(round(v, 3)) for v in agent.size),
                                   _poses(tracks.poses[i, sl], origin), np.round(vel_ego, 3)))
    areas = [MapArea(a.area_id, a.area_type, _xy(a.polygon, origin)) for a in world.areas]
    lanes = [Lane(ln.lane_id, ln.area_id, _xy(ln.polygon, origin), _polyline(ln.centerline, origin),
                  ln.is_connector, float(round(ln.speed_limit, 2))) for ln in world.lanes.values()]
    lights = []
    if signals is not None:
        t = np.round(np.arange(NUM_STEPS) * 0.1, 6)
        for ln in world.lanes.values():
            if ln.signal is not None:
                lights.append(TrafficLight(ln.lane_id, signals.state(ln.signal, t) == RED))
    out_routes = {}
    for intent, plan in plans.items():
        out_routes[intent] = _route(plan, origin)
    out_routes["default"] = _route(plans[default_intent], origin)
    return SceneGeometry(token, ego, objects, areas, lanes, lights, out_routes)


def _route(plan, origin) -> Route:
    route = plan.route
    area_ids = []
    for ln in route.lanes:
        if ln.area_id not in area_ids:
            area_ids.append(ln.area_id)
    start = max(route.s0 - 20.0, 0.0)
    keep = route.path.s >= start
    pts = np.concatenate([route.path.xy[keep], route.path.heading[keep, None]], -1)
    ref = _poses(plan.poses[5:41:5], origin)
    return Route(area_ids, route.lane_ids, _polyline(pts, origin), ref)
