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


def points_in_polygons(points, polygons):
    """Even-odd membership of many points in several simple polygons: the project's one point-in-polygon test.

    A point is inside when a ray from it towards +x crosses an odd number of edges; an edge (y0 -> y1) counts
    for a point at height py when ``min(y0, y1) <= py < max(y0, y1)`` and the point lies left of the edge's x
    at py. Points exactly on an edge may go either way; NaN points are outside. Each edge is tested only
    against the points whose y lies in its y-range (the only ones its ray can cross).

    The points are sorted by y once; every (edge, point-in-band) pair of every polygon is evaluated in one
    vectorised pass and the crossings are counted per (point, polygon). The cost follows the number of such
    pairs instead of points x vertices, which matters for long, finely sampled lane and road polygons.

    Args:
        points: (..., 2).
        polygons: list of L (K_l, 2) vertex arrays (not closed); one polygon: ``[polygon]`` and ``[..., 0]``.
    Returns:
        (..., L) bool.
    """
    points = np.asarray(points, dtype=np.float64)
    pts = points.reshape(-1, 2)
    n, n_poly = len(pts), len(polygons)
    if n == 0 or n_poly == 0:
        return np.zeros(points.shape[:-1] + (n_poly,), dtype=bool)
    polys = [np.asarray(p, dtype=np.float64) for p in polygons]
    x0 = np.concatenate([p[:, 0] for p in polys])
    y0 = np.concatenate([p[:, 1] for p in polys])
    x1 = np.concatenate([np.roll(p[:, 0], -1) for p in polys])
    y1 = np.concatenate([np.roll(p[:, 1], -1) for p in polys])
    poly_of = np.repeat(np.arange(n_poly), [len(p) for p in polys])
    order = np.argsort(pts[:, 1], kind="stable")
    ys = pts[order, 1]
    # (y0 > py) != (y1 > py)  <=>  min(y0, y1) <= py < max(y0, y1)
    lo = np.searchsorted(ys, np.minimum(y0, y1), side="left")
    hi = np.searchsorted(ys, np.maximum(y0, y1), side="left")
    cnt = hi - lo
    edge = np.repeat(np.arange(len(x0)), cnt)
    offset = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    pidx = order[lo[edge] + offset]
    px, py = pts[pidx, 0], pts[pidx, 1]
    x_at = x0[edge] + (py - y0[edge]) * (x1[edge] - x0[edge]) / (y1[edge] - y0[edge])
    cross = px < x_at
    counts = np.bincount(pidx[cross] * n_poly + poly_of[edge[cross]], minlength=n * n_poly)
    return (counts.reshape(n, n_poly) % 2 == 1).reshape(points.shape[:-1] + (n_poly,))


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


# --- Added for the PDM scorer (eval helper): bounding-box prefiltered tests over many boxes. ---


def polygon_bounds(polygon):
    """(K, 2) polygon -> (4,) axis-aligned bounds (xmin, ymin, xmax, ymax)."""
    poly = np.asarray(polygon, dtype=np.float64)
    return np.concatenate([poly.min(0), poly.max(0)])


def segments_intersect(a0, a1, b0, b1):
    """Whether segments a0-a1 and b0-b1 intersect (touching and collinear overlap count). All (..., 2)."""
    a0, a1, b0, b1 = (np.asarray(v, dtype=np.float64) for v in (a0, a1, b0, b1))

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

    def on_segment(p, q, r):  # r collinear with p-q: inside its bounding box?
        return ((np.minimum(p[..., 0], q[..., 0]) <= r[..., 0]) & (r[..., 0] <= np.maximum(p[..., 0], q[..., 0]))
                & (np.minimum(p[..., 1], q[..., 1]) <= r[..., 1]) & (r[..., 1] <= np.maximum(p[..., 1], q[..., 1])))

    d1, d2 = orient(b0, b1, a0), orient(b0, b1, a1)
    d3, d4 = orient(a0, a1, b0), orient(a0, a1, b1)
    proper = (((d1 > 0) & (d2 < 0)) | ((d1 < 0) & (d2 > 0))) & (((d3 > 0) & (d4 < 0)) | ((d3 < 0) & (d4 > 0)))
    touch = ((d1 == 0) & on_segment(b0, b1, a0)) | ((d2 == 0) & on_segment(b0, b1, a1)) \
        | ((d3 == 0) & on_segment(a0, a1, b0)) | ((d4 == 0) & on_segment(a0, a1, b1))
    return proper | touch


