"""The batched bearing model and row builder against the per-row ones and numerical Jacobians."""
import dataclasses

import numpy as np
import pytest

from service.estimator import bearing
from service.estimator.filter import EkfSlam, FilterConfig
from service.estimator.initializers import make_initializer
from service.estimator.updater import Row, fuse
from service.samples import ImuSample

from .numdiff import jacobian

RNG = np.random.default_rng(11)


def _geometry(k: int, heading_sigma: float, pan_max: float):
    """k random poses [psi, x, y], landmarks and pans (drawn in that order from RNG)."""
    poses = RNG.normal(size=(k, 3)) * [heading_sigma, 20, 20]
    lms = RNG.normal(size=(k, 2)) * 20
    pans = RNG.uniform(-pan_max, pan_max, size=k)
    return poses, lms, pans


def test_predict_many_is_predict_bit_for_bit():
    k = 40
    poses, lms, pans = _geometry(k, heading_sigma=3, pan_max=3)
    z, Z_pose, Z_l = bearing.predict_many(poses, lms, pans)
    for i in range(k):
        zi, Zp, Zl = bearing.predict(poses[i], lms[i], pans[i])
        assert z[i] == zi
        assert np.array_equal(Z_pose[i], Zp) and np.array_equal(Z_l[i], Zl)
    assert np.array_equal(bearing.predict_many(poses, lms, pans, jacobians=False), z)
    Zp2, Zl2 = bearing.jacobians_many(poses, lms)
    assert np.array_equal(Zp2, Z_pose) and np.array_equal(Zl2, Z_l)


@pytest.mark.parametrize("trial", range(3))
def test_predict_many_jacobians_against_numerical_differentiation(trial):
    k = 5
    poses, lms, pans = _geometry(k, heading_sigma=2, pan_max=1)
    _, Z_pose, Z_l = bearing.predict_many(poses, lms, pans)
    for i in range(k):
        num_pose = jacobian(lambda p: bearing.predict_many(p[None], lms[i : i + 1], pans[i : i + 1], False),
                            poses[i], angular_output=True)
        num_l = jacobian(lambda l: bearing.predict_many(poses[i : i + 1], l[None], pans[i : i + 1], False),
                         lms[i], angular_output=True)
        np.testing.assert_allclose(Z_pose[i], num_pose[0], atol=1e-7)
        np.testing.assert_allclose(Z_l[i], num_l[0], atol=1e-7)


def test_predict_many_refuses_a_landmark_on_the_camera():
    with pytest.raises(ValueError, match="coincides"):
        bearing.predict_many([[0.0, 1.0, 2.0], [0.0, 0.0, 0.0]], [[5.0, 5.0], [0.0, 0.0]], [0.0, 0.0])


@pytest.mark.parametrize("jacobians", ["fej", "standard"])
def test_bearing_rows_are_bearing_row_bit_for_bit(jacobians):
    cfg = FilterConfig(x0=(0.1, 2.0, 0.5, 0.0, 0.0), P0_sigma=(0.02, 0.1, 0.1, 0.3, 0.3), jacobians=jacobians)
    filt = EkfSlam(cfg, make_initializer("constrained"), t0=0.0)
    filt.insert_landmark(3, [12.0, 8.0], np.eye(2))
    clones = []
    for j in range(4):
        filt.predict(ImuSample(0.01 * (j + 1), 0.1, 0.2, 0.3))
        clones.append(("clone", j))
        filt.port.clone_pose(clones[-1])
    filt._prior_xv = filt.state.x[:5] - 0.01  # as update() records it before correcting
    filt.state.x[:] += RNG.normal(size=filt.state.n) * 0.05  # estimates moved since first seen
    keys = [clones[0], None, clones[2], clones[3], None]
    zs = RNG.uniform(-3, 3, size=len(keys)).tolist()
    pans = RNG.uniform(-1, 1, size=len(keys)).tolist()
    Rs = RNG.uniform(1e-4, 1e-3, size=len(keys)).tolist()
    rows = filt.bearing_rows(3, "stored", zs, pans, Rs, keys, ("lm", 3))
    assert len(rows) == len(keys)
    for row, z, pan, R, key in zip(rows, zs, pans, Rs, keys):
        ref = filt.bearing_row(3, "stored", z, pan, R, key, ("lm", 3))
        assert (row.source_id, row.kind, row.innovation, row.R) == (ref.source_id, ref.kind, ref.innovation, ref.R)
        assert np.array_equal(row.idx, ref.idx) and np.array_equal(row.H, ref.H)
    assert filt.bearing_rows(3, "stored", [], [], [], [], ("lm", 3)) == []


def test_fuse_sums_repeated_indices_of_a_row():
    """A row that names one state index twice means the sum of its two entries."""
    def state():
        cfg = FilterConfig(x0=(0.1, 2.0, 0.5, 0.0, 0.0), P0_sigma=(0.02, 0.1, 0.1, 0.3, 0.3))
        filt = EkfSlam(cfg, make_initializer("constrained"), t0=0.0)
        filt.insert_landmark(3, [12.0, 8.0], np.eye(2))
        return filt.state

    a, b = state(), state()
    split = Row(3, "landmark", np.array([5, 0, 5, 6]), np.array([0.25, -1.0, 0.5, 0.1]), 0.02, 1e-4)
    joined = Row(3, "landmark", np.array([0, 5, 6]), np.array([-1.0, 0.75, 0.1]), 0.02, 1e-4)
    sa = fuse(a, [split], 1e9, 0.0)
    sb = fuse(b, [joined], 1e9, 0.0)
    assert sa[0].fused and sb[0].fused
    assert sa[0].innovation_variance == pytest.approx(sb[0].innovation_variance, rel=1e-14)
    np.testing.assert_allclose(a.x, b.x, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-12, atol=1e-15)
    assert not np.array_equal(a.P, state().P)  # the update did change the covariance


@pytest.mark.parametrize("jacobians", ["fej", "standard"])
def test_bearings_at_are_bearing_at_bit_for_bit(jacobians):
    cfg = FilterConfig(x0=(0.1, 2.0, 0.5, 0.0, 0.0), P0_sigma=(0.02, 0.1, 0.1, 0.3, 0.3), jacobians=jacobians)
    filt = EkfSlam(cfg, make_initializer("constrained"), t0=0.0)
    filt.insert_landmark(3, [12.0, 8.0], np.eye(2))
    for j in range(3):
        filt.predict(ImuSample(0.01 * (j + 1), 0.1, 0.2, 0.3))
        filt.port.clone_pose(("clone", j))
    filt._prior_xv = filt.state.x[:5] - 0.01
    filt.state.x[:] += RNG.normal(size=filt.state.n) * 0.05
    keys = [("clone", 0), ("clone", 1), None, ("clone", 2)]
    zs = RNG.uniform(-3, 3, size=len(keys)).tolist()
    pans = RNG.uniform(-1, 1, size=len(keys)).tolist()
    point = np.array([9.0, -4.0])
    pose_idx, Z_pose, Z_l, nu = filt.bearings_at(zs, pans, keys, point)
    for i, (z, pan, key) in enumerate(zip(zs, pans, keys)):
        idx_i, Zp, Zl, nu_i = filt.bearing_at(z, pan, key, point)
        assert np.array_equal(pose_idx[i], idx_i)
        assert np.array_equal(Z_pose[i], Zp) and np.array_equal(Z_l[i], Zl) and nu[i] == nu_i
