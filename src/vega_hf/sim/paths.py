"""Polylines with arclength: the centerline / route representation used by the world and the planner.

All in the sim's global frame (metres, radians). A :class:`Path` is sampled densely (about 1 m) so that
linear interpolation of position, heading and curvature is accurate; exported geometry is simplified.
"""

from __future__ import annotations

import numpy as np

from vega_hf.utils.poses import wrap_angle


def resample(xy: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """(M, 2) polyline -> (K, 2) points evenly spaced by about ``spacing`` along its arclength."""
    xy = np.asarray(xy, dtype=np.float64)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=-1)
    keep = np.concatenate([[True], seg > 1e-9])
    xy = xy[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=-1))])
    n = max(int(np.ceil(s[-1] / spacing)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], -1)


def headings(xy: np.ndarray) -> np.ndarray:
    """(M, 2) -> (M,) tangent headings (central differences, one-sided at the ends)."""
    d = np.gradient(xy, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def normals(xy: np.ndarray) -> np.ndarray:
    """(M, 2) unit left normals of a polyline."""
    h = headings(xy)
    return np.stack([-np.sin(h), np.cos(h)], -1)


def offset(xy: np.ndarray, d, nrm: np.ndarray | None = None) -> np.ndarray:
    """Offset a polyline sideways by ``d`` metres (positive = left of the direction of travel); ``nrm``
    are its precomputed :func:`normals`."""
    nrm = normals(xy) if nrm is None else nrm
    return xy + np.asarray(d, dtype=np.float64)[..., None] * nrm


def simplify(xy: np.ndarray, tol: float = 0.05) -> np.ndarray:
    """Drop vertices of a dense, smooth polyline while staying within about ``tol`` of it (keeps the ends)."""
    xy = np.asarray(xy, dtype=np.float64)
    return xy[simplify_mask(xy, tol)]


def simplify_mask(xy: np.ndarray, tol: float = 0.05) -> np.ndarray:
    """Boolean mask of the vertices :func:`simplify` keeps.

    A straight polyline keeps its two ends. Otherwise vertices are kept every ``sqrt(8 tol / k_max)`` metres
    (the chord of an arc of curvature k and length L deviates from it by L^2 k / 8), which suits the
    evenly sampled centerlines and boundaries of the world.
    """
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    keep = np.zeros(len(xy), dtype=bool)
    keep[[0, -1]] = True
    if len(xy) <= 2:
        return keep
    ab = xy[-1] - xy[0]
    n = np.hypot(*ab)
    rel = xy - xy[0]
    if n > 1e-9 and np.abs(ab[0] * rel[:, 1] - ab[1] * rel[:, 0]).max() / n <= tol and (rel @ ab).min() >= -tol * n:
        return keep
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=-1)
    turn = np.abs(np.diff(np.unwrap(np.arctan2(*np.diff(xy, axis=0).T[::-1]))))
    k_max = float((turn / np.maximum(seg[1:], 1e-9)).max()) if len(turn) else 0.0
    spacing = max(float(np.median(seg)), 1e-6)
    step = max(1, int(np.sqrt(8 * tol / max(k_max, 1e-9)) / spacing))
    keep[::step] = True
    return keep


def signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def strip_polygon(xy: np.ndarray, left: float, right: float, tol: float = 0.05, nrm=None) -> np.ndarray:
    """Counter-clockwise polygon of the band between lateral offsets ``right`` < ``left`` of a polyline."""
    nrm = normals(xy) if nrm is None else nrm
    lb = simplify(offset(xy, left, nrm), tol)
    rb = simplify(offset(xy, right, nrm), tol)
    poly = np.concatenate([rb, lb[::-1]])
    return poly if signed_area(poly) > 0 else poly[::-1]


def bezier_connector(p0, h0, p3, h3, spacing: float = 1.0) -> np.ndarray:
    """Cubic Bezier from pose (p0, h0) to (p3, h3), resampled at ``spacing``.

    The control points sit on the entry and exit tangents at 0.5523 of the distance to the tangents'
    intersection (a quarter circle when both legs are equal), or at a third of the chord when the tangents
    are parallel (straight connectors).
    """
    p0, p3 = np.asarray(p0, float), np.asarray(p3, float)
    t0 = np.array([np.cos(h0), np.sin(h0)])
    t3 = np.array([np.cos(h3), np.sin(h3)])
    chord = np.linalg.norm(p3 - p0)
    denom = t0[0] * t3[1] - t0[1] * t3[0]
    if abs(denom) < 1e-6:
        l0 = l3 = chord / 3.0
    else:  # p0 + a t0 = p3 - b t3
        rhs = p3 - p0
        a = (rhs[0] * t3[1] - rhs[1] * t3[0]) / denom
        b = (t0[0] * rhs[1] - t0[1] * rhs[0]) / denom
        l0, l3 = 0.5523 * abs(a), 0.5523 * abs(b)
    p1, p2 = p0 + l0 * t0, p3 - l3 * t3
    u = np.linspace(0.0, 1.0, 200)[:, None]
    pts = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u ** 2 * p2 + u ** 3 * p3
    return resample(pts, spacing)


class Path:
    """A dense polyline with arclength ``s``, heading and curvature, plus the lane spans it is made of.

    ``spans`` is a list of ``(lane_id, s_start, s_end)`` in order; ``s`` is metres from the first vertex.
    """

    def __init__(self, xy: np.ndarray, spans: list[tuple[str, float, float]] | None = None):
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
            raise ValueError(f"xy must have shape (M >= 2, 2), got {xy.shape}")
        self.xy = xy
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=-1))])
        self.heading = np.unwrap(headings(xy))
        ds = np.maximum(np.gradient(self.s), 1e-6)
        self.curvature = np.gradient(self.heading) / ds
        self.spans = list(spans or [])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @classmethod
    def from_lanes(cls, lanes: list) -> "Path":
        """Concatenate lane centerlines (objects with ``lane_id`` and ``centerline`` (M, 3)) in order."""
        pts, spans, s0 = [], [], 0.0
        for i, lane in enumerate(lanes):
            c = lane.centerline[:, :2]
            if i > 0:
                c = c[1:] if np.linalg.norm(c[0] - pts[-1][-1]) < 1e-6 else c
            seg = np.concatenate([pts[-1][-1:], c]) if pts else c
            length = float(np.linalg.norm(np.diff(seg, axis=0), axis=-1).sum())
            spans.append((lane.lane_id, s0, s0 + length))
            s0 += length
            pts.append(c)
        return cls(np.concatenate(pts), spans)

    def pose_at(self, s) -> np.ndarray:
        """(...,) arclengths -> (..., 3) poses; beyond the ends the path is extended straight."""
        s = np.asarray(s, dtype=np.float64)
        sc = np.clip(s, 0.0, self.s[-1])
        x = np.interp(sc, self.s, self.xy[:, 0])
        y = np.interp(sc, self.s, self.xy[:, 1])
        h = np.interp(sc, self.s, self.heading)
        extra = s - sc
        return np.stack([x + extra * np.cos(h), y + extra * np.sin(h), wrap_angle(h)], -1)

    def curvature_at(self, s) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self.s, self.curvature)

    def heading_at(self, s) -> np.ndarray:
        """Unwrapped heading (continuous along the path)."""
        return np.interp(np.asarray(s, dtype=np.float64), self.s, self.heading)

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) points -> (s, d): arclength and signed lateral offset (left positive)."""
        from vega_hf.utils.geometry2d import project_to_polyline

        s, d, _ = project_to_polyline(points, self.xy)
        return s, d
