"""The iterated EKF of a frame's ray-feature bearings (``iterated.iterated_rows``,
``DelayedInitializer._iterated``, ``initializer.ray_feature_iterations``)."""
import dataclasses
import math

import numpy as np
import pytest

from service.estimator import inverse_depth as idp
from service.estimator import iterated
from service.estimator.angles import wrap
from service.estimator.initializers import inverse_depth as idf
from service.estimator.initializers.delayed import DelayedParams
from sim.evaluation.runner import OUTLIER_NEES, run_filter
from sim.simulate import simulate

from .numdiff import jacobian
from .test_ray_commit import LID, SIGMA, candidate_filter

PAN = 0.2


def rows_at(x):
    """One bearing from the pose ``x[:3]`` to the feature ``x[3:]``."""
    z_hat, Z_pose, Z_f = idp.predict(x[:3], x[3:], PAN)
    return np.array([z_hat]), np.concatenate([Z_pose, Z_f])[None, :]


def close_pass(depth_sigma: float):
    """A camera 2 m beside a feature's point 20 m down its anchor ray, the depth uncertain by
    ``depth_sigma`` (m) and the camera's position by 0.3 m; the bearing measured from the true
    point, 4 m farther along the ray."""
    rho = 1.0 / 20.0
    f = np.array([0.0, 0.0, 0.0, rho])
    pose = np.array([0.1, 20.0, -2.0])
    x0 = np.concatenate([pose, f])
    P = np.diag([1e-4, 0.09, 0.09, 1e-4, 1e-4, 1e-6, (depth_sigma * rho * rho) ** 2])
    truth = np.array([24.0, 0.0])
    z = wrap(math.atan2(truth[1] - pose[2], truth[0] - pose[1]) - pose[0] - PAN)
    return x0, P, np.array([z]), np.array([SIGMA**2])


def fused(x0, P, H, nu, R):
    S = H @ P @ H.T + np.diag(R)
    K = P @ H.T @ np.linalg.inv(S)
    return x0 + K @ nu, P - K @ H @ P


