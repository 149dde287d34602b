"""What a measurement kind gives the filter: a motion model or an update model.

The filter knows no sensor by name. It is built with one *motion model* (the propagation input:
the IMU, or wheel odometry on a robot without one) and any number of *update models* (camera
bearings, a body-velocity measurement, ...), each keyed by the sample type it consumes. Adding a
sensor is a model that implements one of these, plus one registration (``service/sensors.py``).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from .filter import EkfSlam
    from .updater import MeasurementStatus


class Measurement(Protocol):
    """A validated, timestamped sample (see service/samples.py): frozen, checked on creation."""

    @property
    def t(self) -> float: ...


class MotionModel(Protocol):
    """A propagation input: moves the vehicle state ``x_v`` over ``dt`` with a sample's values
    (held over the interval that ends at the sample's time)."""

    @property
    def sample_type(self) -> type[Any]: ...

    def propagate(self, xv: np.ndarray, sample: Any, dt: float,
                  prior_xv: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x_v next, X_x = d x_next / d x_v, Q)``, ``Q`` the process noise added to the vehicle
        block. ``prior_xv``: the vehicle before the last update, for first-estimates Jacobians."""
        ...


class UpdateModel(Protocol):
    """A measurement fused at its own time (the filter is predicted to it first)."""

    @property
    def sample_type(self) -> type[Any]: ...

    def update(self, filt: "EkfSlam", sample: Any) -> list["MeasurementStatus"]:
        """Build the rows, fuse them through ``filt.fuse`` (gated, one status per row). Called
        inside the filter's transaction: raising rolls everything back. A model that never
        adds landmarks or touches the initializer may say so with ``changes_map = False``
        (the rollback point then does not copy the initializer)."""
        ...
