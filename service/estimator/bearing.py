"""The bearing observation model of a pan-tilt camera (paper eqs. 4-5).

``z = wrap(atan2(yl - y, xl - x) - psi - pan)``. Jacobians: ``Z_pose = dz / d[psi, x, y]`` and
``Z_l = dz / d[xl, yl]``.
"""
from __future__ import annotations

import math

import numpy as np

from .angles import wrap


def predict(pose, landmark, pan: float, jacobians: bool = True):
    """Predicted bearing from ``pose = [psi, x, y]`` to ``landmark = [xl, yl]``.

    Returns ``z`` and, if asked, ``(Z_pose, Z_l)`` as 1-D arrays of length 3 and 2.
    """
    psi, x, y = pose
    dx = landmark[0] - x
    dy = landmark[1] - y
    z = wrap(math.atan2(dy, dx) - psi - pan)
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
