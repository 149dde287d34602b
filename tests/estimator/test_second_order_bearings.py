"""``FilterConfig.second_order_bearings``: a mapped landmark's bearing from the vehicle gets the
bearing's second-order term in its variance."""
import dataclasses
import math

import numpy as np
import pytest

from service.estimator import bearing
from service.estimator.filter import EkfSlam, FilterConfig
from service.estimator.initializers import make_initializer
from service.samples import BearingFrame

LANDMARKS = {3: np.array([12.0, 8.0]), 7: np.array([-5.0, 14.0]), 9: np.array([30.0, -6.0])}
SIGMA = 0.01


def test_the_batched_second_order_variances_are_the_trace_formula_row_by_row():
    rng = np.random.default_rng(5)
    d = rng.normal(size=(6, 2)) * 20.0
    A = rng.normal(size=(6, 2, 2))
    S = A @ np.swapaxes(A, 1, 2)
    got = bearing.second_order_variances(d, S)
    for i in range(6):
        dx, dy = d[i]
        q = dx * dx + dy * dy
        H = np.array([[2 * dx * dy, dy * dy - dx * dx], [dy * dy - dx * dx, -2 * dx * dy]]) / q**2
        assert got[i] == pytest.approx(0.5 * np.trace(H @ S[i] @ H @ S[i]), rel=1e-12)
        assert bearing.second_order_variance(d[i], S[i]) == got[i]


def drifted_filter(second_order: bool, sigmas=(0.02, 0.1, 0.1, 3.0, 2.0), max_landmark_spread=0.0) -> EkfSlam:
    """Mapped landmarks, then a vehicle whose position is known to a few metres only (a loop about
    to close after a drift), with a correlated landmark-vehicle block."""
    cfg = FilterConfig(sigma_bearing=SIGMA, second_order_bearings=second_order, max_landmark_spread=max_landmark_spread)
    filt = EkfSlam(cfg, make_initializer("constrained"), t0=0.0)
    for lid, lm in LANDMARKS.items():
        filt.insert_landmark(lid, lm + 0.3, np.array([[2.0, 0.3], [0.3, 1.0]]))
    filt.state.inflate_vehicle(list(sigmas))
    return filt


def frame(filt: EkfSlam, order=tuple(LANDMARKS)) -> BearingFrame:
    pose = filt.state.x[[0, 3, 4]]
    return BearingFrame(0.0, 0.0, tuple((lid, float(bearing.predict(pose, LANDMARKS[lid], 0.0, False)) + 0.002)
                                        for lid in order), sigma=SIGMA)


def expected_variances(filt: EkfSlam, extra: bool) -> dict[int, float]:
    """H P H^T + sigma^2 (+ the second-order term of landmark minus camera, up to an angle's
    uniform variance pi^2 / 3) of each bearing, from the state before the frame, read
    independently of the update's code."""
    st = filt.state
    out = {}
    D = np.hstack([np.eye(2), -np.eye(2)])
    for lid in LANDMARKS:
        key = filt.landmarks[lid]
        row = filt.bearing_row(lid, "landmark", 0.0, 0.0, SIGMA**2, None, key)
        S = float(row.H @ st.sub_cov(row.idx) @ row.H) + SIGMA**2
        if extra:
            o = st.block(key).offset
            C = st.sub_cov(np.array([o, o + 1, 3, 4]))
            term = bearing.second_order_variance(st.mean(key) - st.x[3:5], D @ C @ D.T)
            S += min(term, max(math.pi**2 / 3 - S, 0.0))
        out[lid] = S
    return out


@pytest.mark.parametrize("second_order", [False, True])
def test_a_mapped_landmarks_bearing_variance_has_the_second_order_term_when_asked(second_order):
    filt = drifted_filter(second_order)
    expected = expected_variances(filt, second_order)
    plain = expected_variances(filt, False)
    if second_order:  # 3 m of the vehicle's position at 12-30 m: not negligible next to SIGMA^2
        assert all(expected[lid] > plain[lid] + 0.2 * SIGMA**2 for lid in LANDMARKS)
    # Fused one after the other, so only the first bearing sees the state read above.
    res = filt.update(frame(filt))
    first = res.statuses[0]
    assert first.source_id == 3 and first.kind == "landmark"
    assert first.innovation_variance == pytest.approx(expected[3], rel=1e-9)


def test_a_lost_vehicles_bearing_variance_stops_at_an_angles_uniform_variance():
    # 40 m of position sigma after an outage, a heading known to 1 rad: the term alone would be
    # (40 / 12)^4 rad^2; it only fills what the first-order variance leaves below pi^2 / 3, so
    # the bearings still relocalize the vehicle (tests/reliability: a clock jump, a restore).
    filt = drifted_filter(True, sigmas=(1.0, 0.1, 0.1, 40.0, 40.0), max_landmark_spread=45.0)
    expected = expected_variances(filt, True)
    plain = expected_variances(filt, False)
    # Landmarks 3 and 7 (12-15 m): the first-order variance is already over the bound, nothing is
    # added; landmark 9 (30 m): the term fills it up to the bound exactly.
    assert all(plain[lid] > math.pi**2 / 3 and expected[lid] == plain[lid] for lid in (3, 7))
    assert plain[9] < math.pi**2 / 3 and expected[9] == pytest.approx(math.pi**2 / 3, rel=1e-12)
    res = filt.update(frame(filt, order=(9, 3, 7)))
    assert res.statuses[0].source_id == 9
    # Their spread is the vehicle's, not the landmarks': fusable under max_landmark_spread.
    assert [s.reason for s in res.statuses] == ["fused"] * 3
    assert res.statuses[0].innovation_variance == pytest.approx(math.pi**2 / 3, rel=1e-9)


