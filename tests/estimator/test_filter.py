"""The structured filter against a plain dense EKF, and its behaviour on bad input."""
import dataclasses
import math

import numpy as np
import pytest

from service.estimator import bearing, vehicle
from service.estimator.angles import wrap
from service.estimator.filter import EkfSlam, FilterConfig, TimeError
from service.estimator.initializers import make_initializer
from service.estimator.sequencer import Sequencer
from service.samples import BearingFrame, ImuSample, SampleError

LANDMARKS = {3: np.array([12.0, 8.0]), 7: np.array([-5.0, 14.0]), 9: np.array([20.0, -6.0])}
# The textbook EKF has every Jacobian at the latest estimate and first-order variances: compare
# like with like.
CONFIG = FilterConfig(
    x0=(0.1, 2.0, 0.5, 0.0, 0.0), P0_sigma=(0.02, 0.1, 0.1, 0.3, 0.3), gate=1e9, jacobians="standard",
    second_order_bearings=False,
)


def drive(seconds=4.0, imu_rate=100.0, frame_rate=5.0, frame_offset=0.0037, seed=0):
    """A noisy turning motion and bearings to the three landmarks, as two time-ordered streams."""
    rng = np.random.default_rng(seed)
    truth = np.array(CONFIG.x0)
    imu, frames, t = [], [], 0.0
    next_frame = frame_offset
    dt = 1.0 / imu_rate
    for k in range(int(seconds * imu_rate)):
        u = np.array([0.2 * math.sin(0.5 * t), 0.3, 0.6])
        t_next = (k + 1) * dt
        while next_frame <= t_next:
            xf = vehicle.propagate(truth, u, next_frame - t, jacobians=False)
            obs = tuple(
                (lid, wrap(bearing.predict(xf[[0, 3, 4]], lm, 0.4, False) + rng.normal(0, 0.01)))
                for lid, lm in LANDMARKS.items()
            )
            frames.append(BearingFrame(next_frame, 0.4, obs))
            next_frame += 1.0 / frame_rate
        truth = vehicle.propagate(truth, u, dt, jacobians=False)
        imu.append(ImuSample(t_next, *(u + rng.normal(0, 0.05, 3))))
        t = t_next
    return imu, frames


def structured_filter():
    filt = EkfSlam(CONFIG, make_initializer("constrained"), t0=0.0)
    for lid, lm in LANDMARKS.items():
        filt.insert_landmark(lid, lm + 0.5, np.eye(2) * 4.0)
    return filt


class DenseEkf:
    """The textbook EKF on the full state: F P F^T over everything, stacked dense update."""

    def __init__(self):
        ids = list(LANDMARKS)
        self.slot = {lid: 5 + 2 * i for i, lid in enumerate(ids)}
        self.x = np.concatenate([CONFIG.x0, *[LANDMARKS[i] + 0.5 for i in ids]])
        n = self.x.size
        self.P = np.zeros((n, n))
        self.P[:5, :5] = np.diag(np.square(CONFIG.P0_sigma))
        self.P[5:, 5:] = np.eye(n - 5) * 4.0
        self.t = 0.0

    def predict(self, imu, t_end):
        dt = t_end - self.t
        if dt <= 0:
            return
        n = self.x.size
        xv, F_x, F_u = vehicle.propagate(self.x[:5], (imu.wz, imu.fx, imu.fy), dt)
        F = np.eye(n)
        F[:5, :5] = F_x
        G = np.zeros((n, 3))
        G[:5] = F_u
        self.P = F @ self.P @ F.T + G @ vehicle.input_noise(np.array(CONFIG.imu_density), dt) @ G.T
        self.x[:5] = xv
        self.t = t_end

    def update(self, frame):
        n = self.x.size
        H = np.zeros((len(frame.obs), n))
        nu = np.zeros(len(frame.obs))
        for i, (lid, z) in enumerate(frame.obs):
            o = self.slot[lid]
            zh, Z_pose, Z_l = bearing.predict(self.x[[0, 3, 4]], self.x[o : o + 2], frame.pan)
            H[i, [0, 3, 4]] = Z_pose
            H[i, o : o + 2] = Z_l
            nu[i] = wrap(z - zh)
        S = H @ self.P @ H.T + np.eye(len(nu)) * CONFIG.sigma_bearing**2
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ nu
        I_KH = np.eye(n) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + K @ K.T * CONFIG.sigma_bearing**2


