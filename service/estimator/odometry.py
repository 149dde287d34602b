"""Wheel odometry as the motion input: a wheeled robot with encoders (or velocity commands) and a
camera, no IMU.

Input ``u = [v, w, s]``: forward speed (m/s), yaw rate (rad/s) and the lateral speed ``s``, whose
value is always 0 (a vehicle that does not slip) but whose noise lets the vehicle drift sideways
a little. The input holds over the interval ``dt`` that ends at the sample's time (as an IMU
sample does). Heading is integrated exactly; the body velocity is rotated at the mid-interval
heading (second order in ``dt``, regular at ``w = 0``, unlike the exact arc's ``v / w``).

The vehicle state keeps its layout ``[psi, vx, vy, x, y]``. Under odometry the velocity states
are not integrated but *set*: ``[vx, vy] = R(psi_next) [v, s]``, the input velocity at the new
heading, so whoever reads the state (the output, a later IMU prediction, a body-velocity
measurement) sees the motion being commanded. Their old values do not enter the step: the
velocity columns of ``X_x`` are zero, and their covariance comes entirely from the heading and
the input noise (``X_x[V, PSI] = J v_next``, ``X_u[V, :]``). The lateral-speed noise keeps the
vehicle block positive definite (without it ``[psi, vx, vy]`` would be a function of two noises).

Jacobians: ``X_x = d x_next / d x_v``, ``X_u = d x_next / d u``.
"""
from __future__ import annotations

import math

import numpy as np

from ..samples import OdometrySample
from .vehicle import N_VEHICLE, PSI, VX, VY, X, Y

#: Index names of the odometry input.
V, W, S = range(3)


def propagate(xv: np.ndarray, u, dt: float, jacobians: bool = True):
    """Predict the vehicle state over ``dt`` with odometry ``u = [v, w, s]``.

    Returns ``x_next`` and, if asked, ``(X_x, X_u)``.
    """
    psi, _, _, x, y = xv
    v, w, s = u
    psi_next = psi + w * dt
    psi_mid = psi + 0.5 * w * dt
    cm, sm = math.cos(psi_mid), math.sin(psi_mid)
    cn, sn = math.cos(psi_next), math.sin(psi_next)
    # Navigation-frame velocity at the mid-interval and at the new heading.
    vmx, vmy = cm * v - sm * s, sm * v + cm * s
    vnx, vny = cn * v - sn * s, sn * v + cn * s
    x_next = np.array([psi_next, vnx, vny, x + vmx * dt, y + vmy * dt])
    if not jacobians:
        return x_next
    X_x = np.zeros((N_VEHICLE, N_VEHICLE))
    X_x[PSI, PSI] = 1.0
    X_x[VX, PSI], X_x[VY, PSI] = -vny, vnx
    X_x[X, PSI], X_x[Y, PSI] = -vmy * dt, vmx * dt
    X_x[X, X] = X_x[Y, Y] = 1.0
    X_u = np.array(
        [
            [0.0, dt, 0.0],
            [cn, -vny * dt, -sn],
            [sn, vnx * dt, cn],
            [cm * dt, -0.5 * vmy * dt * dt, -sm * dt],
            [sm * dt, 0.5 * vmx * dt * dt, cm * dt],
        ]
    )
    return x_next, X_x, X_u


def input_noise(density: np.ndarray, dt: float) -> np.ndarray:
    """Covariance of the odometry noise held over ``dt``: white with the given densities
    (m/s/sqrt(Hz), rad/s/sqrt(Hz), m/s/sqrt(Hz)), so its variance over ``dt`` is
    ``density^2 / dt`` and the position variance grows by ``density_v^2`` m^2 per second of
    travel whatever the sample rate (as for the IMU, ``vehicle.input_noise``)."""
    return np.diag(np.square(density) / dt)


#: Default noise densities [speed m/s/sqrt(Hz), yaw rate rad/s/sqrt(Hz), lateral m/s/sqrt(Hz)]:
#: those estimated from the MR.CLAM robots' commanded odometry (docs/real-data.md#noise), a
#: pessimistic start for real encoders.
DEFAULT_DENSITY = (0.047, 0.053, 0.01)


class OdometryMotion:
    """Wheel odometry as the motion input (a ``MotionModel``, see ``measurement``): the
    counterpart of ``ImuMotion`` for a robot with encoders and a camera and no IMU."""

    sample_type = OdometrySample

    def __init__(self, density=DEFAULT_DENSITY, scale=(1.0, 1.0)):
        d = np.asarray(density, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.any(d <= 0):
            raise ValueError("odometry density must be three positive numbers [speed, yaw_rate, lateral]")
        k = np.asarray(scale, dtype=float)
        if k.shape != (2,) or not np.all(np.isfinite(k)) or np.any(k <= 0):
            raise ValueError("odometry scale must be two positive numbers [speed, yaw_rate]")
        self.density = d
        #: Calibration: the true motion is ``scale`` times the reported one (docs/real-data.md).
        self.scale = k

    def propagate(self, xv: np.ndarray, sample: OdometrySample, dt: float, prior_xv: np.ndarray | None = None):
        """``(x_v next, X_x, Q)`` over ``dt``. ``prior_xv``: the vehicle before the last update,
        for first-estimates Jacobians. The position's heading column is then
        ``J (p_next - p_prior)`` and the velocity's ``J v_next`` (velocity does not depend on its
        old value), so that ``X_x`` maps the rotation of the whole world ``N = [1, J v, J p]`` at
        the prior onto the one at the prediction, as ``ImuMotion`` does (docs/estimator.md)."""
        u = (self.scale[0] * sample.v, self.scale[1] * sample.w, 0.0)
        xv_next, X_x, X_u = propagate(xv, u, dt)
        if prior_xv is not None:
            d = xv_next[[X, Y]] - prior_xv[[X, Y]]
            X_x[[X, Y], PSI] = [-d[1], d[0]]
        Q = X_u @ input_noise(self.density, dt) @ X_u.T
        return xv_next, X_x, Q
