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
velocity columns of ``F_x`` are zero, and their covariance comes entirely from the heading and
the input noise (``F_x[V, PSI] = J v_next``, ``F_u[V, :]``). The lateral-speed noise keeps the
vehicle block positive definite (without it ``[psi, vx, vy]`` would be a function of two noises).

Jacobians follow the project's naming: ``F_x = d f / d x_v``, ``F_u = d f / d u``.
"""
from __future__ import annotations

import math

import numpy as np

from .state import State
from .vehicle import N_VEHICLE, PSI, VX, VY, X, Y

#: Index names of the odometry input.
V, W, S = range(3)


def propagate(xv: np.ndarray, u, dt: float, jacobians: bool = True):
    """Predict the vehicle state over ``dt`` with odometry ``u = [v, w, s]``.

    Returns ``x_next`` and, if asked, ``(F_x, F_u)``.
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
    F_x = np.zeros((N_VEHICLE, N_VEHICLE))
    F_x[PSI, PSI] = 1.0
    F_x[VX, PSI], F_x[VY, PSI] = -vny, vnx
    F_x[X, PSI], F_x[Y, PSI] = -vmy * dt, vmx * dt
    F_x[X, X] = F_x[Y, Y] = 1.0
    F_u = np.array(
        [
            [0.0, dt, 0.0],
            [cn, -vny * dt, -sn],
            [sn, vnx * dt, cn],
            [cm * dt, -0.5 * vmy * dt * dt, -sm * dt],
            [sm * dt, 0.5 * vmx * dt * dt, cm * dt],
        ]
    )
    return x_next, F_x, F_u


def input_noise(density: np.ndarray, dt: float) -> np.ndarray:
    """Covariance of the odometry noise held over ``dt``: white with the given densities
    (m/s/sqrt(Hz), rad/s/sqrt(Hz), m/s/sqrt(Hz)), so its variance over ``dt`` is
    ``density^2 / dt`` and the position variance grows by ``density_v^2`` m^2 per second of
    travel whatever the sample rate (as for the IMU, ``vehicle.input_noise``)."""
    return np.diag(np.square(density) / dt)


class OdometryPropagator:
    """Prediction from odometry, O(n) per sample: the counterpart of ``Propagator``."""

    def __init__(self, density):
        d = np.asarray(density, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.any(d <= 0):
            raise ValueError("odometry_density must be three positive numbers [speed, yaw_rate, lateral]")
        self.density = d

    def propagate(self, state: State, u, dt: float, prior_xv: np.ndarray | None = None) -> None:
        """Predict over ``dt``. ``prior_xv``: the vehicle before the last update, for
        first-estimates Jacobians. The position's heading column is then ``J (p_next - p_prior)``
        and the velocity's is ``J v_next`` (velocity does not depend on its old value), so that
        ``F_x`` maps the rotation of the whole world ``N = [1, J v, J p]`` at the prior onto the
        one at the prediction, as the IMU propagator does (docs/estimator.md)."""
        xv = state.x[:N_VEHICLE]
        xv_next, F_x, F_u = propagate(xv, u, dt)
        if prior_xv is not None:
            P = [X, Y]
            d = xv_next[P] - prior_xv[P]
            F_x[P, PSI] = [-d[1], d[0]]
        Q = F_u @ input_noise(self.density, dt) @ F_u.T
        state.propagate_vehicle(xv_next, F_x, Q)
