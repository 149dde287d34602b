"""A candidate decided without a good enough pair, made an inverse-depth feature from all its rays
at once (``initializer.unpaired = "ray-feature"``, delayed.py ``_ray_feature``): the ray commit
in the anchor's ``(theta, rho)`` coordinates, with no depth prior."""
import dataclasses
import math

import numpy as np
import pytest

from service.estimator import bearing, inverse_depth as idp
from service.estimator.angles import wrap
from service.estimator.initializers import inverse_depth as idf
from service.estimator.initializers import delayed
from service.estimator.initializers.delayed import DelayedParams
from sim.evaluation.runner import run_filter
from sim.scenario import load_scenario
from sim.simulate import simulate

from .test_ray_commit import KEY, LID, SIGMA, candidate_filter, widest_pair


@pytest.mark.parametrize("jacobians", ["fej", "standard"])
def test_the_ray_feature_is_the_ray_commit_in_inverse_depth_coordinates(jacobians):
    # The two commits condition on the same rays linearized at the same point: the feature,
    # mapped to a point through its first-order Jacobian, must carry the Cartesian landmark's
    # mean and its covariance with every other state, and the n - 2 pose rows are the same.
    a, cand_a = candidate_filter(jacobians, noise=SIGMA, seed=4)
    b, cand_b = candidate_filter(jacobians, noise=SIGMA, seed=4)
    sa = a.initializer._ray_feature(a.port, cand_a)
    sb = b.initializer._commit_rays(b.port, cand_b, widest_pair(b, cand_b), None, KEY)
    assert sb is not None and len(sa) == len(sb) == len(cand_a.stored) - 2
    assert [s.fused for s in sa] == [s.fused for s in sb] and any(s.fused for s in sa)
    fkey = idf.feature_key(LID)
    assert a.initializer.features[LID] == (cand_a.first_t, cand_a.seen)
    fi = list(a.state.block(fkey).indices)
    rest = [i for i in range(len(a.state.x)) if i not in fi]
    f = a.state.mean(fkey)
    # The feature's point through the Jacobian at its linearization point (the covariance
    # algebra is then exact); the mean differs at second order only: the pose rows move the
    # feature linearly in (theta, rho), the point moves with 1 / rho.
    _, P_f = idp.to_point(a.state.first_estimate(fkey))
    J = np.zeros((len(rest) + 2, len(a.state.x)))
    J[np.arange(len(rest)), rest] = 1.0
    J[len(rest):, fi] = P_f
    li = list(b.state.block(KEY).indices)
    order = [i for i in range(len(b.state.x)) if i not in li] + li
    x_b, P_b = b.state.x[order], b.state.P[np.ix_(order, order)]
    np.testing.assert_allclose(a.state.x[rest], x_b[:-2], atol=1e-9)
    P_a = J @ a.state.P @ J.T
    scale = np.sqrt(np.outer(np.diag(P_b), np.diag(P_b)))
    np.testing.assert_allclose(P_a / scale, P_b / scale, atol=1e-9)
    miss = idp.to_point(f, jacobians=False) - x_b[-2:]
    assert float(miss @ np.linalg.solve(P_b[-2:, -2:], miss)) < 1e-4  # within 1% of a sigma
    # The anchor is the first clone's position, the depth is the rays' (not a prior's).
    np.testing.assert_allclose(f[:2], a.state.mean(cand_a.stored[0].clone)[1:], atol=1e-12)
    assert math.sqrt(a.state.cov(fkey)[3, 3]) < 0.5 * f[3]


def test_rays_without_a_point_in_front_are_marginalized_instead():
    filt, cand = candidate_filter("fej", noise=0.0)
    for s in cand.stored:
        s.z = wrap(s.z + math.pi)  # they meet behind every camera
    assert filt.initializer._ray_feature(filt.port, cand) == []
    assert filt.initializer.counters["ray_feature_no_point"] == 1
    assert filt.initializer.counters["marginalize_no_point"] == 1
    assert LID not in filt.initializer.features


