"""A toy sensor, as a newcomer would add one: a compass measuring the vehicle's heading.

This module is everything the sensor needs besides its registration: the sample type (validated
on construction, with its own physical range) and its update model (one row, its Jacobian).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.estimator import vehicle
from service.estimator.angles import wrap
from service.estimator.updater import Row
from service.samples import SampleError


@dataclass(frozen=True, slots=True)
class CompassSample:
    t: float  # s
    heading: float  # rad, counter-clockwise from nav x
    sigma: float = 0.05  # rad

    def __post_init__(self) -> None:
        for name in ("t", "heading", "sigma"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise SampleError(f"{name}: must be a finite number, got {v!r}")
        if not self.sigma > 0:
            raise SampleError(f"sigma: must be > 0, got {self.sigma}")

    def out_of_range(self, limits) -> str | None:
        return "heading" if abs(self.heading) > math.pi + 1e-9 else None


def predict(xv: np.ndarray) -> tuple[float, np.ndarray]:
    """The measured heading and ``Z_x``, its Jacobian with respect to the vehicle state."""
    Z_x = np.zeros(vehicle.N_VEHICLE)
    Z_x[vehicle.PSI] = 1.0
    return float(xv[vehicle.PSI]), Z_x


class CompassUpdate:
    sample_type = CompassSample

    def update(self, filt, s: CompassSample):
        z_hat, Z_x = predict(filt.state.x[: vehicle.N_VEHICLE])
        idx = np.flatnonzero(Z_x)
        return filt.fuse([Row(0, "compass", idx, Z_x[idx], wrap(s.heading - z_hat), s.sigma**2)])