def convex_polygons_intersect_polygon(convex, polygon):
    """Whether convex polygons (e.g. oriented boxes) intersect one simple, possibly non-convex polygon.

    True when a vertex of one lies inside the other or two edges cross (shapely's ``intersects``, up to
    exact-boundary ties). Only convex polygons whose bounding box meets the polygon's are tested.

    Args:
        convex: (..., K, 2) vertices in order.
        polygon: (M, 2) vertices.
    Returns:
        (...,) bool.
    """
    convex = np.asarray(convex, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    lead = convex.shape[:-2]
    flat = convex.reshape((-1,) + convex.shape[-2:])
    out = np.zeros(flat.shape[0], dtype=bool)
    b = polygon_bounds(poly)
    lo, hi = flat.min(1), flat.max(1)
    cand = np.flatnonzero((lo[:, 0] <= b[2]) & (hi[:, 0] >= b[0]) & (lo[:, 1] <= b[3]) & (hi[:, 1] >= b[1]))
    if cand.size == 0:
        return out.reshape(lead)
    c = flat[cand]  # (N, K, 2)
    hit = points_in_polygons(c, [poly])[..., 0].any(-1)
    # Polygon vertices inside a convex polygon: on the left of (or on) every counter-clockwise edge.
    edges = np.roll(c, -1, axis=1) - c  # (N, K, 2)
    rel = poly[None, None, :, :] - c[:, :, None, :]  # (N, K, M, 2)
    cross = edges[:, :, None, 0] * rel[..., 1] - edges[:, :, None, 1] * rel[..., 0]
    hit |= ((cross >= 0).all(1) | (cross <= 0).all(1)).any(-1)
    # Edge crossings.
    a0, a1 = c[:, :, None, :], np.roll(c, -1, axis=1)[:, :, None, :]
    p0, p1 = poly[None, None, :, :], np.roll(poly, -1, axis=0)[None, None, :, :]
    hit |= segments_intersect(a0, a1, p0, p1).any((-1, -2))
    out[cand] = hit
    return out.reshape(lead)


def _rectangle_frame(rect):
    """(..., 4, 2) rectangle (FL, RL, RR, FR order or any order with 0-1 and 0-3 edges) -> centre, axes, halves."""
    center = rect.mean(-2)
    u = rect[..., 0, :] - rect[..., 1, :]  # along the length
    v = rect[..., 0, :] - rect[..., 3, :]  # along the width
    lu = np.linalg.norm(u, axis=-1)
    lv = np.linalg.norm(v, axis=-1)
    return center, u / np.maximum(lu, 1e-12)[..., None], v / np.maximum(lv, 1e-12)[..., None], lu / 2, lv / 2


def rectangles_overlap(a, b):
    """Separating-axis test specialised to rectangles (oriented boxes), touching counts as overlap.

    Same answers as :func:`convex_polygons_overlap` on rectangles with 4 axes instead of 8 and no
    vertex projections. Vertices in order (e.g. :func:`oriented_box_corners`).

    Args:
        a: (..., 4, 2), b: (..., 4, 2), broadcastable.
    Returns:
        (...,) bool.
    """
    ca, ua, va, hua, hva = _rectangle_frame(np.asarray(a, dtype=np.float64))
    cb, ub, vb, hub, hvb = _rectangle_frame(np.asarray(b, dtype=np.float64))
    d = cb - ca
    dot = lambda x, y: (x * y).sum(-1)  # noqa: E731
    separated = np.zeros(np.broadcast_shapes(d.shape[:-1], ub.shape[:-1]), dtype=bool)
    for axis in (ua, va, ub, vb):
        ra = hua * np.abs(dot(ua, axis)) + hva * np.abs(dot(va, axis))
        rb = hub * np.abs(dot(ub, axis)) + hvb * np.abs(dot(vb, axis))
        separated |= np.abs(dot(d, axis)) > ra + rb + 1e-9
    return ~separated


def segment_rectangle_overlap(p0, p1, rect):
    """Whether segments p0-p1 (..., 2) touch rectangles (..., 4, 2) (separating axes: the rectangle's two and
    the segment's normal)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    c, u, v, hu, hv = _rectangle_frame(np.asarray(rect, dtype=np.float64))
    mid, half = (p0 + p1) / 2, (p1 - p0) / 2
    d = mid - c
    dot = lambda x, y: (x * y).sum(-1)  # noqa: E731
    separated = np.abs(dot(d, u)) > hu + np.abs(dot(half, u)) + 1e-9
    separated |= np.abs(dot(d, v)) > hv + np.abs(dot(half, v)) + 1e-9
    normal = np.stack([-half[..., 1], half[..., 0]], -1)
    normal = normal / np.maximum(np.linalg.norm(normal, axis=-1), 1e-12)[..., None]
    separated |= np.abs(dot(d, normal)) > hu * np.abs(dot(u, normal)) + hv * np.abs(dot(v, normal)) + 1e-9
    return ~separated