def test_rays_too_weak_to_fix_the_depth_are_marginalized_instead():
    filt, cand = candidate_filter("fej", noise=SIGMA, seed=4)
    filt.initializer.params = DelayedParams(ray_feature_rel_sigma=1e-6)
    assert len(filt.initializer._ray_feature(filt.port, cand)) == len(cand.stored) - 2  # the marginalized rows
    assert filt.initializer.counters["ray_feature_weak"] == 1
    assert filt.initializer.counters["marginalized_rows"] == len(cand.stored) - 2
    assert LID not in filt.initializer.features


def test_ray_feature_is_a_choice_of_unpaired():
    assert DelayedParams(unpaired="ray-feature").uses_features


def test_on_a_forward_camera_the_unpaired_candidates_stay_in_the_state():
    # A 60 deg forward camera: nearly every candidate is decided without a pair. Marginalized,
    # its landmark is gone for the return; as a ray feature it stays, and converts when linear.
    run = simulate(dataclasses.replace(load_scenario("webmap_forward"), duration_max=150.0), 7)
    res = run_filter(run, "constrained", {"unpaired": "ray-feature"})
    c = res.init_counters
    assert c["to_ray_feature_lost"] > 5 and c["ray_features"] > 3
    # Every one is a feature, or marginalized (no point, or rays too weak to fix the depth).
    assert (c["ray_features"] + c["ray_feature_no_point"] + c["ray_feature_weak"] + c.get("ray_feature_at_infinity", 0)
            >= c["to_ray_feature_lost"])
    assert c["ray_feature_weak"] > 0 and c["marginalized_rows"] > 0


def _bearing_hessian(d):
    """d^2 atan2(d) / dd^2: central differences of the bearing's gradient, [-dy, dx] / |d|^2
    (itself tested against differences in test_models.py)."""
    from .numdiff import jacobian

    return jacobian(lambda v: np.array([-v[1], v[0]]) / (v @ v), d)


def test_second_order_variance_is_half_the_trace_of_the_squared_hessian_times_the_covariance():
    rng = np.random.default_rng(2)
    d = np.array([12.0, -5.0])
    A = rng.standard_normal((2, 2))
    S = A @ A.T
    H = _bearing_hessian(d)
    expected = 0.5 * np.trace(H @ S @ H @ S)
    assert bearing.second_order_variance(d, S) == pytest.approx(expected, rel=1e-6)
    # The variance of the quadratic term 0.5 e^T H e for e ~ N(0, S), by sampling.
    e = rng.multivariate_normal(np.zeros(2), S, size=200_000)
    q = 0.5 * np.einsum("ni,ij,nj->n", e, H, e)
    assert np.var(q) == pytest.approx(expected, rel=0.03)


def test_a_features_second_order_variance_is_that_of_its_point_relative_to_the_camera():
    rng = np.random.default_rng(3)
    f = np.array([1.0, -2.0, 0.7, 1 / 25.0])
    camera = np.array([-3.0, 4.0])
    A = rng.standard_normal((6, 6))
    cov = A @ A.T * 1e-4
    point, P_f = idp.to_point(f)
    D = np.hstack([P_f, -np.eye(2)])
    assert idp.second_order_variance(f, camera, cov) == pytest.approx(
        bearing.second_order_variance(point - camera, D @ cov @ D.T), rel=1e-12)


def test_second_order_variance_of_an_isotropic_uncertainty_is_its_ratio_to_the_range_to_the_fourth():
    f = np.array([0.0, 0.0, 0.3, 1 / 30.0])
    camera = np.array([5.0, -1.0])
    r = float(np.hypot(*(idp.to_point(f, jacobians=False) - camera)))
    # The point known exactly, the camera's position to s = 6 m in every direction.
    cov = np.zeros((6, 6))
    cov[4:, 4:] = 36.0 * np.eye(2)
    assert idp.second_order_variance(f, camera, cov) == pytest.approx((6.0 / r) ** 4, rel=1e-12)


