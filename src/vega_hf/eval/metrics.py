"""PDM sub-metrics on simulated ego states, vectorised over plans (NAVSIM ``PDMScorer``, navsim.md §5).

Every function takes simulated states (P, T, 11) (see :mod:`vega_hf.eval.tracking` for the layout) or the
ego box coordinates derived from them, plus a :class:`~vega_hf.eval.scene.ScenePrimitives`, and returns one
value per plan. Collision-type rules follow the devkit's ``get_collision_type`` exactly: the ego is stopped
at <= 0.05 m/s; static objects and agents first seen at <= 0.05 m/s count as stopped tracks; an object is
behind when the angle between the ego heading and the rear-axle -> object-centre vector exceeds 150 deg and
ahead (TTC) below 30 deg (nuPlan's ``is_agent_ahead`` default; navsim.md's "20 degrees" is not what the
devkit calls).

Collisions are found with a circle broad phase followed by the separating-axis test; only stateful parts
(objects ignored after a not-at-fault contact) loop over time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..utils.geometry2d import (convex_polygons_intersect_polygon, oriented_box_corners,
                                points_in_polygons, project_to_polyline,
                                rectangles_overlap, segment_rectangle_overlap)
from ..sim.geometry import EgoParameters
from .scene import ScenePrimitives
from .tracking import HEADING, VX, VY

EGO_STOPPED_SPEED = 5e-2  # m/s, collision classification
TTC_STOPPED_SPEED = 5e-3  # m/s, TTC skips a standing ego
BEHIND_ANGLE = np.deg2rad(150.0)
AHEAD_ANGLE = np.deg2rad(30.0)
TTC_OFFSETS = (0, 3, 6, 9)  # steps of 0.1 s: the ego box moved ahead by speed x {0, 0.3, 0.6, 0.9} s


@dataclass
class EgoGeometry:
    """Ego boxes of simulated states: corners (P, T, 4, 2) FL, RL, RR, FR; box centres (P, T, 2)."""

    states: np.ndarray
    corners: np.ndarray
    centers: np.ndarray
    radius: float
    speed: np.ndarray  # (P, T)

    @classmethod
    def from_states(cls, states: np.ndarray, params: EgoParameters) -> "EgoGeometry":
        length = params.front_length + params.rear_length
        corners = oriented_box_corners(states[..., :3], length, params.width, rear=params.rear_length)
        offset = length / 2.0 - params.rear_length
        h = states[..., HEADING]
        centers = states[..., :2] + offset * np.stack([np.cos(h), np.sin(h)], -1)
        radius = float(np.hypot(length / 2.0, params.width / 2.0))
        return cls(states, corners, centers, radius, np.hypot(states[..., VX], states[..., VY]))


@dataclass
class EgoAreas:
    """Per plan and step (P, T): in several lanes, off the drivable area, outside every on-route lane."""

    multiple_lanes: np.ndarray
    non_drivable: np.ndarray
    oncoming: np.ndarray
    center_in_intersection: np.ndarray
    rear_axle_in_intersection: np.ndarray


def ego_areas(ego: EgoGeometry, prim: ScenePrimitives) -> EgoAreas:
    """The devkit's ``_calculate_ego_area`` (plus the intersection tests LK and TTC need)."""
    p, t = ego.centers.shape[:2]
    lane_in = points_in_polygons(ego.corners, prim.lane_polygons)  # (P, T, 4, L)
    touched = lane_in.any(-2).sum(-1)  # lanes holding at least one corner
    holds_all = lane_in.all(-2).any(-1) if lane_in.shape[-1] else np.zeros((p, t), dtype=bool)
    area_in = points_in_polygons(ego.corners, prim.area_polygons)  # (P, T, 4, A)
    route_polys = [poly for poly, on in zip(prim.lane_polygons, prim.lane_on_route) if on]
    center_route = points_in_polygons(ego.centers, route_polys).any(-1)
    inter_c = points_in_polygons(ego.centers, prim.intersection_polygons).any(-1)
    inter_r = points_in_polygons(ego.states[..., :2], prim.intersection_polygons).any(-1)
    return EgoAreas(
        multiple_lanes=(touched > 1) & ~holds_all,
        non_drivable=~area_in.any(-1).all(-1),
        oncoming=~center_route,
        center_in_intersection=inter_c,
        rear_axle_in_intersection=inter_r,
    )


