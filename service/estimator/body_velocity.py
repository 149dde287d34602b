"""A body-velocity measurement (wheel odometry beside an IMU): the vehicle's velocity in its own
frame, forward ``u`` and lateral ``l``.

``[u, l] = R(psi)^T [vx, vy]``. A wheel encoder measures ``u``; a vehicle that does not slip has
``l = 0``, fused as a measurement of its own with its own (usually larger) noise, since it holds
only as well as the tyres grip. Jacobians ``Z_x = d[u, l] / d[psi, vx, vy]`` (2 x 3). ``BodyVelocityUpdate`` is the update model
(``measurement.UpdateModel``) of an ``OdometrySample`` beside an IMU: the sample's forward speed
is fused, its yaw rate is not (the gyro measures that far better). Both are
invariant to a rotation of the whole world (``Z_x [1, J v] = 0``), so they add no information
about the unobservable global heading, whichever linearization point is used.
"""
from __future__ import annotations

import math

import numpy as np

from typing import TYPE_CHECKING

from ..samples import OdometrySample
from .updater import Row
from .vehicle import N_VEHICLE, PSI, VX, VY

if TYPE_CHECKING:  # pragma: no cover
    from .filter import EkfSlam
    from .updater import MeasurementStatus

#: The vehicle states a body velocity depends on.
STATES = (PSI, VX, VY)


def predict(xv, jacobians: bool = True):
    """``[forward, lateral]`` speed of vehicle state ``xv`` and, if asked, ``Z_x`` (2 x 3)."""
    psi, vx, vy = xv[PSI], xv[VX], xv[VY]
    c, s = math.cos(psi), math.sin(psi)
    u = c * vx + s * vy
    lat = -s * vx + c * vy
    z = np.array([u, lat])
    if not jacobians:
        return z
    Z_x = np.array([[lat, c, s], [-u, -s, c]])
    return z, Z_x


def rows(xv, forward: float, sigma_forward: float, sigma_lateral: float,
         xv_lin=None, source_id: int = 0) -> list[Row]:
    """The two update rows of one measured forward speed: ``forward`` with ``sigma_forward``
    and the non-slip ``lateral = 0`` with ``sigma_lateral`` (innovations at ``xv``, Jacobians at
    ``xv_lin``, default ``xv``: the filter passes its prior for first-estimates Jacobians)."""
    z_hat = predict(xv, jacobians=False)
    _, Z_x = predict(xv if xv_lin is None else xv_lin)
    idx = np.array(STATES)
    return [
        Row(source_id, "speed", idx, Z_x[0], float(forward - z_hat[0]), sigma_forward**2),
        Row(source_id, "lateral", idx, Z_x[1], float(-z_hat[1]), sigma_lateral**2),
    ]


#: Default noises: forward speed (m/s) and the non-slip lateral speed (m/s).
SIGMA_FORWARD = 0.05
SIGMA_LATERAL = 0.05


class BodyVelocityUpdate:
    sample_type = OdometrySample
    changes_map = False  # rows on the vehicle only

    def __init__(self, sigma_forward: float = SIGMA_FORWARD, sigma_lateral: float = SIGMA_LATERAL):
        for name, v in (("sigma_forward", sigma_forward), ("sigma_lateral", sigma_lateral)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name}: must be finite and > 0, got {v}")
        self.sigma_forward, self.sigma_lateral = float(sigma_forward), float(sigma_lateral)

    def update(self, filt: "EkfSlam", sample: OdometrySample) -> list["MeasurementStatus"]:
        xv = filt.state.x[:N_VEHICLE]
        return filt.fuse(rows(xv, sample.v, self.sigma_forward, self.sigma_lateral,
                              filt.vehicle_linearization_point()))