def test_structured_filter_equals_dense_ekf():
    imu, frames = drive()
    filt, dense = structured_filter(), DenseEkf()
    seq = Sequencer(filt)
    fi = 0
    for s in imu:
        while fi < len(frames) and frames[fi].t <= s.t:
            seq.add_measurement(frames[fi])
            dense.predict(s, frames[fi].t)
            dense.update(frames[fi])
            fi += 1
        seq.add_motion(s)
        dense.predict(s, s.t)
    assert fi == len(frames) > 10
    order = [0, 1, 2, 3, 4] + [filt.state.block(("lm", lid)).offset + k for lid in LANDMARKS for k in (0, 1)]
    np.testing.assert_allclose(filt.state.x[order], dense.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(filt.state.P[np.ix_(order, order)], dense.P, rtol=0, atol=1e-9)
    # The bearings were informative: the comparison is not between two idle filters.
    for lid in LANDMARKS:
        assert np.trace(filt.state.cov(("lm", lid))) < 0.5 * 8.0


def snapshot(filt):
    return filt.t, filt.state.n, filt.state.x.copy(), filt.state.P.copy(), dict(filt.landmarks)


def assert_unchanged(filt, snap):
    t, n, x, P, lms = snap
    assert filt.t == t and filt.state.n == n and filt.landmarks == lms
    np.testing.assert_array_equal(filt.state.x, x)
    np.testing.assert_array_equal(filt.state.P, P)


def test_time_going_backwards_is_rejected_and_changes_nothing():
    filt = structured_filter()
    filt.predict(ImuSample(0.01, 0.0, 0.1, 0.0))
    snap = snapshot(filt)
    with pytest.raises(TimeError, match="backwards"):
        filt.predict(ImuSample(0.005, 0.0, 0.1, 0.0))
    with pytest.raises(TimeError, match="max_dt"):
        filt.predict(ImuSample(5.0, 0.0, 0.1, 0.0))
    with pytest.raises(TimeError, match="predict to it first"):
        filt.update(BearingFrame(0.02, 0.0, ((3, 0.1),)))
    assert_unchanged(filt, snap)


@pytest.mark.parametrize(
    "bad",
    [
        dict(t=float("nan"), wz=0, fx=0, fy=0),
        dict(t=0.1, wz=float("inf"), fx=0, fy=0),
        dict(t=0.1, wz="fast", fx=0, fy=0),
        dict(t=0.1, wz=None, fx=0, fy=0),
    ],
)
def test_bad_imu_samples_are_refused(bad):
    with pytest.raises(SampleError):
        ImuSample(**bad)


@pytest.mark.parametrize(
    "obs, pan, sigma",
    [
        (((1, float("nan")),), 0.0, None),
        (((1, 0.1), (1, 0.2)), 0.0, None),
        ((("a", 0.1),), 0.0, None),
        (((1, 7.0),), 0.0, None),
        (((1, 0.1, 3),), 0.0, None),
        (((1, 0.1),), float("inf"), None),
        (((1, 0.1),), 0.0, -1.0),
        (((-1, 0.1),), 0.0, None),
        ([(i, 0.0) for i in range(5000)], 0.0, None),
    ],
)
def test_bad_frames_are_refused(obs, pan, sigma):
    with pytest.raises(SampleError):
        BearingFrame(0.1, pan, obs, sigma)


def test_wrong_types_leave_the_filter_unchanged():
    filt = structured_filter()
    snap = snapshot(filt)
    with pytest.raises(SampleError):
        filt.predict((0.1, 0.0, 0.0, 0.0))
    with pytest.raises(SampleError):
        filt.update({"t": 0.0})
    assert_unchanged(filt, snap)


def test_unknown_initializer_and_bad_parameters():
    with pytest.raises(ValueError, match="unknown initializer 'magic'"):
        make_initializer("magic")
    with pytest.raises(ValueError, match="alpha_min"):
        make_initializer("constrained", alpha_min=-1.0)
    with pytest.raises(ValueError, match="unexpected keyword"):
        make_initializer("constrained", alpah_min=0.1)
    with pytest.raises(ValueError, match="imu_density"):
        EkfSlam(FilterConfig(imu_density=(0.0, 1.0, 1.0)), make_initializer("constrained"))


def test_outlier_bearing_is_gated_counted_and_not_fused():
    filt = EkfSlam(dataclasses.replace(CONFIG, gate=6.63), make_initializer("constrained"), t0=0.0)
    for lid, lm in LANDMARKS.items():
        filt.insert_landmark(lid, lm, np.eye(2) * 0.01)
    z_good = bearing.predict(filt.state.x[[0, 3, 4]], LANDMARKS[3], 0.0, False)
    z_bad = wrap(bearing.predict(filt.state.x[[0, 3, 4]], LANDMARKS[7], 0.0, False) + 1.0)
    res = filt.update(BearingFrame(0.0, 0.0, ((3, z_good), (7, z_bad))))
    by_id = {s.source_id: s for s in res.statuses}
    assert by_id[3].fused and by_id[3].reason == "fused"
    assert not by_id[7].fused and by_id[7].reason == "gate" and by_id[7].test_ratio > 1
    assert filt.counters["rejected_gate"] == 1 and filt.counters["fused"] == 1


def rotation_nullspace(xv, landmarks):
    """The change of the state under a small rotation of the whole world about the origin."""
    J = np.array([[0.0, -1.0], [1.0, 0.0]])
    n = [1.0, *(J @ xv[1:3]), *(J @ xv[3:5])]
    for lm in landmarks:
        n += list(J @ lm)
    return np.array(n)


def test_fej_transition_maps_the_rotation_nullspace_onto_itself():
    from service.estimator.propagator import ImuMotion

    rng = np.random.default_rng(5)
    prior = rng.normal(size=5) * [1, 2, 2, 10, 10]
    posterior = prior + rng.normal(size=5) * 0.3  # an update moved the estimate
    x_next, X_x, _ = ImuMotion((0.01, 0.1, 0.1)).propagate(posterior, ImuSample(0.01, 0.3, 0.5, -0.2), 0.01,
                                                            prior_xv=prior)
    np.testing.assert_allclose(
        X_x @ rotation_nullspace(prior, []), rotation_nullspace(x_next, []), atol=1e-12
    )


def test_fej_bearing_row_is_blind_to_a_rotation_of_the_world():
    cfg = dataclasses.replace(CONFIG, jacobians="fej")
    filt = EkfSlam(cfg, make_initializer("constrained"), t0=0.0)
    filt.insert_landmark(3, LANDMARKS[3], np.eye(2))
    first = filt.state.first_estimate(("lm", 3)).copy()
    filt.predict(ImuSample(0.01, 0.1, 0.2, 0.3))
    prior = filt.state.x[:5].copy()
    filt._prior_xv = prior  # as update() records it before correcting
    filt.state.x[5:7] += [0.7, -0.4]  # the landmark estimate moved since it was first seen
    row = filt.bearing_row(3, "landmark", 0.0, 0.0, 1e-4, None, ("lm", 3))
    N = rotation_nullspace(prior, [first])
    H = np.zeros(7)
    H[row.idx] = row.H
    assert abs(H @ N) < 1e-12
    # The standard Jacobian at the moved estimate is not: that is the spurious information.
    filt.fej = False
    row = filt.bearing_row(3, "landmark", 0.0, 0.0, 1e-4, None, ("lm", 3))
    H[:] = 0
    H[row.idx] = row.H
    assert abs(H @ N) > 1e-3
