"""The smoother against GTSAM on the same problem: the same minimum, found by another solver,
and the same landmark marginal covariances there.

GTSAM (the optional ``reference`` extra) builds the factor graph from the 2-D models: Pose2 +
velocity per keyframe, BearingFactor2D for every bearing (the pan folded into the measured
bearing), and custom factors for the prior and the preintegrated IMU with numerical Jacobians
on GTSAM's own manifold (Pose2 retraction), so neither our Jacobians nor our solver are reused.
"""
import math

import numpy as np
import pytest

gtsam = pytest.importorskip(
    "gtsam", reason="GTSAM is the optional 'reference' extra: pip install -e '.[reference]'"
)

from service.estimator.angles import wrap  # noqa: E402
from service.estimator.smoother import build_problem, smooth  # noqa: E402

from .test_smoother import DENSITY, P0, SIGMA, simulate  # noqa: E402


def X(k):
    return gtsam.symbol("x", k)


def V(k):
    return gtsam.symbol("v", k)


def L(i):
    return gtsam.symbol("l", i)


def _state(values, k):
    """Our ``[psi, vx, vy, x, y]`` from GTSAM's Pose2 and velocity."""
    p, v = values.atPose2(X(k)), values.atVector(V(k))
    return np.array([p.theta(), v[0], v[1], p.x(), p.y()])


def _numeric_factor(noise, keys, kinds, error):
    """A GTSAM factor whose Jacobians are central differences along each variable's retraction."""

    def read(values):
        return [values.atPose2(k) if kind == "pose" else values.atVector(k) for k, kind in zip(keys, kinds)]

    def retract(v, kind, step):
        return v.retract(step) if kind == "pose" else v + step

    def evaluate(this, values, H):
        vals = read(values)
        e = error(vals)
        if H is not None:
            for i, kind in enumerate(kinds):
                dim = 3 if kind == "pose" else 2
                J = np.zeros((len(e), dim))
                for d in range(dim):
                    step = np.zeros(dim)
                    step[d] = 1e-6
                    plus, minus = list(vals), list(vals)
                    plus[i], minus[i] = retract(vals[i], kind, step), retract(vals[i], kind, -step)
                    J[:, d] = wrap_residual(error(plus) - error(minus)) / 2e-6
                H[i] = J
        return e

    return gtsam.CustomFactor(noise, keys, evaluate)


def wrap_residual(d):
    d = np.array(d, dtype=float)
    d[0] = wrap(d[0])  # the heading residual comes first in both custom factors
    return d


def _imu_error(delta, T):
    def error(vals):
        pi, vi, pj, vj = vals
        c, s = math.cos(pi.theta()), math.sin(pi.theta())
        Rt = np.array([[c, s], [-s, c]])
        dp = np.array([pj.x() - pi.x(), pj.y() - pi.y()]) - vi * T
        return np.concatenate(
            [[wrap(pj.theta() - pi.theta() - delta[0])], Rt @ (vj - vi) - delta[1:3], Rt @ dp - delta[3:5]]
        )

    return error


def test_same_minimum_as_gtsam():
    d = simulate(7, duration=8.0, n_landmarks=8)
    args = dict(t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA)
    problem, x_init, _ = build_problem(d["imu"], d["frames"], **args)
    ours = smooth(d["imu"], d["frames"], **args, max_iterations=100, covariances=True)
    assert ours.ok, ours.failure

    # GTSAM starts elsewhere than ours (dead reckoning): the same minimum from two starts.
    rng = np.random.default_rng(1)
    states0, lms0 = problem.split(x_init)
    states0 = states0 + rng.normal(scale=[0.02, 0.1, 0.1, 0.3, 0.3], size=states0.shape)
    lms0 = lms0 + rng.normal(scale=0.5, size=lms0.shape)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k, s in enumerate(states0):
        values.insert(X(k), gtsam.Pose2(s[3], s[4], s[0]))
        values.insert(V(k), np.array(s[1:3]))
    for n, lid in enumerate(problem.landmark_ids):
        values.insert(L(lid), np.array(lms0[n]))
    x0 = d["x0"]

    def prior_error(vals):
        p, v = vals
        return np.array([wrap(p.theta() - x0[0]), v[0] - x0[1], v[1] - x0[2], p.x() - x0[3], p.y() - x0[4]])

    graph.add(_numeric_factor(gtsam.noiseModel.Gaussian.Covariance(P0), [X(0), V(0)], ["pose", "vel"], prior_error))
    for k, (delta, T, W) in enumerate(zip(problem._deltas, problem._Ts, problem._W)):
        cov = np.linalg.inv(W.T @ W)  # the preintegrated covariance the smoother whitens with
        graph.add(
            _numeric_factor(
                gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T)),
                [X(k), V(k), X(k + 1), V(k + 1)],
                ["pose", "vel", "pose", "vel"],
                _imu_error(delta, T),
            )
        )
    for key, lm, z, pan, w in zip(problem._b_key, problem._b_lm, problem._b_z, problem._b_pan, problem._b_w):
        noise = gtsam.noiseModel.Isotropic.Sigma(1, 1.0 / w)
        graph.add(gtsam.BearingFactor2D(X(int(key)), L(problem.landmark_ids[lm]), gtsam.Rot2(z + pan), noise))

    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(200)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()

    # GTSAM's error is half the chi-square.
    assert 2.0 * graph.error(result) == pytest.approx(ours.cost, rel=1e-7)
    theirs = np.array([_state(result, k) for k in range(len(states0))])
    err = theirs - ours.states
    err[:, 0] = wrap(err[:, 0])
    assert np.abs(err).max() < 1e-5
    for lid, p in ours.landmarks.items():
        np.testing.assert_allclose(result.atVector(L(lid)), p, atol=1e-5)
    # GTSAM's start was far from the minimum: the agreement is not the start's.
    assert 2.0 * graph.error(values) > 10.0 * ours.cost
    # The landmarks' marginal covariances at the minimum (the Laplace approximation), by GTSAM's
    # own elimination: the yardstick of the filters' landmark NEES (docs/evaluation.md).
    marginals = gtsam.Marginals(graph, result)
    assert sorted(ours.landmark_covariances) == sorted(problem.landmark_ids)
    for lid, C in ours.landmark_covariances.items():
        np.testing.assert_allclose(C, marginals.marginalCovariance(L(lid)), rtol=1e-4, atol=1e-10)
