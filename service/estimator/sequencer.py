"""Drive a filter with its motion input and its measurements in time order.

A motion sample holds over the interval that ends at its time, so a measurement that falls
inside that interval is fused at its own time: predict to it with the sample's values, update,
then predict the rest of the interval. Measurements wait until the motion sample that covers
them arrives. Every kind is handled alike: the filter's models say which is which.
"""
from __future__ import annotations

import heapq
import itertools
from collections import Counter
from typing import Any, Iterable

from .filter import EkfSlam, FrameResult


class Sequencer:
    def __init__(self, filt: EkfSlam, counters: Counter[str] | None = None):
        """``counters``: where dropped measurements are counted (the owner's, so they show)."""
        self.filt = filt
        self._waiting: list[tuple[float, int, Any]] = []
        self._order = itertools.count()  # ties in time keep their arrival order
        self.counters: Counter[str] = Counter() if counters is None else counters

    def add(self, sample) -> list[FrameResult]:
        """Any sample: the motion input advances the filter, a measurement waits for it."""
        if isinstance(sample, self.filt.motion.sample_type):
            return self.add_motion(sample)
        self.add_measurement(sample)
        return []

    def add_measurement(self, sample) -> None:
        if self.filt.t is not None and sample.t < self.filt.t:
            self.counters["measurement_too_old"] += 1
            return
        heapq.heappush(self._waiting, (sample.t, next(self._order), sample))

    def add_motion(self, sample) -> list[FrameResult]:
        if self.filt.t is None:
            self.filt.predict(sample)  # the first sample starts the clock: its interval is unknown
        results = []
        while self._waiting and self._waiting[0][0] <= sample.t:
            _, _, m = heapq.heappop(self._waiting)
            if self.filt.t is None or m.t < self.filt.t:
                self.counters["measurement_too_old"] += 1
                continue
            self.filt.predict(sample, t_end=m.t)
            results.append(self.filt.update(m))
        self.filt.predict(sample)
        return results

    def clear(self) -> int:
        """Drop the waiting measurements (their clock is gone); returns how many."""
        n = len(self._waiting)
        self._waiting.clear()
        return n

    @property
    def waiting(self) -> int:
        return len(self._waiting)


def run(filt: EkfSlam, events: Iterable) -> list[FrameResult]:
    """Feed a time-ordered stream of samples; returns every measurement's result."""
    seq = Sequencer(filt)
    out: list[FrameResult] = []
    for e in events:
        out += seq.add(e)
    return out
