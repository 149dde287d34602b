"""Every model's analytic Jacobian against numerical differentiation."""
import math

import numpy as np
import pytest

from service.estimator import bearing, inverse_depth, triangulation, vehicle

from .numdiff import jacobian

RNG = np.random.default_rng(7)


@pytest.mark.parametrize("trial", range(5))
def test_vehicle_jacobians(trial):
    xv = RNG.normal(size=5) * [2, 3, 3, 50, 50]
    u = RNG.normal(size=3) * [0.5, 1.0, 1.0]
    dt = RNG.uniform(0.001, 0.05)
    _, F_x, F_u = vehicle.propagate(xv, u, dt)
    np.testing.assert_allclose(F_x, jacobian(lambda s: vehicle.propagate(s, u, dt, False), xv), atol=1e-8)
    np.testing.assert_allclose(F_u, jacobian(lambda v: vehicle.propagate(xv, v, dt, False), u), atol=1e-8)


def test_vehicle_integrates_a_circle():
    # Constant speed v and turn rate w: the centripetal force v*w keeps the vehicle on a circle.
    v, w, dt = 3.0, 0.3, 0.01
    xv = np.array([0.0, v, 0.0, 0.0, 0.0])
    for _ in range(int(2 * math.pi / w / dt)):
        speed = math.hypot(xv[1], xv[2])
        xv = vehicle.propagate(xv, (w, 0.0, speed * w), dt, jacobians=False)
    # After one period the vehicle is back at the start (radius v/w = 10 m).
    assert np.hypot(xv[3], xv[4]) < 0.05


@pytest.mark.parametrize("trial", range(5))
def test_bearing_jacobians(trial):
    pose = RNG.normal(size=3) * [2, 20, 20]
    lm = RNG.normal(size=2) * 20
    pan = RNG.uniform(-1, 1)
    _, Z_pose, Z_l = bearing.predict(pose, lm, pan)
    num_pose = jacobian(lambda p: bearing.predict(p, lm, pan, False), pose, angular_output=True)
    num_l = jacobian(lambda l: bearing.predict(pose, l, pan, False), lm, angular_output=True)
    np.testing.assert_allclose(Z_pose, num_pose[0], atol=1e-7)
    np.testing.assert_allclose(Z_l, num_l[0], atol=1e-7)


def test_bearing_is_wrapped_and_uses_pan():
    z = bearing.predict([math.pi - 0.1, 0, 0], [-10.0, -1.0], pan=0.2, jacobians=False)
    assert -math.pi < z <= math.pi
    expected = math.atan2(-1.0, -10.0) - (math.pi - 0.1) - 0.2
    assert math.isclose(math.remainder(z - expected, 2 * math.pi), 0.0, abs_tol=1e-12)


@pytest.mark.parametrize("trial", range(5))
def test_triangulation_jacobians(trial):
    p1 = RNG.normal(size=2) * 5
    p2 = p1 + RNG.normal(size=2) * 5
    lm = RNG.normal(size=2) * 20 + 25
    th1 = math.atan2(lm[1] - p1[1], lm[0] - p1[0])
    th2 = math.atan2(lm[1] - p2[1], lm[0] - p2[0])
    ix = triangulation.intersect(p1, th1, p2, th2)
    np.testing.assert_allclose(ix.point, lm, atol=1e-8)
    pt = lambda a, b, c, d: triangulation.intersect(a, b, c, d).point
    np.testing.assert_allclose(ix.L_p1, jacobian(lambda p: pt(p, th1, p2, th2), p1), atol=1e-5)
    np.testing.assert_allclose(ix.L_p2, jacobian(lambda p: pt(p1, th1, p, th2), p2), atol=1e-5)
    np.testing.assert_allclose(ix.L_th1, jacobian(lambda t: pt(p1, t[0], p2, th2), [th1])[:, 0], atol=1e-4)
    np.testing.assert_allclose(ix.L_th2, jacobian(lambda t: pt(p1, th1, p2, t[0]), [th2])[:, 0], atol=1e-4)


def test_two_ray_covariance_matches_monte_carlo():
    # The first-order covariance is the spread of intersections of noisy rays at good parallax.
    rng = np.random.default_rng(3)
    p1, p2, lm, sigma = np.zeros(2), np.array([10.0, 0.0]), np.array([4.0, 15.0]), 0.002
    th = [math.atan2(lm[1] - p[1], lm[0] - p[0]) for p in (p1, p2)]
    ix = triangulation.intersect(p1, th[0], p2, th[1])
    C = triangulation.two_ray_covariance(ix, sigma, sigma)
    pts = np.array(
        [triangulation.intersect(p1, th[0] + e1, p2, th[1] + e2).point for e1, e2 in rng.normal(0, sigma, (4000, 2))]
    )
    np.testing.assert_allclose(np.cov(pts.T), C, rtol=0.1, atol=1e-6)


@pytest.mark.parametrize("trial", range(5))
def test_inverse_depth_jacobians(trial):
    pose = RNG.normal(size=3) * [1, 5, 5]
    f = np.array([*RNG.normal(size=2) * 5, RNG.uniform(-3, 3), RNG.uniform(0.02, 0.5)])
    pan = RNG.uniform(-1, 1)
    _, Z_pose, Z_f = inverse_depth.predict(pose, f, pan)
    np.testing.assert_allclose(
        Z_pose, jacobian(lambda p: inverse_depth.predict(p, f, pan, False), pose, angular_output=True)[0], atol=1e-6
    )
    np.testing.assert_allclose(
        Z_f, jacobian(lambda g: inverse_depth.predict(pose, g, pan, False), f, angular_output=True)[0], atol=1e-6
    )
    _, P_f = inverse_depth.to_point(f)
    np.testing.assert_allclose(P_f, jacobian(lambda g: inverse_depth.to_point(g, False), f), atol=1e-5)
    z = RNG.uniform(-1, 1)
    g, F_pose, F_z = inverse_depth.from_sighting(pose, pan, z, 0.1)
    np.testing.assert_allclose(F_pose, jacobian(lambda p: inverse_depth.from_sighting(p, pan, z, 0.1)[0], pose), atol=1e-7)
    np.testing.assert_allclose(F_z, jacobian(lambda q: inverse_depth.from_sighting(pose, pan, q[0], 0.1)[0], [z])[:, 0], atol=1e-7)


def test_inverse_depth_bearing_equals_cartesian_bearing():
    pose = np.array([0.3, 1.0, -2.0])
    f = np.array([4.0, 3.0, 0.7, 0.05])
    p = inverse_depth.to_point(f, False)
    assert math.isclose(
        inverse_depth.predict(pose, f, 0.1, False), bearing.predict(pose, p, 0.1, False), abs_tol=1e-12
    )
