"""Odometry as the motion input, the body-velocity measurement and the range: each model's
Jacobians against numerical differentiation, and their use in the filter."""
import math

import numpy as np
import pytest

from service.estimator import body_velocity, odometry, ranging
from service.estimator.bearing_update import BearingUpdate
from service.estimator.filter import EkfSlam, FilterConfig
from service.estimator.initializers import make_initializer
from service.estimator.state import StateError
from service.samples import BearingFrame, OdometrySample, SampleError

from .numdiff import jacobian

RNG = np.random.default_rng(11)


@pytest.mark.parametrize("trial", range(5))
def test_odometry_jacobians(trial):
    xv = RNG.normal(size=5) * [2, 1, 1, 10, 10]
    u = RNG.normal(size=3) * [0.5, 0.5, 0.05]
    dt = RNG.uniform(0.001, 0.5)
    _, X_x, X_u = odometry.propagate(xv, u, dt)
    np.testing.assert_allclose(X_x, jacobian(lambda s: odometry.propagate(s, u, dt, False), xv), atol=1e-8)
    np.testing.assert_allclose(X_u, jacobian(lambda v: odometry.propagate(xv, v, dt, False), u), atol=1e-8)


def test_odometry_integrates_a_circle_and_sets_the_velocity():
    v, w, dt = 0.2, 0.4, 0.015
    xv = np.zeros(5)
    for _ in range(round(2 * math.pi / w / dt)):
        xv = odometry.propagate(xv, (v, w, 0.0), dt, jacobians=False)
    # Back at the start of a circle of radius v / w = 0.5 m (the step count rounds the period).
    assert math.hypot(xv[3], xv[4]) < 2e-3
    assert xv[1:3] == pytest.approx([v * math.cos(xv[0]), v * math.sin(xv[0])])


def _filter(density=odometry.DEFAULT_DENSITY, sigma_range=0.15, updates=None, **kw):
    """A filter driven by odometry, with camera bearings (and ranges) as its update."""
    cfg = FilterConfig(**kw)
    return EkfSlam(cfg, make_initializer("inverse-depth"), t0=0.0, motion=odometry.OdometryMotion(density),
                   updates=updates or [BearingUpdate(sigma_range)])


def test_odometry_prediction_grows_covariance_as_a_density_and_stays_positive_definite():
    f = _filter(density=(0.05, 0.02, 0.01))
    for k in range(1, 101):  # 10 s straight ahead at 0.1 m/s
        f.predict(OdometrySample(0.1 * k, 0.1, 0.0))
    P = f.vehicle_cov
    np.linalg.cholesky(P)
    # Along-track position variance grows by density_v^2 per second (plus the initial 1e-4).
    assert P[3, 3] == pytest.approx(0.05**2 * 10 + 0.01**2, rel=0.02)
    # Splitting the same motion into finer steps adds the same pose covariance. (The velocity
    # states are set from the held input, whose white noise averaged over dt has variance
    # density^2 / dt: they are as noisy as the last sample, by construction.)
    g = _filter(density=(0.05, 0.02, 0.01))
    for k in range(1, 1001):
        g.predict(OdometrySample(0.01 * k, 0.1, 0.0))
    pose = np.ix_([0, 3, 4], [0, 3, 4])
    np.testing.assert_allclose(g.vehicle_cov[pose], P[pose], rtol=0.02, atol=1e-9)


def test_odometry_fej_transition_maps_the_world_rotation_onto_itself():
    # F N_k = N_{k+1} for N = [1, J v, J p] (docs/estimator.md#first-estimates-jacobians-default).
    motion = odometry.OdometryMotion((0.05, 0.02, 0.01))
    xv = np.array([0.3, 0.1, 0.05, 1.0, 2.0])
    prior = np.array([0.29, 0.1, 0.04, 0.98, 2.01])
    xv_next, X_x, Q = motion.propagate(xv, OdometrySample(0.1, 0.2, 0.1), 0.1, prior)
    N = np.array([1.0, -prior[2], prior[1], -prior[4], prior[3]])
    N_next = np.array([1.0, -xv_next[2], xv_next[1], -xv_next[4], xv_next[3]])
    np.testing.assert_allclose(X_x @ N, N_next, atol=1e-12)
    np.linalg.cholesky(Q[np.ix_([0, 3, 4], [0, 3, 4])])
    with pytest.raises(ValueError):
        odometry.OdometryMotion((0.05, 0.0, 0.01))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the deliberate overflow
