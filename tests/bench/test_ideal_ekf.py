"""The ideal-EKF diagnostic (bench/ideal_ekf.py): off, it is the default filter bit for bit; on,
its Jacobians are those of the models at the reference (the simulator's truth), and they keep
the world's rotation unobservable along that reference, as FEJ's do along the first estimates."""
import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

import ideal_ekf  # noqa: E402
from service.estimator import bearing, vehicle  # noqa: E402
from service.estimator.angles import wrap  # noqa: E402
from service.samples import ImuSample  # noqa: E402
from service.estimator.sequencer import Sequencer  # noqa: E402
from sim.evaluation.runner import filter_config_for, models_for, run_filter  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.simulate import simulate  # noqa: E402
from tests.estimator.numdiff import jacobian  # noqa: E402


@pytest.fixture(scope="module")
def run():
    return simulate(dataclasses.replace(load_scenario("webmap_slow_sweep"), duration_max=60.0), 5)


def rotation(xv):
    """The world's rotation about the origin, as a change of the vehicle state [psi, vx, vy, x, y]."""
    return np.array([1.0, -xv[2], xv[1], -xv[4], xv[3]])


def test_off_it_is_the_default_filter(run):
    a = run_filter(run, "constrained")
    b = ideal_ekf.run_reference_filter(run, "default")
    assert len(a.init_log) > 3  # landmarks were committed: the initializer's paths ran
    assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)
    assert a.landmarks.keys() == b.landmarks.keys()


def test_transition_at_the_reference(run):
    ref = ideal_ekf.TruthReference(run)
    motion = ideal_ekf.ReferenceMotion(np.array([0.002, 0.01, 0.01]), ref)
    k = 700
    t0, t1 = float(run.truth_t[k]), float(run.truth_t[k + 1])
    u = run.truth_u[k]
    sample = ImuSample(t1, *u)
    motion.span = (t0, t1)
    estimate = ref.vehicle(t0) + np.array([0.05, 0.3, -0.2, 2.0, -1.0])  # far from the truth
    x_next, X_x, Q = motion.propagate(estimate, sample, t1 - t0)
    # The mean is the estimate's own step; the Jacobian is the model's at the truth.
    assert np.allclose(x_next, vehicle.propagate(estimate, u, t1 - t0, jacobians=False), atol=0, rtol=0)
    a, b = ref.vehicle(t0), ref.vehicle(t1)
    X_num = jacobian(lambda x: vehicle.propagate(x, u, t1 - t0, jacobians=False), a)
    assert np.allclose(X_x, X_num, atol=1e-6)
    X_u = vehicle.propagate(a, u, t1 - t0)[2]
    assert np.allclose(Q, X_u @ vehicle.input_noise(motion.imu_density, t1 - t0) @ X_u.T, atol=0, rtol=1e-15)
    # The rotation of the world at the start maps onto the rotation at the end (exactly).
    assert np.allclose(X_x @ rotation(a), rotation(b), atol=1e-12)


def test_rows_at_the_reference(run):
    """After a run with every part at the truth: each landmark's linearization point is its
    true position, and a bearing row's Jacobian is the model's at the true pose and landmark,
    blind to the world's rotation about the truth."""
    ref = ideal_ekf.TruthReference(run)
    filt = ideal_ekf.ReferenceEkf(filter_config_for(run), ideal_ekf.ReferenceInitializer(), ref,
                                  {"vehicle", "landmarks"}, **models_for(run))
    seq = Sequencer(filt)
    for e in run.events():
        seq.add(e)
    assert len(filt.landmarks) > 3
    lid, key = next(iter(filt.landmarks.items()))
    assert np.array_equal(filt.state.first_estimate(key), run.landmarks[lid])
    filt._prior_xv = ref.vehicle(filt.t).copy()  # as an update at this time sets it
    row = filt.bearing_row(lid, "landmark", 0.1, 0.2, 1e-4, None, key)
    pose = ref.vehicle(filt.t)[list(vehicle.POSE)]
    _, Z_pose, Z_l = bearing.predict(pose, run.landmarks[lid], 0.2)
    assert np.allclose(row.H, np.concatenate([Z_pose, Z_l]), atol=1e-15)
    N = np.concatenate([[1.0, -pose[2], pose[1]], [-run.landmarks[lid][1], run.landmarks[lid][0]]])
    assert abs(row.H @ N) < 1e-9
    # The innovation is still at the estimate.
    z_hat = bearing.predict(filt.state.x[list(vehicle.POSE)], filt.state.mean(key), 0.2, jacobians=False)
    assert row.innovation == pytest.approx(float(wrap(0.1 - z_hat)), abs=1e-12)
    # A commit's (or a marginalized candidate's) rays: Jacobians at the true landmark, the
    # innovations at the point the rays were solved at.
    point = run.landmarks[lid] + np.array([3.0, -2.0])
    filt.rays_of = lid
    _, _, Z_l_rays, nu = filt.bearings_at([0.1], [0.2], [None], point)
    filt.rays_of = None
    assert np.allclose(Z_l_rays[0], Z_l, atol=1e-15)
    z_point = bearing.predict(filt.state.x[list(vehicle.POSE)], point, 0.2, jacobians=False)
    assert nu[0] == pytest.approx(float(wrap(0.1 - z_point)), abs=1e-12)


def test_linear_predictions_at_the_reference(run):
    """``linear``: the IMU step's mean and every innovation from the models linearized at the
    truth, so the filter is the Kalman filter of the linearized system."""
    ref = ideal_ekf.TruthReference(run)
    motion = ideal_ekf.ReferenceMotion(np.array([0.002, 0.01, 0.01]), ref, linear=True)
    k = 700
    t0, t1 = float(run.truth_t[k]), float(run.truth_t[k + 1])
    u = run.imu[k]
    motion.span = (t0, t1)
    a = ref.vehicle(t0).copy()
    estimate = a + np.array([0.05, 0.3, -0.2, 2.0, -1.0])
    x_next, X_x, _ = motion.propagate(estimate, u, t1 - t0)
    assert np.allclose(x_next, vehicle.propagate(a, (u.wz, u.fx, u.fy), t1 - t0, jacobians=False) + X_x @ (estimate - a),
                       atol=1e-12)

    filt = ideal_ekf.ReferenceEkf(filter_config_for(run), ideal_ekf.ReferenceInitializer(), ref,
                                  {"vehicle", "landmarks"}, True, **models_for(run))
    seq = Sequencer(filt)
    for e in run.events():
        seq.add(e)
    lid, key = next(iter(filt.landmarks.items()))
    filt._prior_xv = ref.vehicle(filt.t).copy()
    row = filt.bearing_row(lid, "landmark", 0.1, 0.2, 1e-4, None, key)
    pose_true, lm_true = filt._prior_xv[list(vehicle.POSE)], run.landmarks[lid]
    z_true, Z_pose, Z_l = bearing.predict(pose_true, lm_true, 0.2)
    d_pose = filt.state.x[list(vehicle.POSE)] - pose_true
    d_pose[0] = wrap(d_pose[0])
    expected = wrap(0.1 - z_true) - Z_pose @ d_pose - Z_l @ (filt.state.mean(key) - lm_true)
    assert row.innovation == pytest.approx(float(expected), abs=1e-12)
    assert np.allclose(row.H, np.concatenate([Z_pose, Z_l]), atol=1e-15)
