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
    return wrap_float(a)


def wrap_float(a: float, _fmod=math.fmod, _pi=math.pi) -> float:
    """``wrap`` of a float, without the type test (for loops of scalar arithmetic)."""
    w = _fmod(a + _pi, TWO_PI)
    if w < 0.0:
        w += TWO_PI
    w -= _pi
    return _pi if w == -_pi else w