def test_a_failed_odometry_prediction_rolls_back():
    f = _filter()
    f.predict(OdometrySample(0.1, 0.1, 0.0))
    before = (f.t, f.vehicle.copy(), f.vehicle_cov.copy())
    with pytest.raises(StateError):
        f.predict(OdometrySample(0.2, 1e308, 1e308))
    assert f.t == before[0]
    np.testing.assert_array_equal(f.vehicle, before[1])
    np.testing.assert_array_equal(f.vehicle_cov, before[2])
    assert f.counters["predict_rolled_back"] == 1
    with pytest.raises(SampleError):
        OdometrySample(0.3, float("nan"), 0.0)


def test_a_body_velocity_update_that_fails_after_changing_the_state_rolls_back_whole():
    """Its rollback point keeps no copy of the initializer (``changes_map = False``): the
    vehicle, the landmarks, the candidates and the counters still come back as they were."""
    import dataclasses

    from service.estimator.propagator import ImuMotion
    from service.samples import ImuSample
    from sim.scenario import load_scenario
    from sim.simulate import simulate

    run = simulate(dataclasses.replace(load_scenario("webmap"), duration_max=15.0), 2)
    cfg = FilterConfig()
    model = body_velocity.BodyVelocityUpdate(0.05, 0.02)
    f = EkfSlam(cfg, make_initializer("constrained"), t0=0.0, motion=ImuMotion(cfg.imu_density),
                updates=[BearingUpdate(), model])
    from service.estimator.sequencer import Sequencer

    seq = Sequencer(f)
    for e in run.events():
        seq.add(e)
        if f.landmarks and f.initializer.candidate_count() and not seq.waiting:
            break  # a map and candidates, nothing queued
    assert f.landmarks and f.initializer.candidate_count()
    initializer = f.initializer
    before = (f.state.x.copy(), f.state.P.copy(), dict(f.landmarks), dict(f.counters),
              {lid: len(c.stored) for lid, c in initializer.candidates.items()})
    real = model.update

    def fails_after(filt, sample):
        real(filt, sample)  # the state has changed
        raise ArithmeticError("injected")

    model.update = fails_after
    with pytest.raises(StateError):
        f.update(OdometrySample(f.t, 3.0, 0.0))
    assert f.initializer is initializer
    np.testing.assert_array_equal(f.state.x, before[0])
    np.testing.assert_array_equal(f.state.P, before[1])
    assert f.landmarks == before[2]
    assert {k: v for k, v in f.counters.items() if k != "frames_rolled_back"} == before[3]
    assert {lid: len(c.stored) for lid, c in f.initializer.candidates.items()} == before[4]
    model.update = real
    f.predict(ImuSample(f.t + 0.01, 0.0, 0.0, 0.0))
    assert f.update(OdometrySample(f.t, 3.0, 0.0)).statuses  # and it goes on


@pytest.mark.parametrize("trial", range(5))
def test_body_velocity_jacobians_and_rotation_invariance(trial):
    xv = RNG.normal(size=5) * [2, 1, 1, 10, 10]
    z, Z_x = body_velocity.predict(xv)
    idx = list(body_velocity.STATES)

    def h(s):
        full = xv.copy()
        full[idx] = s
        return body_velocity.predict(full, jacobians=False)

    np.testing.assert_allclose(Z_x, jacobian(h, xv[idx]), atol=1e-8)
    assert math.hypot(*z) == pytest.approx(math.hypot(xv[1], xv[2]))
    N = np.array([1.0, -xv[2], xv[1]])  # a rotation of the world: heading +1, velocity turns
    np.testing.assert_allclose(Z_x @ N, 0.0, atol=1e-12)


