"""The camera's pan angle over time, from the autopilot's gimbal, interpolated to bearing times."""
from __future__ import annotations

import math
import threading
from bisect import bisect_left
from collections import deque

#: How far past the newest gimbal report a pan may be extrapolated (held), s.
MAX_HOLD = 0.25


class PanTrack:
    def __init__(self, maxlen: int = 500):
        self._t: deque[float] = deque(maxlen=maxlen)
        self._pan: deque[float] = deque(maxlen=maxlen)
        self._lock = threading.Lock()  # written by the MAVLink thread, read by the loop

    def add(self, t: float, pan: float) -> None:
        with self._lock:
            if self._t and t <= self._t[-1]:
                return
            self._t.append(t)
            self._pan.append(pan)

    def at(self, t: float) -> float | None:
        """The pan at ``t`` (rad), or None if ``t`` is outside what the gimbal reported."""
        with self._lock:
            ts, ps = list(self._t), list(self._pan)
        if not ts or t < ts[0] or t > ts[-1] + MAX_HOLD:
            return None
        i = bisect_left(ts, t)
        if i >= len(ts):
            return ps[-1]
        if ts[i] == t or i == 0:
            return ps[i]
        w = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
        step = math.remainder(ps[i] - ps[i - 1], 2 * math.pi)  # the short way round
        return ps[i - 1] + w * step