def _relative_angle(ego_states: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Angle between the ego heading and rear axle -> point, (N,) from states (N, 11) and points (N, 2).

    The devkit (nuPlan's ``get_agent_relative_angle``) takes the arccos of an unclipped cosine: an object
    exactly on the ego's line can get NaN there when the cosine rounds above 1 in global coordinates, and
    then counts as neither ahead nor behind (TTC ignores it from that contact on). We clip, so it is dead
    ahead; the devkit's outcome depends on the last bit of its global coordinates (golden scene s37).
    """
    rel = points - ego_states[:, :2]
    norm = np.linalg.norm(rel, axis=-1)
    cos = (np.cos(ego_states[:, HEADING]) * rel[:, 0] + np.sin(ego_states[:, HEADING]) * rel[:, 1])
    return np.arccos(np.clip(np.where(norm > 0, cos / np.where(norm > 0, norm, 1.0), 1.0), -1.0, 1.0))


def _near(centers, radius, prim: ScenePrimitives, steps) -> np.ndarray:
    """Broad phase: (P, S, O) whether the ego circle at ``centers`` (P, S, 2) meets each object circle at
    observation ``steps`` (S,). Absent objects (NaN) never meet."""
    d2 = ((centers[:, :, None, :] - prim.obj_centers[None, :, steps].transpose(0, 2, 1, 3)) ** 2).sum(-1)
    return d2 <= (radius + prim.obj_radius[None, None, :]) ** 2


def _groups(keys: np.ndarray):
    """Index arrays of equal consecutive ``keys`` (already sorted): yields (key, indices)."""
    if keys.size == 0:
        return
    cuts = np.flatnonzero(np.diff(keys)) + 1
    for idx in np.split(np.arange(keys.size), cuts):
        yield keys[idx[0]], idx


def no_at_fault_collision(ego: EgoGeometry, areas: EgoAreas, prim: ScenePrimitives):
    """NC: 1, 0.5 (at-fault hit of a static object) or 0 (of an agent); minimum over the horizon.

    Contacts and their type are computed for every (plan, step, object) at once; only the devkit's
    stateful rule (an object met without fault is ignored from then on) runs step by step.

    Returns:
        (score (P,), index of the first at-fault collision step (P,), inf if none).
    """
    p, t = ego.centers.shape[:2]
    o = len(prim.obj_radius)
    score = np.ones(p)
    first = np.full(p, np.inf)
    if o == 0:
        return score, first
    pi, si, oi = _sorted_nonzero(_near(ego.centers, ego.radius, prim, np.arange(t)))
    boxes, objs = ego.corners[pi, si], prim.obj_corners[oi, si]
    hit = rectangles_overlap(boxes, objs)
    pi, si, oi, boxes, objs = pi[hit], si[hit], oi[hit], boxes[hit], objs[hit]
    stopped_ego = ego.speed[pi, si] <= EGO_STOPPED_SPEED
    behind = _relative_angle(ego.states[pi, si], prim.obj_centers[oi, si]) > BEHIND_ANGLE
    front = segment_rectangle_overlap(boxes[:, 0], boxes[:, 3], objs)  # front bumper: FL -> FR
    lateral_fault = (areas.multiple_lanes | areas.non_drivable)[pi, si]
    at_fault = ~stopped_ego & (prim.obj_stopped[oi] | (~behind & (front | lateral_fault)))
    penalty = np.where(prim.obj_is_agent[oi], 0.0, 0.5)
    ignored = np.zeros((p, o), dtype=bool)  # not-at-fault contacts are ignored afterwards
    for step, idx in _groups(si):
        live = idx[~ignored[pi[idx], oi[idx]]]
        fault = live[at_fault[live]]
        np.minimum.at(score, pi[fault], penalty[fault])
        np.minimum.at(first, pi[fault], float(step))
        calm = live[~at_fault[live]]
        ignored[pi[calm], oi[calm]] = True
    return score, first


def _sorted_nonzero(mask: np.ndarray):
    """Nonzero indices of a (P, T, ..., O) mask as (p, t, ..., o) arrays sorted by t (then p, ..., o)."""
    order = (1, 0) + tuple(range(2, mask.ndim))
    idx = np.nonzero(mask.transpose(order))
    return (idx[1], idx[0]) + idx[2:]


def time_to_collision(ego: EgoGeometry, areas: EgoAreas, prim: ScenePrimitives, last_steps, dt: float):
    """TTC: 0 if the ego box projected ahead at its current speed meets a threatening object, else 1.

    v1 checks steps 0 .. 40 (objects looked up to step 49); v2 stops at 40 - 9 = 31. Both come from one
    pass: the score after step ``s`` is what a run that stops at ``s`` returns. Contacts are computed for all
    (plan, step, offset, object) at once; the devkit's order (step, then offset) only matters for the
    objects it ignores after a harmless contact.

    Args:
        last_steps: the last step to check, one per wanted result (e.g. (40, 31)).
    Returns:
        list of (P,) scores, one per entry of ``last_steps``.
    """
    p = ego.centers.shape[0]
    o = len(prim.obj_radius)
    score = np.ones(p)
    last = max(int(s) for s in last_steps)
    if o == 0:
        return [score.copy() for _ in last_steps]
    h = ego.states[..., HEADING]
    dxy = np.stack([np.cos(h), np.sin(h)], -1) * ego.speed[..., None]  # (P, T, 2) m/s
    wide = areas.multiple_lanes | areas.non_drivable | areas.rear_axle_in_intersection
    moving = ego.speed >= TTC_STOPPED_SPEED  # the devkit skips a standing ego
    steps = np.arange(last + 1)
    offsets = np.asarray(TTC_OFFSETS)
    near = np.stack([_near(ego.centers[:, :last + 1] + dxy[:, :last + 1] * (k * dt), ego.radius, prim, steps + k)
                     for k in offsets], axis=2)  # (P, S, K, O)
    near &= moving[:, :last + 1, None, None]
    pi, si, ki, oi = _sorted_nonzero(near)
    shift = dxy[pi, si] * (offsets[ki] * dt)[:, None]
    obs = si + offsets[ki]
    hit = rectangles_overlap(ego.corners[pi, si] + shift[:, None], prim.obj_corners[oi, obs])
    pi, si, ki, oi, obs = pi[hit], si[hit], ki[hit], oi[hit], obs[hit]
    angle = _relative_angle(ego.states[pi, si], prim.obj_centers[oi, obs])
    threat = (angle < AHEAD_ANGLE) | (wide[pi, si] & (angle <= BEHIND_ANGLE))
    ignored = np.zeros((p, o), dtype=bool)
    snapshots = {}
    pending = sorted({int(s) for s in last_steps})
    order = np.argsort(si * len(offsets) + ki, kind="stable")
    pi, si, oi, threat = pi[order], si[order], oi[order], threat[order]
    keys = si * len(offsets) + ki[order]
    for key, idx in _groups(keys):
        step = int(key) // len(offsets)
        while pending and pending[0] < step:  # every group of the steps up to pending[0] is done
            snapshots[pending.pop(0)] = score.copy()
        live = idx[~ignored[pi[idx], oi[idx]]]
        score[pi[live[threat[live]]]] = 0.0
        calm = live[~threat[live]]
        ignored[pi[calm], oi[calm]] = True
    return [snapshots.get(int(s), score).copy() for s in last_steps]


def drivable_area_compliance(areas: EgoAreas) -> np.ndarray:
    """DAC: 0 if any ego corner leaves every drivable polygon at any step. (P,)"""
    return np.where(areas.non_drivable.any(-1), 0.0, 1.0)


def driving_direction_compliance(ego: EgoGeometry, areas: EgoAreas, dt: float, horizon_s: float = 1.0,
                                 comply: float = 2.0, violate: float = 6.0, exclude=None) -> np.ndarray:
    """DDC: distance the box centre drives outside on-route lanes over any window: < 2 m 1, < 6 m 0.5, else 0.

    The devkit's window at step t sums the displacements of steps max(0, t - 10) .. t (``horizon_s`` / dt + 1
    entries). ``exclude`` (P, T) optionally masks steps (e.g. inside intersections).
    """
    p, t = ego.centers.shape[:2]
    moved = np.zeros((p, t))
    moved[:, 1:] = np.linalg.norm(np.diff(ego.centers, axis=1), axis=-1)
    mask = areas.oncoming if exclude is None else areas.oncoming & ~exclude
    moved[~mask] = 0.0
    horizon = int(horizon_s / dt)
    csum = np.concatenate([np.zeros((p, 1)), np.cumsum(moved, axis=1)], axis=1)
    idx = np.arange(t)
    window = csum[:, idx + 1] - csum[:, np.maximum(0, idx - horizon)]
    worst = window.max(-1)
    return np.where(worst < comply, 1.0, np.where(worst < violate, 0.5, 0.0))


def traffic_light_compliance(ego: EgoGeometry, prim: ScenePrimitives) -> np.ndarray:
    """TLC: 0 if the ego box touches an on-route connector while its light is red. (P,)"""
    p, t = ego.centers.shape[:2]
    ok = np.ones(p)
    for poly, red in zip(prim.red_polygons, prim.red_states):
        red_steps = np.flatnonzero(red[:t])
        if red_steps.size == 0:
            continue
        touch = convex_polygons_intersect_polygon(ego.corners[:, red_steps], poly)  # (P, R)
        ok[touch.any(-1)] = 0.0
    return ok


def _distance_to_centerline(points: np.ndarray, centerline: np.ndarray, chunk: int = 4096):
    """(N, 2) points -> (arclength (N,), unsigned distance (N,)), in chunks to bound memory."""
    s, d = np.empty(len(points)), np.empty(len(points))
    for i in range(0, len(points), chunk):
        s[i:i + chunk], dd, _ = project_to_polyline(points[i:i + chunk], centerline)
        d[i:i + chunk] = np.abs(dd)
    return s, d


def raw_progress(ego: EgoGeometry, prim: ScenePrimitives) -> np.ndarray:
    """Metres of route-centerline progress of the box centre from t0 to the last step, >= 0. (P,)"""
    pts = np.concatenate([ego.centers[:, 0], ego.centers[:, -1]], axis=0)
    s, _ = _distance_to_centerline(pts, prim.centerline)
    p = ego.centers.shape[0]
    return np.clip(s[p:] - s[:p], 0.0, None)


def lane_keeping(ego: EgoGeometry, areas: EgoAreas, prim: ScenePrimitives, dt: float,
                 limit: float = 0.5, window_s: float = 2.0) -> np.ndarray:
    """LK (v2): 0 if the box centre stays > ``limit`` m from the route centerline for ``window_s`` in a row.

    Steps with the centre inside an intersection are skipped (they neither count nor reset the run), as in
    the devkit.
    """
    p, t = ego.centers.shape[:2]
    _, dist = _distance_to_centerline(ego.centers.reshape(-1, 2), prim.centerline)
    exceed = dist.reshape(p, t) > limit
    need = int(np.ceil(window_s / dt - 1e-9))
    run = np.zeros(p, dtype=int)
    failed = np.zeros(p, dtype=bool)
    for step in range(t):
        skip = areas.center_in_intersection[:, step]
        run = np.where(skip, run, np.where(exceed[:, step], run + 1, 0))
        failed |= run >= need
    return np.where(failed, 0.0, 1.0)
