"""Observability-constrained bearing Jacobians (``jacobians = "oc"``)."""
import dataclasses

import numpy as np
import pytest

from service.estimator import bearing, observability
from service.estimator.angles import wrap
from service.estimator.filter import EkfSlam, FilterConfig
from service.estimator.initializers import make_initializer
from service.samples import BearingFrame, ImuSample

from .numdiff import jacobian
from .test_filter import LANDMARKS, rotation_nullspace

RNG = np.random.default_rng(11)


def random_geometry(k):
    poses = np.column_stack([RNG.uniform(-3, 3, k), RNG.normal(0, 30, (k, 2))])
    lms = poses[:, 1:] + RNG.normal(0, 20, (k, 2))
    return poses, lms


def numerical(pose, lm):
    """dz/d[psi, x, y, xl, yl] by central differences."""
    return jacobian(lambda v: bearing.predict(v[:3], v[3:], 0.2, jacobians=False),
                    np.concatenate([pose, lm]), angular_output=True)[0]


def test_constrained_jacobian_is_blind_to_the_unobservable_directions():
    poses, lms = random_geometry(50)
    first_poses = poses + RNG.normal(0, [0.05, 3, 3], poses.shape)  # the estimates moved since
    first_lms = lms + RNG.normal(0, 4, lms.shape)
    Z_pose, Z_l = bearing.jacobians_many(poses, lms)
    Zp, Zl = observability.constrain(Z_pose, Z_l, first_poses, first_lms)
    N = observability.unobservable_directions(first_poses, first_lms)
    HN = np.einsum("ki,kij->kj", np.concatenate([Zp, Zl], axis=1), N)
    assert np.abs(HN).max() < 1e-12
    # The unconstrained Jacobian at the moved estimates sees the rotation: the spurious information.
    assert np.abs(np.einsum("ki,ki->k", np.concatenate([Z_pose, Z_l], axis=1), N[:, :, 2])).min() > 0


def test_constrained_jacobian_is_the_nearest_blind_one_to_the_numerical_jacobian():
    poses, lms = random_geometry(20)
    first_poses = poses + RNG.normal(0, [0.05, 2, 2], poses.shape)
    first_lms = lms + RNG.normal(0, 3, lms.shape)
    Z_pose, Z_l = bearing.jacobians_many(poses, lms)
    Zp, Zl = observability.constrain(Z_pose, Z_l, first_poses, first_lms)
    N = observability.unobservable_directions(first_poses, first_lms)
    for i in range(len(poses)):
        H_num = numerical(poses[i], lms[i])
        H_oc = np.concatenate([Zp[i], Zl[i]])
        # The change lies in the span of N^T: nothing orthogonal to N is altered.
        Q, _ = np.linalg.qr(N[i])
        change = H_num - H_oc
        np.testing.assert_allclose(change - Q @ (Q.T @ change), 0.0, atol=1e-8)


def test_at_the_first_estimates_the_constrained_jacobian_is_the_numerical_one():
    poses, lms = random_geometry(20)
    Z_pose, Z_l = bearing.jacobians_many(poses, lms)
    Zp, Zl = observability.constrain(Z_pose, Z_l, poses, lms)
    for i in range(len(poses)):
        np.testing.assert_allclose(np.concatenate([Zp[i], Zl[i]]), numerical(poses[i], lms[i]), atol=1e-8)


def oc_filter():
    cfg = FilterConfig(x0=(0.1, 2.0, 0.5, 0.0, 0.0), P0_sigma=(0.02, 0.1, 0.1, 0.3, 0.3), jacobians="oc")
    filt = EkfSlam(cfg, make_initializer("constrained"), t0=0.0)
    for lid, lm in LANDMARKS.items():
        filt.insert_landmark(lid, lm, np.eye(2))
    filt.predict(ImuSample(0.01, 0.1, 0.2, 0.3))
    filt._prior_xv = filt.state.x[:5].copy()  # as update() records it before correcting
    return filt


def test_oc_bearing_row_is_blind_to_a_rotation_and_linearized_at_the_latest_estimate():
    filt = oc_filter()
    key = ("lm", 3)
    first = filt.state.first_estimate(key).copy()
    prior = filt._prior_xv.copy()
    o = filt.state.block(key).offset
    filt.state.x[o:o + 2] += [0.7, -0.4]  # the landmark estimate moved since it was first seen
    filt.state.x[[3, 4]] += [0.3, 0.2]  # and the vehicle since the frame's first correction
    row = filt.bearing_row(3, "landmark", 0.0, 0.0, 1e-4, None, key)
    n = filt.state.n
    H = np.zeros(n)
    H[row.idx] = row.H
    N = np.concatenate([rotation_nullspace(prior, [first]), np.zeros(n - 7)])
    assert abs(H @ N) < 1e-12
    # Nearer to the true Jacobian at the latest estimate than FEJ's is.
    H_num = numerical(filt.state.x[[0, 3, 4]], filt.state.x[o:o + 2])
    filt.oc = False
    fej = filt.bearing_row(3, "landmark", 0.0, 0.0, 1e-4, None, key)
    assert np.linalg.norm(row.H - H_num) < 0.5 * np.linalg.norm(fej.H - H_num)


