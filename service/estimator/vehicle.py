"""The paper's 2-D strapdown vehicle model (eqs. 1-2).

State ``x_v = [psi, vx, vy, x, y]``, input ``u = [wz, fxb, fyb]``. The input is held constant
over the interval ``dt`` between IMU samples; heading is integrated exactly and the specific
force is rotated at the mid-interval heading (second order in ``dt``), so an irregular ``dt`` is
handled as it comes.

Jacobians follow Sola's naming: ``F_x = d f / d x_v``, ``F_u = d f / d u``.
"""
from __future__ import annotations

import math

import numpy as np

PSI, VX, VY, X, Y = range(5)
N_VEHICLE = 5
#: Indices of the pose ``[psi, x, y]`` inside the vehicle state: what a bearing sees.
POSE = (PSI, X, Y)


def propagate(xv: np.ndarray, u, dt: float, jacobians: bool = True):
    """Predict the vehicle state over ``dt`` seconds with inputs ``u``.

    Returns ``x_next`` and, if asked, ``(F_x, F_u)``.
    """
    psi, vx, vy, x, y = xv
    wz, fx, fy = u
    psi_mid = psi + 0.5 * wz * dt
    c, s = math.cos(psi_mid), math.sin(psi_mid)
    ax = c * fx - s * fy  # nav-frame acceleration
    ay = s * fx + c * fy
    dt2 = dt * dt
    x_next = np.array(
        [
            psi + wz * dt,
            vx + ax * dt,
            vy + ay * dt,
            x + vx * dt + 0.5 * ax * dt2,
            y + vy * dt + 0.5 * ay * dt2,
        ]
    )
    if not jacobians:
        return x_next
    # d(ax, ay)/dpsi = (-ay, ax); psi_mid moves with wz by dt/2.
    F_x = np.eye(5)
    F_x[VX, PSI] = -ay * dt
    F_x[VY, PSI] = ax * dt
    F_x[X, PSI] = -0.5 * ay * dt2
    F_x[Y, PSI] = 0.5 * ax * dt2
    F_x[X, VX] = dt
    F_x[Y, VY] = dt
    F_u = np.array(
        [
            [dt, 0.0, 0.0],
            [-0.5 * ay * dt2, c * dt, -s * dt],
            [0.5 * ax * dt2, s * dt, c * dt],
            [-0.25 * ay * dt2 * dt, 0.5 * c * dt2, -0.5 * s * dt2],
            [0.25 * ax * dt2 * dt, 0.5 * s * dt2, 0.5 * c * dt2],
        ]
    )
    return x_next, F_x, F_u


def input_noise(noise_density: np.ndarray, dt: float) -> np.ndarray:
    """Covariance of the input noise held over ``dt``.

    The IMU noise is white with the given density (rad/s/sqrt(Hz), m/s^2/sqrt(Hz)); averaged over
    ``dt`` its variance is ``density^2 / dt``. Splitting an interval in two (to fuse a camera
    frame between IMU samples) then adds the same first-order covariance as not splitting it.
    """
    return np.diag(np.square(noise_density) / dt)


def speed_sigma(P_vv: np.ndarray) -> float:
    """The larger standard deviation of the two velocity components."""
    return math.sqrt(max(P_vv[VX, VX], P_vv[VY, VY], 0.0))


def position_sigma(P_vv: np.ndarray) -> float:
    """The larger standard deviation of the two position components."""
    return math.sqrt(max(P_vv[X, X], P_vv[Y, Y], 0.0))
