"""The one small interface every landmark initializer implements.

The filter fuses the bearings of mapped landmarks itself and hands the rest of a frame to its
initializer, which may add clones, features or landmarks to the state through the filter.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from ..filter import EkfSlam
    from ..updater import MeasurementStatus


@dataclass(frozen=True, slots=True)
class Pending:
    """A landmark still being initialized, for the map output."""

    source_id: int
    sightings: int
    first_t: float
    point: np.ndarray | None  # best current estimate, if any
    cov: np.ndarray | None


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


def require_positive_fields(params) -> None:
    """Every field of a parameters dataclass must be a finite number > 0."""
    from dataclasses import fields
    import math

    for f in fields(params):
        v = getattr(params, f.name)
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"initializer.{f.name}: must be finite and > 0, got {v!r}")


class Initializer(ABC):
    name: str = "?"

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()

    @abstractmethod
    def process(
        self, filt: "EkfSlam", t: float, pan: float, sigma: float, unmapped: list[tuple[int, float]]
    ) -> list["MeasurementStatus"]:
        """Handle the frame's bearings of ids not (yet) in the map; ``filt.t == t``."""

    @abstractmethod
    def pending(self, filt: "EkfSlam") -> list[Pending]:
        """The landmarks still being initialized."""

    def owns(self, source_id: int) -> bool:
        """True while this initializer tracks ``source_id`` (it is not yet a map landmark)."""
        return False

    def candidate_count(self) -> int:
        """How many ids are being initialized (cheap: for diagnostics)."""
        return 0

    def shift_time(self, dt: float) -> None:
        """The filter's clock jumped by ``dt`` (a re-anchor): keep the candidates' ages."""
