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

    def propagate(self, state: State, u, dt: float, prior_xv: np.ndarray | None = None) -> None:
        """Predict over ``dt``. ``prior_xv``: the vehicle estimate before the last update, for
        first-estimates Jacobians (Huang, Mourikis, Roumeliotis): the heading column of ``F_x`` is
        then built from the prior estimates, so that the product of the transition matrices maps
        the rotation of the whole map about the origin onto itself and the filter gains no
        spurious information about the unobservable global heading."""
        xv = state.x[: vehicle.N_VEHICLE]
        xv_next, F_x, F_u = vehicle.propagate(xv, u, dt)
        if prior_xv is not None:
            P, V = [vehicle.X, vehicle.Y], [vehicle.VX, vehicle.VY]
            F_x[V, vehicle.PSI] = _perp(xv_next[V] - prior_xv[V])
            F_x[P, vehicle.PSI] = _perp(xv_next[P] - prior_xv[P] - dt * prior_xv[V])
        Q = F_u @ vehicle.input_noise(self.imu_density, dt) @ F_u.T
        state.propagate_vehicle(xv_next, F_x, Q)


def _perp(a: np.ndarray) -> np.ndarray:
    """``J a`` with ``J`` the rotation by +90 deg: the change of ``a`` per unit of heading."""
    return np.array([-a[1], a[0]])
