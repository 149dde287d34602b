"""Property tests: angle wrapping and two-ray triangulation."""
import math

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from service.estimator.angles import wrap
from service.estimator.triangulation import intersect

angles = st.floats(-1e4, 1e4, allow_nan=False)
coords = st.floats(-500, 500, allow_nan=False)


@given(angles)
def test_wrap_range_and_equivalence(a):
    w = wrap(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.remainder(w - a, 2 * math.pi), 0.0, abs_tol=1e-9)


@given(angles)
def test_wrap_idempotent_and_array_agrees(a):
    w = wrap(a)
    assert wrap(w) == w
    assert math.isclose(float(wrap(np.array([a]))[0]), w, abs_tol=1e-12) or abs(abs(w) - math.pi) < 1e-12


@settings(max_examples=300)
@given(coords, coords, coords, coords, coords, coords)
def test_intersection_recovers_the_point(x1, y1, x2, y2, lx, ly):
    p1, p2, lm = np.array([x1, y1]), np.array([x2, y2]), np.array([lx, ly])
    r1, r2 = np.linalg.norm(lm - p1), np.linalg.norm(lm - p2)
    assume(r1 > 1.0 and r2 > 1.0)
    th1 = math.atan2(ly - y1, lx - x1)
    th2 = math.atan2(ly - y2, lx - x2)
    assume(abs(math.sin(th2 - th1)) > 1e-3)
    ix = intersect(p1, th1, p2, th2)
    scale = max(r1, r2) / abs(math.sin(th2 - th1))
    assert np.linalg.norm(ix.point - lm) <= 1e-9 * scale * 1e3
    assert ix.in_front
    assert math.isclose(ix.r1, r1, rel_tol=1e-6, abs_tol=1e-6 * scale)
    # Symmetric: swapping the sightings gives the same point and the opposite parallax.
    iy = intersect(p2, th2, p1, th1)
    np.testing.assert_allclose(iy.point, ix.point, atol=1e-6 * scale)
    assert math.isclose(iy.parallax, -ix.parallax, abs_tol=1e-9) or math.isclose(abs(ix.parallax), math.pi)


@given(coords, coords, st.floats(-math.pi, math.pi), st.floats(1.0, 100.0), st.floats(0.05, math.pi - 0.05))
def test_diverging_rays_are_not_in_front(x, y, th, b, phi):
    # Camera 2 stands to the left of ray 1 and looks further left: the lines meet behind.
    p1 = np.array([x, y])
    p2 = p1 + b * np.array([-math.sin(th), math.cos(th)])
    ix = intersect(p1, th, p2, th + phi)
    assert ix is not None and not ix.in_front


@given(st.floats(-math.pi, math.pi))
def test_parallel_rays_give_none(th):
    assert intersect([0, 0], th, [1, 1], th) is None
