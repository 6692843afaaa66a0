"""The fast geometry the scorer adds to geometry2d equals the plain versions (fast path vs reference)."""

import numpy as np

from vega_hf.utils.geometry2d import (convex_polygons_intersect_polygon, convex_polygons_overlap, oriented_box_corners,
                                      points_in_polygons, rectangles_overlap, segment_rectangle_overlap,
                                      segments_intersect)

RNG = np.random.default_rng(0)


def random_boxes(n, spread=5.0):
    poses = np.c_[RNG.uniform(-spread, spread, (n, 2)), RNG.uniform(-3, 3, n)]
    return oriented_box_corners(poses, RNG.uniform(0.3, 5, n), RNG.uniform(0.3, 2.5, n))


def star(n=40, r0=6.0):
    """A non-convex polygon (wobbly star), counter-clockwise."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = r0 * (1 + 0.35 * np.sin(5 * a))
    return np.stack([r * np.cos(a), r * np.sin(a)], -1)


def plain_even_odd(points, polygon):
    """Reference: every point against every edge of one polygon (the textbook crossing count)."""
    px, py = points[..., 0:1], points[..., 1:2]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    return np.count_nonzero(crosses & (px < x_at), axis=-1) % 2 == 1


def test_banded_point_in_polygons_equals_the_plain_test():
    polys = [star(), star(17, 3.0) + [4.0, 1.0], np.array([[0, 0], [10, 0], [10, 2], [0, 2.0]])]
    pts = RNG.uniform(-8, 12, (20000, 2))
    pts[:40] = np.concatenate(polys)[:40]  # vertices exactly
    pts[40:60, 1] = 2.0  # points on a horizontal edge's line
    pts[60:62] = np.nan  # outside, as in the plain test
    expected = np.stack([plain_even_odd(pts, p) for p in polys], -1)
    assert 0.05 < expected.mean() < 0.95
    np.testing.assert_array_equal(points_in_polygons(pts, polys), expected)
    assert points_in_polygons(pts.reshape(100, 200, 2), polys).shape == (100, 200, 3)
    assert points_in_polygons(pts, []).shape == (20000, 0)
    assert points_in_polygons(np.zeros((0, 2)), polys).shape == (0, 3)


def test_rectangle_and_bumper_tests_equal_general_sat():
    a, b = random_boxes(20000), random_boxes(20000)
    np.testing.assert_array_equal(rectangles_overlap(a, b), convex_polygons_overlap(a, b))
    seg = np.stack([a[:, 0], a[:, 0], a[:, 3], a[:, 3]], 1)  # a degenerate quadrilateral is a segment
    np.testing.assert_array_equal(segment_rectangle_overlap(a[:, 0], a[:, 3], b), convex_polygons_overlap(seg, b))


def test_boxes_against_a_non_convex_polygon():
    poly = star()
    boxes = random_boxes(600, spread=9.0)
    got = convex_polygons_intersect_polygon(boxes, poly)
    # Reference: dense sampling of each box (interior and boundary) against the polygon, plus vertex checks.
    u = np.linspace(0, 1, 15)
    uu, vv = np.meshgrid(u, u)
    c0, c1, c3 = boxes[:, 0], boxes[:, 1], boxes[:, 3]
    samples = (c0[:, None, None] + uu[None, ..., None] * (c1 - c0)[:, None, None]
               + vv[None, ..., None] * (c3 - c0)[:, None, None])
    sampled = plain_even_odd(samples.reshape(len(boxes), -1, 2), poly).any(-1)
    assert (got | ~sampled).all()  # every sampled hit is found
    inside_box = np.stack([convex_polygons_overlap(boxes, np.repeat(np.repeat(v[None, None], 4, 1), len(boxes), 0))
                           for v in poly], -1).any(-1)
    assert (got | ~inside_box).all()
    assert 0.05 < got.mean() < 0.95
    assert (got & ~sampled & ~inside_box).mean() < 0.02  # the rest: thin edge crossings between samples


def test_segments_intersect_cases():
    p = lambda *xy: np.array(xy, dtype=float)  # noqa: E731
    assert segments_intersect(p(0, 0), p(2, 2), p(0, 2), p(2, 0))
    assert segments_intersect(p(0, 0), p(1, 0), p(1, 0), p(2, 0))  # touching end points
    assert segments_intersect(p(0, 0), p(2, 0), p(1, 0), p(3, 0))  # collinear overlap
    assert not segments_intersect(p(0, 0), p(1, 0), p(2, 0), p(3, 0))
    assert not segments_intersect(p(0, 0), p(1, 1), p(0, 1), p(-1, 2))
