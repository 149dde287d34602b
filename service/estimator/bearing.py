"""The bearing observation model of a pan-tilt camera (paper eqs. 4-5).

``z = wrap(atan2(yl - y, xl - x) - psi - pan)``. Jacobians: ``Z_pose = dz / d[psi, x, y]`` and
``Z_l = dz / d[xl, yl]``.
"""
from __future__ import annotations

import math

import numpy as np

from .angles import wrap, wrap_float


def predict(pose, landmark, pan: float, jacobians: bool = True):
    """Predicted bearing from ``pose = [psi, x, y]`` to ``landmark = [xl, yl]``.

    Returns ``z`` and, if asked, ``(Z_pose, Z_l)`` as 1-D arrays of length 3 and 2.
    """
    psi, x, y = pose
    dx = landmark[0] - x
    dy = landmark[1] - y
    z = wrap_float(math.atan2(dy, dx) - psi - pan)
    if not jacobians:
        return z
    q = dx * dx + dy * dy
    if q < 1e-18:
        raise ValueError("bearing undefined: landmark coincides with the camera")
    Z_l = np.array([-dy / q, dx / q])
    Z_pose = np.array([-1.0, -Z_l[0], -Z_l[1]])
    return z, Z_pose, Z_l


def absolute_ray(psi: float, pan: float, z: float) -> float:
    """The line of sight in the navigation frame: ``theta = psi + pan + z``."""
    return wrap(psi + pan + z)



def predict_many(poses, landmarks, pans, jacobians: bool = True):
    """``predict`` of k bearings at once: ``poses`` (k, 3), ``landmarks`` (k, 2) (or (1, 2): one
    point seen from every pose), ``pans`` (k,).

    Returns ``z`` (k,) and, if asked, ``(Z_pose, Z_l)`` as (k, 3) and (k, 2) arrays; every value
    is bit for bit the one ``predict`` gives (the angles go through ``math.atan2`` one by one:
    numpy's vectorized arctan2 may round differently).
    """
    poses = np.asarray(poses, dtype=float)
    landmarks = np.asarray(landmarks, dtype=float)
    dx = landmarks[:, 0] - poses[:, 1]
    dy = landmarks[:, 1] - poses[:, 2]
    z = wrap(np.array([math.atan2(b, a) for a, b in zip(dx.tolist(), dy.tolist())]) - poses[:, 0] - pans)
    if not jacobians:
        return z
    return (z, *_jacobians(dx, dy))


def jacobians_many(poses, landmarks):
    """The Jacobians ``(Z_pose, Z_l)`` of ``predict_many`` alone (the pan does not enter them)."""
    poses = np.asarray(poses, dtype=float)
    landmarks = np.asarray(landmarks, dtype=float)
    return _jacobians(landmarks[:, 0] - poses[:, 1], landmarks[:, 1] - poses[:, 2])


def _jacobians(dx: np.ndarray, dy: np.ndarray):
    q = dx * dx + dy * dy
    if (q < 1e-18).any():
        raise ValueError("bearing undefined: landmark coincides with the camera")
    Z_l = np.empty((dx.size, 2))
    Z_l[:, 0] = -dy / q
    Z_l[:, 1] = dx / q
    Z_pose = np.empty((dx.size, 3))
    Z_pose[:, 0] = -1.0
    Z_pose[:, 1:] = -Z_l
    return Z_pose, Z_l


def second_order_variance(d, cov_d) -> float:
    """The second-order term of a bearing to a point at ``d`` relative to the camera (rad^2):
    ``tr((Z_dd Sigma)^2) / 2``, what the second-order EKF adds to the innovation's variance
    (Gelb 1974), with ``Z_dd`` the Hessian of ``atan2(d)`` and ``Sigma = cov_d`` the covariance
    (2, 2) of ``d``. For ``Sigma = s^2 I`` it is ``(s / |d|)^4``: negligible for a point and a
    camera known to a few percent of the range, larger than a 1 deg bearing's own variance from
    a fifth of it (a loop closing after a long drift, a point passed at a few metres), where one
    linearized bearing claims far more than it holds."""
    return float(second_order_variances(np.reshape(d, (1, 2)), np.reshape(cov_d, (1, 2, 2)))[0])


#: The variance of an angle spread uniformly over the circle: what no bearing's can exceed.
UNIFORM_ANGLE_VARIANCE = math.pi**2 / 3.0


def bounded_second_order(term, first_order):
    """The part of second-order terms ``term`` that a bearing's variance can take on top of its
    first-order innovation variance ``first_order`` (both rad^2, scalars or arrays): never past
    an angle's uniform variance (pi^2 / 3). Where the first-order variance is already near that
    (a vehicle lost by tens of metres after an outage), the expansion means nothing, and an
    unbounded term would keep the bearings from ever relocalizing the vehicle."""
    return np.minimum(term, np.maximum(UNIFORM_ANGLE_VARIANCE - np.asarray(first_order, dtype=float), 0.0))


def linear_enough(own_variance, max_spread_deg: float) -> np.ndarray:
    """Whether bearings whose landmark alone spreads their prediction by ``own_variance``
    (rad^2, ``Z_l P_ll Z_l^T``, an array) can be fused by a linearized update: a spread under
    ``max_spread_deg`` degrees (``FilterConfig.max_landmark_spread``; callers skip the test when
    it is 0, off). A ray feature
    passed at a few metres with its depth uncertain by several took innovations of 90-125
    degrees at NIS 1-3 and came out overconfident for the rest of the run (webmap_fast's
    landmark 14; docs/estimator.md). A lost vehicle is not such a case: its landmarks are known,
    the spread is the vehicle's, and their bearings relocalize it."""
    return np.asarray(own_variance, dtype=float) <= math.radians(max_spread_deg) ** 2


def second_order_variances(d, cov_d) -> np.ndarray:
    """``second_order_variance`` of k bearings at once: ``d`` (k, 2), ``cov_d`` (k, 2, 2)."""
    d = np.asarray(d, dtype=float)
    S = np.asarray(cov_d, dtype=float)
    dx, dy = d[:, 0], d[:, 1]
    q = dx * dx + dy * dy
    if (q < 1e-18).any():
        raise ValueError("bearing undefined: the point is at the camera")
    # Z_dd = [[a, b], [b, -a]] / q^2; with M = Z_dd Sigma, tr(M M) = m11^2 + 2 m12 m21 + m22^2.
    a, b = 2.0 * dx * dy, dy * dy - dx * dx
    p, r, s = S[:, 0, 0], 0.5 * (S[:, 0, 1] + S[:, 1, 0]), S[:, 1, 1]
    m11, m12 = a * p + b * r, a * r + b * s
    m21, m22 = b * p - a * r, b * r - a * s
    return 0.5 * (m11 * m11 + 2.0 * m12 * m21 + m22 * m22) / (q * q) ** 2
