"""Committing a delayed landmark from all its stored rays (initializers/delayed.py, _commit_rays).

The landmark is linearized at the least-squares point of every stored ray rather than at the
chosen pair's intersection (docs/estimator.md#consistency-of-the-default-filter). With exact
rays both commits are the same linear-Gaussian conditioning, so they must give the same
posterior; with noisy rays the landmark's first estimate must be the rays' least-squares point.
"""
import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from service.estimator import bearing
from service.estimator.angles import wrap
from service.estimator.filter import EkfSlam, FilterConfig
from service.estimator.initializers.constrained import ConstrainedInitializer
from service.estimator.initializers.delayed import Candidate, Sighting, _ray_residuals

from .numdiff import jacobian

LID = 7
KEY = ("lm", LID)
LANDMARK = np.array([20.0, 12.0])
SIGMA = math.radians(1.0)


def candidate_filter(jacobians: str, noise: float, seed: int = 3, n: int = 8):
    """A filter holding one candidate with ``n`` stored sightings of LANDMARK from uncertain,
    correlated poses along a curved path (each clone is a copy of the vehicle, whose covariance
    then grows)."""
    rng = np.random.default_rng(seed)
    cfg = FilterConfig(max_landmarks=4, max_clones=3 * n, jacobians=jacobians)
    init = ConstrainedInitializer()
    init.max_clones = cfg.max_clones
    filt = EkfSlam(cfg, init, t0=0.0)
    cand = Candidate(LID, 0.0, 0.0)
    init.candidates[LID] = cand
    for k in range(n):
        filt.state.x[[0, 3, 4]] = [0.04 * k, 2.0 * k, 0.2 * k * k]
        filt.state.inflate_vehicle([0.01, 0.05, 0.05, 0.1, 0.1])
        psi, x, y = filt.state.x[[0, 3, 4]]
        pan = 0.3
        z = wrap(math.atan2(LANDMARK[1] - y, LANDMARK[0] - x) - psi - pan + noise * rng.standard_normal())
        init._store(filt.port, cand, Sighting(float(k), z, pan, SIGMA, None))
        cand.seen += 1
    return filt, cand


def widest_pair(filt, cand):
    return filt.initializer._pair(filt.port, cand.stored[0], cand.stored[-1])


@pytest.mark.parametrize("jacobians", ["fej", "standard"])
def test_with_exact_rays_the_ray_commit_is_the_pair_commit(jacobians):
    # Exact rays from the poses' estimates: the pair's intersection is the rays' point, both
    # commits linearize at it, and the QR split (two rows define the landmark, n - 2 update the
    # poses) must be the same conditioning as the pair's Gaussian plus the other bearings.
    a, cand_a = candidate_filter(jacobians, noise=0.0)
    b, cand_b = candidate_filter(jacobians, noise=0.0)  # the same filter, built again
    assert a.initializer._commit_rays(a.port, cand_a, widest_pair(a, cand_a), None, KEY) is not None
    b.initializer._commit_pair(b.port, cand_b, widest_pair(b, cand_b), KEY)
    np.testing.assert_allclose(a.state.x, b.state.x, atol=1e-9)
    scale = np.sqrt(np.outer(np.diag(b.state.P), np.diag(b.state.P)))
    np.testing.assert_allclose(a.state.P / scale, b.state.P / scale, atol=1e-9)
    np.testing.assert_allclose(a.state.first_estimate(KEY), LANDMARK, atol=1e-9)


