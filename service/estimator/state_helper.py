"""The one place an initializer's decisions change the state: ``FilterPort`` on an ``EkfSlam``.

An initializer (``initializers/``) sees only this port. Its reads are values (the mean as a
read-only view); its changes are a few named operations, each applied here to the state and
the map, so the filter's invariants (blocks, first estimates, the landmark table) are kept in
one place whatever the initializer.
"""
from __future__ import annotations

import weakref
from typing import TYPE_CHECKING, Hashable, Sequence

import numpy as np

from .initializers.base import InitRecord
from .updater import MeasurementStatus, Row
from .vehicle import POSE

if TYPE_CHECKING:  # pragma: no cover
    from .filter import EkfSlam


class InitializerPort:
    def __init__(self, filt: "EkfSlam"):
        # A proxy: the filter owns its port, and without a reference cycle a dropped filter
        # (and its covariance) is freed at once, not at the next garbage collection.
        self._filt = weakref.proxy(filt)

    @property
    def t(self) -> float:
        assert self._filt.t is not None, "an initializer runs inside an update"
        return self._filt.t

    @property
    def x(self) -> np.ndarray:
        v = self._filt.state.x.view()
        v.flags.writeable = False
        return v

    @property
    def max_clones(self) -> int:
        return int(self._filt.config.max_clones)

    @property
    def max_landmark_spread(self) -> float:
        return float(self._filt.config.max_landmark_spread)

    @property
    def gate(self) -> float:
        return float(self._filt.config.gate)

    def map_full(self, extra: int = 0) -> bool:
        return len(self._filt.landmarks) + extra >= self._filt.config.max_landmarks

    def offset(self, key: Hashable) -> int:
        return self._filt.state.block(key).offset

    def indices(self, key: Hashable) -> np.ndarray:
        return self._filt.state.block(key).indices

    def mean(self, key: Hashable) -> np.ndarray:
        return self._filt.state.mean(key).copy()

    def cov(self, key: Hashable) -> np.ndarray:
        return self._filt.state.cov(key).copy()

    def linearization_point(self, key: Hashable) -> np.ndarray:
        """Where the filter linearizes a block: its first estimate with first-estimates
        Jacobians, else its latest estimate. A copy."""
        f = self._filt
        return (f.state.first_estimate(key) if f.fej else f.state.mean(key)).copy()

    def pose_linearization_point(self) -> np.ndarray:
        """The vehicle pose ``[psi, x, y]`` an update linearizes at (``vehicle_linearization_point``)."""
        return self._filt.vehicle_linearization_point()[list(POSE)]

    def sub_cov(self, idx) -> np.ndarray:
        return self._filt.state.sub_cov(idx)

    def sub_covs(self, idx) -> np.ndarray:
        return self._filt.state.sub_covs(idx)

    # --- the changes -------------------------------------------------------------------------
    def clone_pose(self, key: Hashable) -> None:
        st = self._filt.state
        # With first-estimates Jacobians the clone keeps the pose the vehicle had before the
        # last update as its linearization point.
        st.augment(key, st.x[list(POSE)], list(POSE), np.eye(3), first=self._filt.pose_first_estimate())

    def add_block(self, key: Hashable, mean, idx, G_x, noise=None, first=None) -> None:
        self._filt.state.augment(key, mean, idx, G_x, noise, first=first)

    def remove(self, keys: Sequence[Hashable]) -> None:
        self._filt.state.remove_many(list(keys))

    def bearing_row(self, source_id, kind: str, z: float, pan: float, R: float, clone_key, lm_key) -> Row:
        return self._filt.bearing_row(source_id, kind, z, pan, R, clone_key, lm_key)

    def bearing_at(self, z: float, pan: float, clone_key, point):
        return self._filt.bearing_at(z, pan, clone_key, point)

    def bearing_rows(self, source_id, kind: str, zs, pans, Rs, clone_keys, lm_key) -> list[Row]:
        return self._filt.bearing_rows(source_id, kind, zs, pans, Rs, clone_keys, lm_key)

    def bearings_at(self, zs, pans, clone_keys, point):
        return self._filt.bearings_at(zs, pans, clone_keys, point)

    def fuse(self, rows: list[Row]) -> list[MeasurementStatus]:
        return self._filt.fuse(rows)

    def fuse_block(self, source_id, kind: str, idx, H, innovations, gate: float | None = None) -> list[MeasurementStatus]:
        return self._filt.fuse_block(source_id, kind, idx, H, innovations, gate)

    def map_landmark(self, source_id: int, key: Hashable, record: InitRecord) -> None:
        self._filt.add_landmark(source_id, record, key)