def test_second_order_bearings_must_be_a_boolean():
    with pytest.raises(ValueError, match="second_order_bearings"):
        dataclasses.replace(FilterConfig(), second_order_bearings="yes").validate()


@pytest.mark.parametrize("position_sigma, bounded", [(1.0, False), (12.0, True)])
def test_a_ray_features_bearing_variance_has_the_same_bound(position_sigma, bounded):
    # A forward camera's map is all ray features (no landmark row to relocalize on): their rows
    # take the term under the same bound as a landmark's, or a lost vehicle never relocalizes.
    from service.estimator import inverse_depth as idp
    from service.estimator.initializers import inverse_depth as idf

    filt = EkfSlam(FilterConfig(sigma_bearing=SIGMA), make_initializer("constrained"), t0=0.0)
    port = filt.port
    idf.start_feature(port, 4, 0.3, 0.0, SIGMA, idf.InverseDepthParams(rho0=0.1, sigma_rho=0.02))
    filt.state.inflate_vehicle([0.05, 0.1, 0.1, position_sigma, position_sigma])
    plain = idf.feature_row(port, 4, 0.31, 0.0, SIGMA)
    row = idf.feature_row(port, 4, 0.31, 0.0, SIGMA, second_order=True)
    assert plain.R == SIGMA**2 and (row.H == plain.H).all()
    first_order = float(row.H @ filt.state.sub_cov(row.idx) @ row.H) + SIGMA**2
    o = port.offset(idf.feature_key(4))
    term = idp.second_order_variance(port.mean(idf.feature_key(4)), filt.state.x[3:5],
                                     filt.state.sub_cov(np.array([o, o + 1, o + 2, o + 3, 3, 4])))
    if bounded:  # 12 m of position at 10 m of depth: the expansion would pass the circle's variance
        assert first_order < math.pi**2 / 3 < first_order + term
        assert first_order - SIGMA**2 + row.R == pytest.approx(math.pi**2 / 3, rel=1e-12)
    else:
        assert first_order + term < math.pi**2 / 3
        assert row.R == pytest.approx(SIGMA**2 + term, rel=1e-12) and term > 0.1 * SIGMA**2


@pytest.mark.parametrize("landmark_sigma, fused", [(0.5, True), (5.0, False)])
def test_a_bearing_its_own_landmark_spreads_past_45_degrees_is_not_fused(landmark_sigma, fused):
    # A landmark 5 m away known to 5 m: its bearing's prediction spreads over about a radian from
    # the landmark alone, where a linearized update pins the wrong direction to the noise. Known
    # to 0.5 m (6 degrees) it is fused as usual.
    filt = EkfSlam(FilterConfig(sigma_bearing=SIGMA, max_landmark_spread=45.0), make_initializer("constrained"), t0=0.0)
    filt.insert_landmark(1, np.array([5.0, 0.5]), np.eye(2) * landmark_sigma**2)
    x, P = filt.state.x.copy(), filt.state.P.copy()
    res = filt.update(BearingFrame(0.0, 0.0, ((1, 0.3),), sigma=SIGMA))
    (status,) = res.statuses
    assert status.fused is fused and status.reason == ("fused" if fused else "nonlinear")
    assert math.isfinite(status.nis)  # the record still says what the bearing was
    if not fused:
        assert (filt.state.x == x).all() and (filt.state.P == P).all()
        assert filt.counters["rejected_nonlinear"] == 1


def test_a_ray_features_bearing_past_45_degrees_of_its_own_spread_is_not_fused():
    from service.estimator.initializers import inverse_depth as idf

    filt = EkfSlam(FilterConfig(sigma_bearing=SIGMA, max_landmark_spread=45.0), make_initializer("constrained"), t0=0.0)
    port = filt.port
    # Depth 10 m, inverse depth known to 60%: the point spans 6-25 m along the ray; seen from a
    # camera 8 m on and 3 m aside, a few metres from it, its bearing spreads over tens of degrees.
    idf.start_feature(port, 4, 0.0, 0.0, SIGMA, idf.InverseDepthParams(rho0=0.1, sigma_rho=0.06))
    near = idf.feature_row(port, 4, 0.0, 0.0, SIGMA, second_order=True)
    assert near.linear  # along the anchor's ray the depth does not move the bearing
    filt.state.x[3:5] += (8.0, 3.0)
    across = idf.feature_row(port, 4, -1.0, 0.0, SIGMA, second_order=True)
    o = port.offset(idf.feature_key(4))
    own = float(across.H[3:] @ filt.state.sub_cov(np.arange(o, o + 4)) @ across.H[3:])
    assert own > math.radians(45.0) ** 2 and not across.linear


def test_the_spread_limit_is_off_by_default_and_validated():
    filt = EkfSlam(FilterConfig(sigma_bearing=SIGMA), make_initializer("constrained"), t0=0.0)
    filt.insert_landmark(1, np.array([5.0, 0.5]), np.eye(2) * 25.0)
    (status,) = filt.update(BearingFrame(0.0, 0.0, ((1, 0.3),), sigma=SIGMA)).statuses
    assert status.reason != "nonlinear"
    for bad in (-1.0, 200.0, math.nan, True):
        with pytest.raises(ValueError, match="max_landmark_spread"):
            dataclasses.replace(FilterConfig(), max_landmark_spread=bad).validate()
