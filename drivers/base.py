"""The one small interface of an input adapter.

A driver turns its source into raw input records ``(kind, payload)``: ``kind`` is "imu" or
"bearings" and ``payload`` the msgpack bytes of the protocol (a driver with a non-zenoh source
encodes its samples). Every driver puts its records into one shared ``Inbox``, in arrival
order: that is the single stream the estimator consumes, and a run is recorded and replayed by
saving it in order (see service/recording.py).
"""
from __future__ import annotations

from collections import Counter, deque
from typing import Protocol

#: Raw records a driver holds between ticks before it drops the oldest (and counts it).
MAX_PENDING = 20_000


class Driver(Protocol):
    name: str

    def pump(self) -> None:
        """Move what is due into the inbox (for sources the loop drives; a no-op for callbacks)."""

    def stats(self) -> dict:
        """Counters for diagnostics (received, dropped, rates, link health)."""

    def close(self) -> None: ...


class Inbox:
    """A thread-safe hand-over from a transport callback to the loop: append and drain."""

    def __init__(self, maxlen: int = MAX_PENDING):
        self._q: deque = deque()
        self.maxlen = maxlen
        self.counters: Counter[str] = Counter()

    def put(self, item) -> None:
        # deque.append and popleft are atomic in CPython: no lock needed between two threads.
        if len(self._q) >= self.maxlen:
            self.counters["dropped_overflow"] += 1
            return
        self._q.append(item)
        self.counters["received"] += 1

    def drain(self) -> list:
        out = []
        q = self._q
        while q:
            out.append(q.popleft())
        return out
