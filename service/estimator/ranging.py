"""The range to a landmark (some cameras and radios give it beside the bearing), and a landmark
placed directly from one range and bearing.

``r = |l - p|`` from the camera position ``p = [x, y]`` to the landmark ``l``. Jacobians:
``Z_pose = dr / d[psi, x, y]`` (zero heading column: a range does not see heading) and
``Z_l = dr / d[xl, yl]``. ``from_range_bearing`` inverts range and bearing into a point,
``l = p + r [cos theta, sin theta]`` with ``theta = psi + pan + z``, with ``L_pose`` and
``L_z = dl / d[z, r]``: a range makes a landmark observable from one sighting, so no delayed
initializer is needed for it.
"""
from __future__ import annotations

import math

import numpy as np


def predict(pose, landmark, jacobians: bool = True):
    """Predicted range from ``pose = [psi, x, y]`` to ``landmark = [xl, yl]``.

    Returns ``r`` and, if asked, ``(Z_pose, Z_l)`` as 1-D arrays of length 3 and 2.
    """
    dx = landmark[0] - pose[1]
    dy = landmark[1] - pose[2]
    r = math.hypot(dx, dy)
    if not jacobians:
        return r
    if r < 1e-9:
        raise ValueError("range Jacobian undefined: landmark coincides with the camera")
    Z_l = np.array([dx / r, dy / r])
    Z_pose = np.array([0.0, -Z_l[0], -Z_l[1]])
    return r, Z_pose, Z_l


def from_range_bearing(pose, pan: float, z: float, r: float):
    """The landmark seen at bearing ``z`` and range ``r`` from ``pose = [psi, x, y]``.

    Returns ``(l, L_pose, L_z)``: the point (2,), ``dl / d[psi, x, y]`` (2, 3) and
    ``dl / d[z, r]`` (2, 2).
    """
    psi, x, y = pose
    th = psi + pan + z
    c, s = math.cos(th), math.sin(th)
    l = np.array([x + r * c, y + r * s])
    L_pose = np.array([[-r * s, 1.0, 0.0], [r * c, 0.0, 1.0]])
    L_z = np.array([[-r * s, c], [r * c, s]])
    return l, L_pose, L_z
