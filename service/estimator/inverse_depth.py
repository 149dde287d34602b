"""The 2-D inverse-depth parametrization (Civera, Davison, Montiel) and its Jacobians.

Feature ``f = [x0, y0, theta, rho]``: the anchor (camera position at the first sighting), the
ray angle and the inverse depth; the point is ``p = [x0, y0] + [cos theta, sin theta] / rho``.
"""
from __future__ import annotations

import math

import numpy as np

from . import bearing
from .angles import wrap


def predict(pose, f, pan: float, jacobians: bool = True):
    """Bearing of feature ``f`` from ``pose = [psi, x, y]``; Jacobians ``(Z_pose, Z_f)``."""
    psi, xv, yv = pose
    x0, y0, th, rho = f
    c, s = math.cos(th), math.sin(th)
    dx = rho * (x0 - xv) + c
    dy = rho * (y0 - yv) + s
    z = wrap(math.atan2(dy, dx) - psi - pan)
    if not jacobians:
        return z
    q = dx * dx + dy * dy
    if q < 1e-18:
        raise ValueError("inverse-depth bearing undefined")
    Z_d = np.array([-dy / q, dx / q])  # dz / d(dx, dy)
    Z_pose = np.array([-1.0, -rho * Z_d[0], -rho * Z_d[1]])
    Z_f = np.array(
        [
            rho * Z_d[0],
            rho * Z_d[1],
            Z_d @ np.array([-s, c]),
            Z_d @ np.array([x0 - xv, y0 - yv]),
        ]
    )
    return z, Z_pose, Z_f


def from_sighting(pose, pan: float, z: float, rho0: float):
    """A new feature from one sighting; ``F_pose = df/d[psi, x, y]`` and ``F_z = df/dz``."""
    psi, x, y = pose
    f = np.array([x, y, psi + pan + z, rho0])
    F_pose = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    F_z = np.array([0.0, 0.0, 1.0, 0.0])
    return f, F_pose, F_z


def to_point(f, jacobians: bool = True):
    """Cartesian point of feature ``f``; Jacobian ``P_f = dp/df`` (2 x 4)."""
    x0, y0, th, rho = f
    c, s = math.cos(th), math.sin(th)
    p = np.array([x0 + c / rho, y0 + s / rho])
    if not jacobians:
        return p
    P_f = np.array([[1.0, 0.0, -s / rho, -c / rho**2], [0.0, 1.0, c / rho, -s / rho**2]])
    return p, P_f


def linearity_index(f, sigma_rho: float, camera_xy) -> float:
    """Civera's linearity index of the inverse-depth to Cartesian conversion, in 2-D.

    ``L = 4 (sigma_rho / rho^2) |cos a| / d``, with ``d`` the distance from the current camera to
    the point and ``a`` the angle between the anchor ray and the current ray to the point.
    """
    x0, y0, th, rho = f
    if rho <= 0.0:
        return math.inf
    p = to_point(f, jacobians=False)
    h = p - np.asarray(camera_xy, dtype=float)
    d = math.hypot(h[0], h[1])
    if d < 1e-9:
        return math.inf
    cos_a = (h[0] * math.cos(th) + h[1] * math.sin(th)) / d
    return 4.0 * (sigma_rho / rho**2) * abs(cos_a) / d




def second_order_variance(f, camera_xy, cov_fp) -> float:
    """``bearing.second_order_variance`` of feature ``f`` seen from a camera at ``camera_xy``;
    ``cov_fp``: the joint covariance (6, 6) of ``f`` and the camera's position, mapped to the
    point relative to the camera through ``to_point``'s Jacobian."""
    point, P_f = to_point(f)
    D = np.hstack([P_f, -np.eye(2)])
    return bearing.second_order_variance(point - np.asarray(camera_xy, dtype=float),
                                         D @ np.asarray(cov_fp, dtype=float) @ D.T)
