"""The IMU as the motion input: the vehicle model applied to the state, O(n) per sample."""
from __future__ import annotations

import numpy as np

from ..samples import ImuSample
from . import vehicle


class ImuMotion:
    """Yaw rate and specific force drive the strapdown model (``vehicle.propagate``)."""

    sample_type = ImuSample

    def __init__(self, imu_density):
        density = np.asarray(imu_density, dtype=float)
        if density.shape != (3,) or not np.all(np.isfinite(density)) or np.any(density <= 0):
            raise ValueError("imu_density must be three positive numbers [gyro, accel_x, accel_y]")
        self.imu_density = density

    def propagate(self, xv: np.ndarray, sample: ImuSample, dt: float, prior_xv: np.ndarray | None = None):
        """Predict over ``dt``. ``prior_xv``: the vehicle estimate before the last update, for
        first-estimates Jacobians (Huang, Mourikis, Roumeliotis): the heading column of ``X_x`` is
        then built from the prior estimates, so that the product of the transition matrices maps
        the rotation of the whole map about the origin onto itself and the filter gains no
        spurious information about the unobservable global heading."""
        xv_next, X_x, X_u = vehicle.propagate(xv, (sample.wz, sample.fx, sample.fy), dt)
        if prior_xv is not None:
            P, V = [vehicle.X, vehicle.Y], [vehicle.VX, vehicle.VY]
            X_x[V, vehicle.PSI] = _perp(xv_next[V] - prior_xv[V])
            X_x[P, vehicle.PSI] = _perp(xv_next[P] - prior_xv[P] - dt * prior_xv[V])
        Q = X_u @ vehicle.input_noise(self.imu_density, dt) @ X_u.T
        return xv_next, X_x, Q


def _perp(a: np.ndarray) -> np.ndarray:
    """``J a`` with ``J`` the rotation by +90 deg: the change of ``a`` per unit of heading."""
    return np.array([-a[1], a[0]])
