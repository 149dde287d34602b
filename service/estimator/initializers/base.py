"""The one small interface every landmark initializer implements.

The filter fuses the bearings of mapped landmarks itself and hands the rest of a frame to its
initializer. The initializer never sees the filter or its state: it works through a
``FilterPort``, which gives it values to read and a few named changes (clone the pose, add or
drop a block, fuse rows, put a landmark on the map), all made in one place
(``service/estimator/state_helper.py``), as OpenVINS' ``FeatureInitializer`` leaves the state to
its ``StateHelper``.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass
from typing import Hashable, Protocol, Sequence

import numpy as np

from ..updater import MeasurementStatus, Row


@dataclass(frozen=True, slots=True)
class Pending:
    """A landmark still being initialized, for the map output."""

    source_id: int
    sightings: int
    first_t: float
    point: np.ndarray | None  # best current estimate, if any
    cov: np.ndarray | None
    #: An inverse-depth feature in the state (an estimate fused like the map's, worth scoring),
    #: not a candidate waiting outside it with its best pair.
    feature: bool = False
    #: A feature that stays one for life (``ray_feature_convert = "never"``): a landmark of the
    #: map in inverse-depth form, listed with the landmarks (as this point) by the map output.
    final: bool = False


@dataclass(frozen=True, slots=True)
class InitRecord:
    """How and when a landmark entered the map (for evaluation and diagnostics)."""

    source_id: int
    t: float
    first_t: float
    sightings: int
    parallax: float  # rad, of the pair used (nan for inverse depth)
    point_from_pair: np.ndarray  # the initial estimate before the stored bearings were fused
    point: np.ndarray  # the estimate once initialization finished
    cov: np.ndarray
    method: str
    trigger: str  # what decided it: "quality", "threshold", "lost", "max_wait", "linearity"


class FilterPort(Protocol):
    """An initializer's view of the filter. Reads return values (``x`` is read-only); the
    state changes only through the methods below the line."""

    @property
    def t(self) -> float: ...

    @property
    def x(self) -> np.ndarray:
        """The state mean, read-only."""
        ...

    @property
    def max_clones(self) -> int: ...

    @property
    def max_landmark_spread(self) -> float:
        """``FilterConfig.max_landmark_spread`` (degrees; 0: off)."""
        ...

    @property
    def gate(self) -> float:
        """The filter's per-bearing gate (NIS, ``FilterConfig.gate``)."""
        ...

    def map_full(self, extra: int = 0) -> bool:
        """The map (plus ``extra`` landmarks to come) has no room for another landmark."""
        ...

    def offset(self, key: Hashable) -> int: ...

    def indices(self, key: Hashable) -> np.ndarray: ...

    def mean(self, key: Hashable) -> np.ndarray: ...

    def cov(self, key: Hashable) -> np.ndarray: ...

    def sub_cov(self, idx) -> np.ndarray: ...

    def sub_covs(self, idx) -> np.ndarray: ...

    # --- the changes -------------------------------------------------------------------------
    def clone_pose(self, key: Hashable) -> None:
        """Append a copy of the vehicle's current pose (a stochastic clone) as ``key``."""
        ...

    def add_block(self, key: Hashable, mean, idx, G_x, noise=None, first=None) -> None:
        """Append ``key = g(x[idx], w)``, linearized as ``G_x`` plus ``noise``; ``first``: its
        first estimate (the linearization point of first-estimates Jacobians), if not ``mean``."""
        ...

    def remove(self, keys: Sequence[Hashable]) -> None:
        """Marginalize blocks out."""
        ...

    def bearing_row(self, source_id, kind: str, z: float, pan: float, R: float, clone_key, lm_key) -> Row: ...

    def bearing_at(self, z: float, pan: float, clone_key, point) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """A bearing to ``point`` (not yet a state, to become a landmark whose first estimate
        is ``point``) from the vehicle or a clone: pose indices, ``Z_pose``, ``Z_l`` at the
        point ``bearing_row`` will linearize it at, and the innovation at the latest pose."""

    def bearing_rows(self, source_id, kind: str, zs, pans, Rs, clone_keys, lm_key) -> list[Row]:
        """``bearing_row`` of several sightings of one landmark, built at once."""
        ...

    def bearings_at(self, zs, pans, clone_keys, point) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``bearing_at`` of several sightings of one point, built at once and stacked."""
        ...

    def fuse(self, rows: list[Row]) -> list[MeasurementStatus]: ...

    def fuse_block(self, source_id, kind: str, idx, H, innovations, gate: float | None = None) -> list[MeasurementStatus]:
        """``fuse`` of whitened rows (unit noise) of one source, ``H`` (m, k) dense over the
        distinct state indices ``idx``, each gated at ``gate`` (default: the filter's per-bearing
        gate)."""
        ...

    def map_landmark(self, source_id: int, key: Hashable, record: "InitRecord") -> None:
        """Block ``key`` is now the map landmark ``source_id``."""
        ...


def require_positive_fields(params, skip: tuple[str, ...] = ()) -> None:
    """Every field of a parameters dataclass (but those in ``skip``) must be a finite number > 0."""
    from dataclasses import fields
    import math

    for f in fields(params):
        if f.name in skip:
            continue
        v = getattr(params, f.name)
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"initializer.{f.name}: must be finite and > 0, got {v!r}")


class Initializer(ABC):
    name: str = "?"

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()

    @abstractmethod
    def process(
        self, port: FilterPort, t: float, pan: float, sigma: float, unmapped: list[tuple[int, float]]
    ) -> list[MeasurementStatus]:
        """Handle the frame's bearings of ids not (yet) in the map; ``port.t == t``."""

    @abstractmethod
    def pending(self, port: FilterPort) -> list[Pending]:
        """The landmarks still being initialized."""

    def owns(self, source_id: int) -> bool:
        """True while this initializer tracks ``source_id`` (it is not yet a map landmark)."""
        return False

    def candidate_count(self) -> int:
        """How many ids are being initialized (cheap: for diagnostics)."""
        return 0

    def feature_count(self) -> int:
        """How many inverse-depth features the state holds (cheap: for diagnostics)."""
        return len(getattr(self, "features", ()))

    def shift_time(self, dt: float) -> None:
        """The filter's clock jumped by ``dt`` (a re-anchor): keep the candidates' ages."""
