"""Two-ray intersection in the plane and its first-order Jacobians (docs/method.md#two-ray-geometry).

A sighting is a camera position ``p`` and an absolute ray angle ``theta``. Two sightings meet at
``L = p1 + r1 u1 = p2 + r2 u2``. Jacobian names: ``L_p1 = dL/dp1``, ``L_th1 = dL/dtheta1``, ...
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .angles import wrap

#: Rays closer to parallel than this (|sin(theta2 - theta1)|) are not intersected.
MIN_ABS_SIN = 1e-6


@dataclass(frozen=True, slots=True)
class Intersection:
    point: np.ndarray  # (2,)
    r1: float  # signed range along ray 1
    r2: float  # signed range along ray 2
    parallax: float  # wrap(theta2 - theta1), the camera's rotation angle between the sightings
    L_p1: np.ndarray  # (2, 2)
    L_th1: np.ndarray  # (2,)
    L_p2: np.ndarray  # (2, 2)
    L_th2: np.ndarray  # (2,)

    @property
    def in_front(self) -> bool:
        """Both ranges positive: the point lies in front of the camera on both rays."""
        return self.r1 > 0.0 and self.r2 > 0.0


def intersect(p1, theta1: float, p2, theta2: float) -> Intersection | None:
    """Intersect two rays; ``None`` when they are (nearly) parallel."""
    s = math.sin(theta2 - theta1)
    if abs(s) < MIN_ABS_SIN:
        return None
    c1, s1 = math.cos(theta1), math.sin(theta1)
    c2, s2 = math.cos(theta2), math.sin(theta2)
    dx = p2[0] - p1[0]
    dy = p2[1] - p1[1]
    r1 = (dx * s2 - dy * c2) / s
    r2 = (dx * s1 - dy * c1) / s
    u1 = np.array([c1, s1])
    u2 = np.array([c2, s2])
    n1 = np.array([-s1, c1])
    n2 = np.array([-s2, c2])
    point = np.array([p1[0] + r1 * c1, p1[1] + r1 * s1])
    return Intersection(
        point=point,
        r1=r1,
        r2=r2,
        parallax=wrap(theta2 - theta1),
        L_p1=np.outer(u2, n1) / s,
        L_th1=r1 * u2 / s,
        L_p2=-np.outer(u1, n2) / s,
        L_th2=-r2 * u1 / s,
    )


def two_ray_covariance(ix: Intersection, sigma1: float, sigma2: float) -> np.ndarray:
    """Covariance of the intersection from bearing noise alone (poses known).

    This is the inverse Fisher information of the two rays: no estimator does better from them.
    """
    return sigma1**2 * np.outer(ix.L_th1, ix.L_th1) + sigma2**2 * np.outer(ix.L_th2, ix.L_th2)