def test_the_fused_iterated_rows_give_the_maximum_a_posteriori_point():
    from scipy.optimize import least_squares

    x0, P, z, R = close_pass(depth_sigma=3.0)
    got = iterated.iterated_rows(x0, P, wrap(z - rows_at(x0)[0]), R, rows_at, iterations=20, threshold=1.0)
    assert got is not None
    H, nu, steps = got
    assert steps > 1
    mean, cov = fused(x0, P, H, nu, R)
    L_inv = np.linalg.inv(np.linalg.cholesky(P))

    def residuals(x):
        return np.concatenate([L_inv @ (x - x0), wrap(z - rows_at(x)[0]) / np.sqrt(R)])

    expected = least_squares(residuals, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    np.testing.assert_allclose(mean, expected, atol=1e-7)
    # The rows are linearized at the solution: the covariance is the Gauss-Newton one there.
    np.testing.assert_allclose(H, jacobian(lambda x: rows_at(x)[0], expected), atol=1e-5)
    np.testing.assert_allclose(cov, np.linalg.inv(np.linalg.inv(P) + H.T @ H / R[0]), rtol=1e-6, atol=1e-12)
    # One EKF step lands measurably elsewhere: the test can tell the two apart.
    z_hat0, H0 = rows_at(x0)
    ekf, _ = fused(x0, P, H0, wrap(z - z_hat0), R)
    assert abs(ekf[6] - expected[6]) > 1e3 * abs(mean[6] - expected[6])


def test_nearly_linear_rows_are_left_as_they_are():
    # Far from the point, the depth known to 1 cm and a bearing within a sigma of its prediction.
    x0, P, _, R = close_pass(depth_sigma=0.01)
    x0[1:3] = [-30.0, -2.0]
    assert iterated.iterated_rows(x0, P, np.array([0.5 * SIGMA]), R, rows_at, iterations=20, threshold=1.0) is None


def feature_passed_close():
    """A filter with one ray feature and the vehicle moved 2 m beside its point."""
    filt, cand = candidate_filter("standard", noise=SIGMA, seed=4, n=4)
    init = filt.initializer
    assert init._ray_feature(filt.port, cand)
    key = idf.feature_key(LID)
    f = filt.state.mean(key)
    point = idp.to_point(f, jacobians=False)
    normal = np.array([-math.sin(f[2]), math.cos(f[2])])
    filt.state.x[[0, 3, 4]] = [f[2] - PAN, *(point + 2.0 * normal)]
    assert math.sqrt(filt.state.cov(key)[3, 3]) / f[3] > 0.05  # the depth still uncertain
    return filt, init, key


def test_a_feature_passed_close_is_iterated_and_an_outlier_is_not():
    filt, init, key = feature_passed_close()
    port = filt.port
    f = filt.state.mean(key)
    # From 2 m beside the point, a bearing to a point 25% farther along the ray.
    farther = f[:2] + 1.25 / f[3] * np.array([math.cos(f[2]), math.sin(f[2])])
    psi, x, y = port.x[[0, 3, 4]]
    z = wrap(math.atan2(farther[1] - y, farther[0] - x) - psi - PAN)
    row = idf.feature_row(port, LID, z, PAN, SIGMA)
    [out] = init._iterated(port, [row], PAN)
    assert out is not row and init.counters["ray_feature_frames_iterated"] == 1
    assert init.counters["ray_feature_iterations"] >= 2
    # The same row with a bearing the first linearization gates out is fused as it is (then
    # rejected by the gate), not fitted by the iteration.
    S = row.H @ port.sub_cov(row.idx) @ row.H + row.R
    wild = dataclasses.replace(row, innovation=math.sqrt(2.0 * port.gate * S))
    assert init._iterated(port, [wild], PAN)[0] is wild
    assert init.counters["ray_feature_frames_iterated"] == 1
    [status] = filt.fuse([wild])
    assert status.reason == "gate"


def test_an_iterate_that_diverges_is_counted_and_the_rows_are_fused_as_they_were(monkeypatch):
    filt, init, key = feature_passed_close()
    port = filt.port
    f = filt.state.mean(key)
    farther = f[:2] + 1.25 / f[3] * np.array([math.cos(f[2]), math.sin(f[2])])
    psi, x, y = port.x[[0, 3, 4]]
    row = idf.feature_row(port, LID, wrap(math.atan2(farther[1] - y, farther[0] - x) - psi - PAN), PAN, SIGMA)
    real = idp.predict
    calls = []

    def poisoned(pose, feature, pan, jacobians=True):  # the prior's prediction, then NaN
        calls.append(1)
        z, Z_pose, Z_f = real(pose, feature, pan)
        return (z, Z_pose, Z_f) if len(calls) == 1 else (z, Z_pose * math.nan, Z_f)

    monkeypatch.setattr(idp, "predict", poisoned)
    x, P = filt.state.x.copy(), filt.state.P.copy()
    assert init._iterated(port, [row], PAN) == [row]
    assert init.counters["ray_feature_iteration_failed"] == 1 and init.counters["ray_feature_frames_iterated"] == 0
    np.testing.assert_array_equal(filt.state.x, x)  # the iteration never touches the state
    np.testing.assert_array_equal(filt.state.P, P)
    with pytest.raises(ArithmeticError):
        iterated.iterated_rows(np.zeros(2), np.eye(2), np.array([0.1]), np.array([1e-4]),
                               lambda v: (np.array([0.0]), np.array([[math.nan, 1.0]]) if v.any() else np.array([[1.0, 1.0]])),
                               iterations=3, threshold=1e-9)


def test_a_close_pass_of_webmap_fast_leaves_the_feature_consistent_only_when_iterated():
    # Traced in docs/estimator.md: the vehicle passes feature 14 at 1.4 m while its depth is
    # 19 +- 3.6 m; one linearized bearing (innovation -94 deg at NIS 0.4) took its inverse
    # depth's sigma from 0.0098 to 0.0006 around a point 5.5 m off.
    run = simulate("webmap_fast", 5)
    nees = {}
    for iterations in (0, DelayedParams().ray_feature_iterations):
        tr = run_filter(run, "constrained", {"ray_feature_iterations": iterations})
        m, C = tr.features[14] if 14 in tr.features else tr.landmarks[14]
        e = np.asarray(m) - run.landmarks[14]
        nees[iterations] = float(e @ np.linalg.solve(C, e))
        if iterations:
            assert tr.init_counters["ray_feature_frames_iterated"] > 0
    assert nees[0] > OUTLIER_NEES > nees[DelayedParams().ray_feature_iterations]


@pytest.mark.parametrize("bad", [{"ray_feature_iterations": -1}, {"ray_feature_iterations": 1.5},
                                 {"ray_feature_iterations": True}, {"ray_feature_iteration_threshold": 0.0}])
def test_feature_iteration_keys_are_validated(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        DelayedParams(**bad)
