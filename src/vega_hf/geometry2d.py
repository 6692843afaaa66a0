"""Vectorised 2-D geometry used by the sim (feasibility checks) and the PDM scorer.

All functions are numpy, broadcast over leading axes and take metres / radians. Polygons are (K, 2)
vertex arrays, not closed; polylines are (M, 2+) arrays in the direction of travel.
"""

from __future__ import annotations

import numpy as np


def oriented_box_corners(poses, length, width, rear=None):
    """Corners of oriented boxes, counter-clockwise from front-left.

    Args:
        poses: (..., 3) (x, y, heading) of the reference point.
        length: box length (scalar or broadcastable to poses[..., 0]).
        width: box width.
        rear: distance from the reference point to the rear edge. ``None`` = the reference point is the box
            centre (objects); for the ego pass the rear-axle-to-rear-bumper distance and
            ``length`` = front + rear.
    Returns:
        (..., 4, 2) corners: front-left, rear-left, rear-right, front-right.
    """
    poses = np.asarray(poses, dtype=np.float64)
    length = np.asarray(length, dtype=np.float64)
    width = np.asarray(width, dtype=np.float64)
    rear = length / 2.0 if rear is None else np.asarray(rear, dtype=np.float64)
    front = length - rear
    half_w = width / 2.0
    # Local corner offsets (..., 4) along x (forward) and y (left).
    lx = np.stack(np.broadcast_arrays(front, -rear, -rear, front), -1)
    ly = np.stack(np.broadcast_arrays(half_w, half_w, -half_w, -half_w), -1)
    c, s = np.cos(poses[..., 2:3]), np.sin(poses[..., 2:3])
    x = poses[..., 0:1] + c * lx - s * ly
    y = poses[..., 1:2] + s * lx + c * ly
    return np.stack([x, y], -1)


def points_in_polygon(points, polygon):
    """Even-odd test of points against one simple polygon.

    Args:
        points: (..., 2).
        polygon: (K, 2) vertices.
    Returns:
        (...,) bool, True where the point is inside (points exactly on an edge may go either way).
    """
    points = np.asarray(points, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    px, py = points[..., 0:1], points[..., 1:2]  # (..., 1) against (K,) edges
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    return np.count_nonzero(crosses & (px < x_at), axis=-1) % 2 == 1


def points_in_any_polygon(points, polygons):
    """(..., 2) points against a list of polygons -> (..., len(polygons)) bool membership."""
    points = np.asarray(points, dtype=np.float64)
    if not polygons:
        return np.zeros(points.shape[:-1] + (0,), dtype=bool)
    return np.stack([points_in_polygon(points, p) for p in polygons], -1)


def convex_polygons_overlap(a, b):
    """Separating-axis test for convex polygons with the same vertex count (e.g. oriented boxes).

    Args:
        a: (..., K, 2), b: (..., K, 2) — broadcastable leading axes, vertices in order.
    Returns:
        (...,) bool, True where the interiors (or edges) intersect.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a, b = np.broadcast_arrays(a, b)
    separated = np.zeros(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=-2) - poly
        normals = np.stack([-edges[..., 1], edges[..., 0]], -1)  # (..., K, 2)
        pa = np.einsum("...kd,...jd->...kj", normals, a)  # projections of a's vertices on each normal
        pb = np.einsum("...kd,...jd->...kj", normals, b)
        gap = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
        separated |= gap.any(-1)
    return ~separated


def polyline_arclength(polyline):
    """(M, 2+) polyline -> (M,) cumulative arclength from its first vertex."""
    xy = np.asarray(polyline, dtype=np.float64)[:, :2]
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=-1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def project_to_polyline(points, polyline):
    """Project points onto a polyline.

    Args:
        points: (..., 2).
        polyline: (M, 2+) vertices in the direction of travel, M >= 2.
    Returns:
        (s, d, heading): each (...,). ``s`` is the arclength of the closest point (clamped to the polyline),
        ``d`` the signed lateral offset (positive = left of the direction of travel), ``heading`` the
        polyline direction at that point.
    """
    points = np.asarray(points, dtype=np.float64)
    xy = np.asarray(polyline, dtype=np.float64)[:, :2]
    p0, seg = xy[:-1], np.diff(xy, axis=0)  # (M-1, 2)
    seg_len2 = np.maximum((seg ** 2).sum(-1), 1e-12)
    rel = points[..., None, :] - p0  # (..., M-1, 2)
    u = np.clip((rel * seg).sum(-1) / seg_len2, 0.0, 1.0)
    closest = p0 + u[..., None] * seg
    dist2 = ((points[..., None, :] - closest) ** 2).sum(-1)
    idx = dist2.argmin(-1)
    take = lambda arr: np.take_along_axis(arr, idx[..., None], -1)[..., 0]  # noqa: E731
    s = polyline_arclength(xy)[idx] + take(u) * np.sqrt(seg_len2)[idx]
    seg_i = seg[idx]
    rel_i = points - xy[idx]
    cross = seg_i[..., 0] * rel_i[..., 1] - seg_i[..., 1] * rel_i[..., 0]
    d = np.sign(cross) * np.sqrt(take(dist2))
    return s, d, np.arctan2(seg_i[..., 1], seg_i[..., 0])