def test_body_velocity_update_corrects_speed_beside_an_imu():
    from service.estimator.propagator import ImuMotion

    cfg = FilterConfig(P0_sigma=(0.01, 0.5, 0.5, 0.01, 0.01))
    f = EkfSlam(cfg, make_initializer("inverse-depth"), t0=0.0, motion=ImuMotion(cfg.imu_density),
                updates=[BearingUpdate(), body_velocity.BodyVelocityUpdate(0.05, 0.02)])
    statuses = f.update(OdometrySample(0.0, 1.0, 0.3)).statuses
    assert [s.kind for s in statuses] == ["speed", "lateral"] and all(s.fused for s in statuses)
    assert f.vehicle[1] == pytest.approx(1.0, abs=0.02) and abs(f.vehicle[2]) < 0.02
    assert f.vehicle_cov[1, 1] < 0.05**2 and f.vehicle_cov[2, 2] < 0.02**2 * 1.01
    with pytest.raises(ValueError):
        body_velocity.BodyVelocityUpdate(0.0, 0.02)


@pytest.mark.parametrize("trial", range(5))
def test_range_jacobians(trial):
    pose = RNG.normal(size=3) * [2, 5, 5]
    lm = RNG.normal(size=2) * 5
    r, Z_pose, Z_l = ranging.predict(pose, lm)
    assert r == pytest.approx(math.hypot(*(lm - pose[1:])))
    np.testing.assert_allclose(Z_pose, jacobian(lambda p: ranging.predict(p, lm, False), pose)[0], atol=1e-8)
    np.testing.assert_allclose(Z_l, jacobian(lambda l: ranging.predict(pose, l, False), lm)[0], atol=1e-8)


@pytest.mark.parametrize("trial", range(5))
def test_range_bearing_inversion_and_its_jacobians(trial):
    pose = RNG.normal(size=3) * [2, 5, 5]
    pan, z, r = RNG.uniform(-1, 1), RNG.uniform(-1, 1), RNG.uniform(0.5, 10)
    l, L_pose, L_z = ranging.from_range_bearing(pose, pan, z, r)
    from service.estimator import bearing

    assert bearing.predict(pose, l, pan, jacobians=False) == pytest.approx(z)
    assert ranging.predict(pose, l, False) == pytest.approx(r)
    np.testing.assert_allclose(L_pose, jacobian(lambda p: ranging.from_range_bearing(p, pan, z, r)[0], pose), atol=1e-7)
    np.testing.assert_allclose(L_z, jacobian(lambda q: ranging.from_range_bearing(pose, pan, q[0], q[1])[0], [z, r]), atol=1e-7)


def test_a_range_places_a_new_landmark_at_once_and_then_is_fused():
    f = _filter(sigma_range=0.05, sigma_bearing=0.01)
    truth = np.array([3.0, 1.0])
    z = math.atan2(1.0, 3.0)
    r = float(np.hypot(*truth))
    f.update(BearingFrame(0.0, 0.0, ((7, z),), None, ((7, r),)))
    assert 7 in f.landmarks and f.init_log[-1].method == "range-bearing"
    np.testing.assert_allclose(f.landmark_estimates()[7][0], truth, atol=1e-9)
    P0 = f.landmark_estimates()[7][1].copy()
    for k in range(1, 11):
        f.predict(OdometrySample(0.1 * k, 0.5, 0.0))
    res = f.update(BearingFrame(1.0, 0.0, ((7, math.atan2(1.0, 2.5)),), None, ((7, math.hypot(2.5, 1.0)),)))
    assert [s.kind for s in res.statuses] == ["landmark", "range"] and all(s.fused for s in res.statuses)
    assert np.trace(f.landmark_estimates()[7][1]) < np.trace(P0)


def test_frame_ranges_are_validated():
    with pytest.raises(SampleError, match="no bearing"):
        BearingFrame(0.0, 0.0, ((1, 0.1),), None, ((2, 1.0),))
    with pytest.raises(SampleError, match="must be > 0"):
        BearingFrame(0.0, 0.0, ((1, 0.1),), None, ((1, -1.0),))
    with pytest.raises(SampleError, match="twice"):
        BearingFrame(0.0, 0.0, ((1, 0.1),), None, ((1, 1.0), (1, 2.0)))
