"""Angle wrapping: one definition for the whole project."""
from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap(a):
    """Wrap an angle (scalar or array) to (-pi, pi]."""
    if isinstance(a, np.ndarray):
        w = np.mod(a + math.pi, TWO_PI) - math.pi
        w[w == -math.pi] = math.pi
        return w
    w = math.fmod(a + math.pi, TWO_PI)
    if w < 0.0:
        w += TWO_PI
    w -= math.pi
    return math.pi if w == -math.pi else w
