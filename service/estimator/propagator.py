"""Prediction: the vehicle model applied to the state, O(n) per IMU sample."""
from __future__ import annotations

import numpy as np

from . import vehicle
from .state import State


class Propagator:
    def __init__(self, imu_density):
        density = np.asarray(imu_density, dtype=float)
        if density.shape != (3,) or not np.all(np.isfinite(density)) or np.any(density <= 0):
            raise ValueError("imu_density must be three positive numbers [gyro, accel_x, accel_y]")
        self.imu_density = density

    def propagate(self, state: State, u, dt: float) -> None:
        xv_next, F_x, F_u = vehicle.propagate(state.x[: vehicle.N_VEHICLE], u, dt)
        Q = F_u @ vehicle.input_noise(self.imu_density, dt) @ F_u.T
        state.propagate_vehicle(xv_next, F_x, Q)