def _feature_filter():
    filt, cand = candidate_filter("fej", noise=SIGMA, seed=4)
    init = filt.initializer
    init.feature_params = idf.InverseDepthParams()
    init._ray_feature(filt.port, cand)
    init._discard(filt.port, cand)
    # The vehicle moved on, its uncertainty grown: a feature seen again after a drift.
    filt.state.x[[0, 3, 4]] = [0.3, 16.0, 10.0]
    filt.state.inflate_vehicle([0.02, 0.1, 0.1, 4.0, 4.0])
    filt._prior_xv = filt.state.x[:5].copy()
    f = filt.state.mean(idf.feature_key(LID))
    p = idp.to_point(f, jacobians=False)
    z = wrap(math.atan2(p[1] - 10.0, p[0] - 16.0) - 0.3 - 0.2 + 0.01)
    return filt, z


@pytest.mark.parametrize("rows", ["first", "latest", "latest-second-order", "first-second-order"])
def test_a_ray_features_later_bearing_is_linearized_as_ray_feature_rows_says(rows):
    filt, z = _feature_filter()
    init = filt.initializer
    init.params = DelayedParams(unpaired="ray-feature", ray_feature_rows=rows)
    key = idf.feature_key(LID)
    plain = idf.feature_row(filt.port, LID, z, 0.2, SIGMA, first=rows.startswith("first"))
    off = filt.state.block(key).offset
    extra = idp.second_order_variance(filt.state.mean(key), filt.state.x[3:5],
                                      filt.state.sub_cov(np.array([off, off + 1, off + 2, off + 3, 3, 4])))
    assert extra > SIGMA**2  # 2 m of the vehicle's position at ~20 m: the linearization is poor
    probe, _ = _feature_filter()  # the same filter, to fuse in
    probe.initializer.params = init.params
    (status,) = probe.initializer._fuse_features(probe.port, 0.2, SIGMA, [(LID, z)])
    S = float(plain.H @ filt.state.sub_cov(plain.idx) @ plain.H) + SIGMA**2
    assert status.innovation_variance == pytest.approx(S + (extra if rows.endswith("second-order") else 0.0),
                                                       rel=1e-9)
    if rows.startswith("first"):  # the Jacobians at the first estimate differ from the latest's
        latest = idf.feature_row(filt.port, LID, z, 0.2, SIGMA)
        assert not np.allclose(latest.H, plain.H)


def test_ray_feature_rows_rejects_an_unknown_choice():
    with pytest.raises(ValueError, match="ray_feature_rows"):
        DelayedParams(unpaired="ray-feature", ray_feature_rows="second")


def test_a_ray_feature_converts_by_the_linearity_index_unless_told_never():
    filt, _ = _feature_filter()
    init = filt.initializer
    init.feature_params = idf.InverseDepthParams(linearity_threshold=1e9)  # linear enough, always
    init.params = DelayedParams(unpaired="ray-feature", ray_feature_convert="never")
    init._convert_linear(filt.port, [LID])
    assert LID in init.features and LID not in filt.landmarks
    init.params = DelayedParams(unpaired="ray-feature", ray_feature_convert="linearity")
    init._convert_linear(filt.port, [LID])
    assert LID not in init.features and filt.landmarks[LID] == ("lm", LID)


def test_ray_feature_convert_rejects_an_unknown_choice():
    with pytest.raises(ValueError, match="ray_feature_convert"):
        DelayedParams(unpaired="ray-feature", ray_feature_convert="later")


def test_a_feature_that_never_converts_is_listed_as_final():
    """The map output lists it with the landmarks (as its point); one that may still convert
    stays among the pending features."""
    filt, _ = _feature_filter()
    init = filt.initializer
    init.params = DelayedParams(unpaired="ray-feature", ray_feature_convert="never")
    p = next(p for p in filt.pending() if p.source_id == LID)
    assert p.feature and p.final and p.point is not None and np.all(np.isfinite(p.cov))
    landmarks, pending = filt.map_estimates()
    np.testing.assert_array_equal(landmarks[LID][0], p.point)
    assert LID not in {q.source_id for q in pending} and set(filt.landmarks) <= set(landmarks)
    init.params = DelayedParams(unpaired="ray-feature", ray_feature_convert="linearity")
    assert not next(p for p in filt.pending() if p.source_id == LID).final
    landmarks, pending = filt.map_estimates()
    assert LID not in landmarks and LID in {q.source_id for q in pending}


