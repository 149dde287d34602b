"""The simulated strapdown IMU: the true inputs plus white noise and constant biases."""
from __future__ import annotations

import math

import numpy as np

from service.samples import ImuSample

from .scenario import ImuSpec
from .trajectory import Trajectory


def imu_samples(spec: ImuSpec, truth: Trajectory, rng: np.random.Generator) -> list[ImuSample]:
    """One sample per IMU interval, stamped at its end ``t[k+1]``, reporting ``u[k]``.

    A white noise of density ``d`` averaged over one interval ``1 / rate`` has standard deviation
    ``d sqrt(rate)``: the same variance ``d^2 / dt`` the filter's ``vehicle.input_noise`` assumes.
    The noise is drawn even when the densities are zero, so the stream's use never depends on them.
    """
    std = np.array([spec.gyro_density, spec.accel_density, spec.accel_density]) * math.sqrt(
        spec.rate_hz
    )
    bias = np.array([spec.gyro_bias, *spec.accel_bias])
    measured = truth.u + bias + std * rng.standard_normal(truth.u.shape)
    return [ImuSample(t, *m) for t, m in zip(truth.t[1:].tolist(), measured.tolist())]