def test_a_committed_landmark_is_linearized_at_the_least_squares_point_of_its_rays():
    filt, cand = candidate_filter("fej", noise=SIGMA)
    init, port = filt.initializer, filt.port
    poses = [filt.state.mean(s.clone).copy() for s in cand.stored]
    pair = min(init._admissible_stored_pairs(port, cand), key=lambda p: p.score)

    def residuals(L):
        return [wrap(s.z - bearing.predict(p, L, s.pan, jacobians=False)) / s.sigma for s, p in zip(cand.stored, poses)]

    expected = least_squares(residuals, pair.ix.point, xtol=1e-12, ftol=1e-12).x
    assert np.hypot(*(pair.ix.point - expected)) > 0.05  # the pair alone is elsewhere
    init._initialize(port, cand, pair, None, "lost")
    assert init.counters["committed_from_pair"] == 0
    np.testing.assert_allclose(filt.state.first_estimate(KEY), expected, atol=1e-6)
    assert filt.landmarks[LID] == KEY and not init.candidates
    assert filt.init_log[-1].point_from_pair == pytest.approx(pair.ix.point)
    P = filt.state.P
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(filt.state.cov(KEY)) > 0)


def test_rays_without_a_solution_in_front_fall_back_to_the_pair():
    filt, cand = candidate_filter("fej", noise=0.0)
    init, port = filt.initializer, filt.port
    # The same rays turned round: they meet behind every camera.
    for s in cand.stored:
        s.z = wrap(s.z + math.pi)
    assert init._ray_solution(port, cand.stored, LANDMARK) is None


@pytest.mark.parametrize("jacobians", ["fej", "standard"])
def test_bearing_at_jacobians_against_numerical_differentiation(jacobians):
    filt, cand = candidate_filter(jacobians, noise=SIGMA)
    s = cand.stored[2]
    point = LANDMARK + [0.7, -0.4]
    idx, Z_pose, Z_l, innovation = filt.bearing_at(s.z, s.pan, s.clone, point)
    pose = filt.state.mean(s.clone).copy()
    lin = filt.state.first_estimate(s.clone) if jacobians == "fej" else pose
    assert list(idx) == list(filt.state.block(s.clone).indices)
    np.testing.assert_allclose(Z_pose, jacobian(lambda p: bearing.predict(p, point, s.pan, jacobians=False), lin,
                                                angular_output=True)[0], atol=1e-8)
    np.testing.assert_allclose(Z_l, jacobian(lambda L: bearing.predict(lin, L, s.pan, jacobians=False), point,
                                             angular_output=True)[0], atol=1e-8)
    assert innovation == pytest.approx(wrap(s.z - bearing.predict(pose, point, s.pan, jacobians=False)))


def test_the_rays_normal_equations_against_numerical_differentiation():
    # _ray_residuals in scalar arithmetic: J^T W J and -J^T W r of the weighted rays, with J the
    # numerical Jacobian of the residuals; a ray across the +-pi cut checks the wrap.
    rng = np.random.default_rng(5)
    cams = rng.uniform(-10.0, 10.0, (6, 2))
    L = np.array([3.0, -40.0])
    angles = np.arctan2(L[1] - cams[:, 1], L[0] - cams[:, 0]) + rng.normal(0.0, 0.02, 6)
    angles[0] = math.pi + 0.01  # residual near the cut
    weights = rng.uniform(0.5, 2.0, 6) * 1e4
    rays = [(float(a), float(c[0]), float(c[1]), float(w)) for a, c, w in zip(angles, cams, weights)]

    def residuals(p):
        return wrap(angles - np.arctan2(p[1] - cams[:, 1], p[0] - cams[:, 0]))

    cost, (a, b, c, gx, gy, q_min, q_max, r_max) = _ray_residuals(rays, *L)
    J = jacobian(residuals, L, angular_output=True)
    r = residuals(L)
    np.testing.assert_allclose([[a, b], [b, c]], J.T @ (weights[:, None] * J), rtol=1e-6)
    np.testing.assert_allclose([gx, gy], -J.T @ (weights * r), rtol=1e-6)
    assert cost == pytest.approx(float(weights @ (r * r)), rel=1e-12)
    d2 = ((L - cams) ** 2).sum(axis=1)
    assert (q_min, q_max, r_max) == pytest.approx((d2.min(), d2.max(), np.abs(r).max()), rel=1e-12)