def test_oc_batched_rows_are_the_single_rows():
    filt = oc_filter()
    port = filt.port
    port.clone_pose(("clone", 0))
    o = filt.state.block(("clone", 0)).offset
    filt.state.x[o:o + 3] += [0.01, 0.5, -0.3]  # the clone's estimate moved from its first one
    key = ("lm", 7)
    filt.state.x[filt.state.block(key).offset] += 0.8
    clones = [None, ("clone", 0)]
    rows = filt.bearing_rows(7, "stored", [0.1, -0.2], [0.0, 0.3], [1e-4, 1e-4], clones, key)
    for r, c, z, pan in zip(rows, clones, [0.1, -0.2], [0.0, 0.3]):
        one = filt.bearing_row(7, "stored", z, pan, 1e-4, c, key)
        np.testing.assert_array_equal(r.idx, one.idx)
        np.testing.assert_allclose(r.H, one.H, rtol=1e-13, atol=1e-15)
        assert r.innovation == pytest.approx(one.innovation, abs=1e-15)
    point = np.array([4.0, 9.0])
    pose_idx, Zp, Zl, nu = filt.bearings_at([0.1, -0.2], [0.0, 0.3], clones, point)
    for i, c in enumerate(clones):
        idx, zp, zl, nu1 = filt.bearing_at([0.1, -0.2][i], [0.0, 0.3][i], c, point)
        np.testing.assert_allclose(np.concatenate([Zp[i], Zl[i]]), np.concatenate([zp, zl]), rtol=1e-13, atol=1e-15)


def test_jacobians_key_accepts_oc_and_rejects_unknown():
    FilterConfig(jacobians="oc").validate()
    with pytest.raises(ValueError, match="jacobians"):
        dataclasses.replace(FilterConfig(), jacobians="ocx").validate()


# --- the iterated mean update (filter.iterations) ---------------------------------------------

def loop_closure_filter(iterations, jacobians="fej"):
    """A vehicle far off its map (a loop closing): two landmarks known well, the vehicle's
    position uncertain by metres, bearings that pull it back. First-order variances: the
    frame's Gauss-Newton reference weights each bearing by its sigma alone."""
    cfg = FilterConfig(x0=(0.3, 1.0, 0.0, 4.0, -3.0), P0_sigma=(0.05, 0.1, 0.1, 3.0, 3.0), gate=1e9,
                       jacobians=jacobians, iterations=iterations, iteration_threshold=1e-6,
                       second_order_bearings=False)
    filt = EkfSlam(cfg, make_initializer("constrained"), t0=0.0)
    rng = np.random.default_rng(3)  # the same map for every filter built here
    truth_pose = np.array([0.25, 0.0, 0.0])
    lms = {1: np.array([6.0, 3.0]), 2: np.array([2.0, -5.0]), 3: np.array([-4.0, 4.0])}
    for lid, lm in lms.items():
        filt.insert_landmark(lid, lm + rng.normal(0, 0.05, 2), np.eye(2) * 0.01)
    obs = tuple((lid, bearing.predict(truth_pose, lm, 0.1, False)) for lid, lm in lms.items())
    return filt, BearingFrame(0.0, 0.1, obs)


def frame_solution(filt, frame):
    """The minimizer of the frame's problem (prior + bearings), by scipy, from the prior."""
    from scipy.optimize import least_squares

    x0, P = filt.state.x.copy(), filt.state.P
    L_inv = np.linalg.inv(np.linalg.cholesky(P))
    sigma = filt.config.sigma_bearing
    keys = {lid: filt.state.block(("lm", lid)).offset for lid, _ in frame.obs}

    def residuals(x):
        r = [L_inv @ (x - x0)]
        for lid, z in frame.obs:
            o = keys[lid]
            r.append([wrap(z - bearing.predict(x[[0, 3, 4]], x[o:o + 2], frame.pan, False)) / sigma])
        return np.concatenate([np.ravel(a) for a in r])

    return least_squares(residuals, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15).x


def test_iterated_update_converges_to_the_gauss_newton_solution_of_the_frame():
    filt, frame = loop_closure_filter(iterations=20)
    filt._prior_xv = filt.state.x[:5].copy()
    expected = frame_solution(filt, frame)
    plain, _ = loop_closure_filter(iterations=0)
    plain.update(frame)
    filt.update(frame)
    assert filt.counters["frames_iterated"] == 1 and filt.counters["iterations"] > 1
    np.testing.assert_allclose(filt.state.x, expected, atol=1e-7)
    # The single EKF step is measurably elsewhere: the test can tell the two apart.
    assert np.abs(plain.state.x - expected).max() > 100 * np.abs(filt.state.x - expected).max()
    # Only the mean is iterated: the covariance is the EKF step's.
    np.testing.assert_allclose(filt.state.P, plain.state.P, atol=1e-14)


def test_iterated_update_keeps_a_nearly_linear_step():
    filt, frame = loop_closure_filter(iterations=20)
    filt.config = dataclasses.replace(filt.config, iteration_threshold=1e3)
    plain, _ = loop_closure_filter(iterations=0)
    filt.update(frame)
    plain.update(frame)
    assert filt.counters["frames_iterated"] == 0
    np.testing.assert_array_equal(filt.state.x, plain.state.x)


def test_iterated_update_is_rolled_back_with_its_frame(monkeypatch):
    from service.estimator.state import StateError

    filt, frame = loop_closure_filter(iterations=20)
    x, P = filt.state.x.copy(), filt.state.P

    def unhealthy():
        raise StateError("injected after the iterated correction")

    monkeypatch.setattr(filt.state, "check_health", unhealthy)
    with pytest.raises(StateError, match="rolled back"):
        filt.update(frame)
    np.testing.assert_array_equal(filt.state.x, x)
    np.testing.assert_array_equal(filt.state.P, P)
    assert filt.counters["frames_iterated"] == 0


def test_iterations_key_is_validated():
    with pytest.raises(ValueError, match="iterations"):
        FilterConfig(iterations=-1).validate()
    with pytest.raises(ValueError, match="iteration_threshold"):
        FilterConfig(iteration_threshold=0.0).validate()
