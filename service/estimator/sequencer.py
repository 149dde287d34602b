"""Drive a filter with IMU samples and camera frames in time order.

An IMU sample holds over the interval that ends at its time, so a frame that falls inside that
interval is fused at its own time: predict to the frame with the sample's inputs, update, then
predict the rest of the interval. Frames wait until the IMU sample that covers them arrives.
"""
from __future__ import annotations

import heapq
import itertools
from collections import Counter
from typing import Iterable

from ..samples import BearingFrame, ImuSample
from .filter import EkfSlam, FrameResult


class Sequencer:
    def __init__(self, filt: EkfSlam):
        self.filt = filt
        self._frames: list[tuple[float, int, BearingFrame]] = []
        self._order = itertools.count()
        self.counters: Counter[str] = Counter()

    def add_frame(self, frame: BearingFrame) -> None:
        if self.filt.t is not None and frame.t < self.filt.t:
            self.counters["frame_too_old"] += 1
            return
        heapq.heappush(self._frames, (frame.t, next(self._order), frame))

    def add_imu(self, imu: ImuSample) -> list[FrameResult]:
        results = []
        while self._frames and self._frames[0][0] <= imu.t:
            _, _, frame = heapq.heappop(self._frames)
            if self.filt.t is None or frame.t < self.filt.t:
                self.counters["frame_too_old"] += 1
                continue
            self.filt.predict(imu, t_end=frame.t)
            results.append(self.filt.update(frame))
        self.filt.predict(imu)
        return results

    def clear(self) -> int:
        """Drop the waiting frames (their clock is gone); returns how many."""
        n = len(self._frames)
        self._frames.clear()
        return n

    @property
    def waiting(self) -> int:
        return len(self._frames)


def run(filt: EkfSlam, events: Iterable[ImuSample | BearingFrame]) -> list[FrameResult]:
    """Feed a time-ordered stream of samples; returns every frame's result."""
    seq = Sequencer(filt)
    out: list[FrameResult] = []
    for e in events:
        if isinstance(e, ImuSample):
            out += seq.add_imu(e)
        else:
            seq.add_frame(e)
    return out