def test_a_feature_at_infinity_still_gives_a_finite_bearing_row():
    """rho = 0 (a feature driven out to infinity): the second-order term, defined only for a
    finite point, is left out rather than raising, which would roll back every frame that sees
    the feature from then on."""
    filt, z = _feature_filter()
    off = filt.state.block(idf.feature_key(LID)).offset
    filt.state.x[off + 3] = 0.0
    row = idf.feature_row(filt.port, LID, z, 0.2, SIGMA, second_order=True)
    assert row.R == SIGMA**2 and np.all(np.isfinite(row.H)) and math.isfinite(row.innovation)


def test_depth_evidence_tends_to_the_linear_information_in_the_inverse_depth():
    # Cameras passing a point 85 m away: the evidence against infinity is the exact likelihood
    # ratio; the linearized (rho / sigma_rho)^2 of the rays' own information is its limit as the
    # bearings become linear in the inverse depth all the way to zero (a shorter baseline).
    point = np.array([80.0, 30.0])
    w = 1.0 / math.radians(1.0) ** 2

    def evidence_over_linear(step):
        cams = [np.array([step * k, 0.0]) for k in range(8)]
        rays = [(math.atan2(point[1] - c[1], point[0] - c[0]), c[0], c[1], w) for c in cams]
        anchor = cams[0]
        theta, rho = math.atan2(*(point - anchor)[::-1]), 1.0 / float(np.hypot(*(point - anchor)))

        def bearings(r):  # the point moving along the anchor's ray
            q = anchor + np.array([math.cos(theta), math.sin(theta)]) / r
            return np.array([math.atan2(q[1] - c[1], q[0] - c[0]) for c in cams])

        h = 1e-6 * rho
        J = np.column_stack([(bearings(rho + h) - bearings(rho - h)) / (2 * h), np.ones(len(cams))])
        linear = rho**2 / np.linalg.inv(w * J.T @ J)[0, 0]
        return delayed.depth_evidence(rays, point) / linear

    errors = [abs(evidence_over_linear(step) - 1.0) for step in (1.0, 0.1, 0.01)]
    assert errors[0] > 0.1 and errors[1] < 0.03 and errors[2] < 0.003


def test_a_point_on_the_line_of_motion_has_no_depth_evidence():
    # Rays all along the motion: a point just ahead of the last camera fits them exactly, as
    # well as infinity does; linearized there, its depth would look well fixed.
    w = 1.0 / SIGMA**2
    rays = [(0.0, 0.6 * k, 0.0, w) for k in range(6)]
    assert delayed.depth_evidence(rays, np.array([3.4, 0.0])) == pytest.approx(0.0, abs=1e-9)
    assert delayed.depth_evidence(rays, np.array([3.4, 0.3])) < 0.0  # off the line: worse than infinity


def test_rays_along_the_motion_make_no_feature_when_depth_evidence_is_asked():
    # densemap_range15, seed 5: landmark 66 is seen 6 times in 1 s while the vehicle drives
    # toward it (0.1 deg of true parallax); the rays' least-squares point is 0.5 m ahead of the
    # last camera at 3.2 m instead of 16.5, its linearized relative depth sigma 0.17.
    run = simulate(dataclasses.replace(load_scenario("densemap_range15"), duration_max=50.0), 5)
    plain = run_filter(run, "constrained")
    assert "ray_feature_at_infinity" not in plain.init_counters and 66 in plain.features
    asked = run_filter(run, "constrained", {"ray_feature_min_evidence": 6.63})
    assert asked.init_counters["ray_feature_at_infinity"] == 1
    assert 66 not in asked.features and 66 not in asked.landmarks


def test_ray_feature_min_evidence_must_not_be_negative():
    with pytest.raises(ValueError, match="ray_feature_min_evidence"):
        DelayedParams(ray_feature_min_evidence=-1.0)
