"""The one small interface of an input adapter.

A driver turns its source into raw input records ``(kind, payload)``: ``kind`` is "imu" or
"bearings" and ``payload`` the msgpack bytes of the protocol (a driver with a non-zenoh source
encodes its samples). Every driver puts its records into one shared ``Inbox``, in arrival
order: that is the single stream the estimator consumes, and a run is recorded and replayed by
saving it in order (see service/recording.py).
"""
from __future__ import annotations

import threading
from collections import Counter, deque
from typing import Callable, Protocol

#: Raw records held between ticks, at most.
MAX_PENDING = 20_000
#: Bytes held between ticks, at most (1 MiB payloads at full rate cannot grow memory past it).
MAX_BYTES = 8 * 1024 * 1024
#: One record's payload, at most: larger is dropped on arrival (the protocol's own limit).
MAX_RECORD_BYTES = 256 * 1024


#: Capabilities a driver declares in ``capabilities``; the loop uses exactly those.
PAN_SOURCE = "pan_source"  # ``pan.at(t)``: the camera's pan at a time (a gimbal), for frames without one
ESTIMATE_SINK = "estimate_sink"  # ``set_estimate(t, xv, P)``: takes the published estimate back
LINK_HEALTH = "link_health"  # ``stats()`` reports ``link`` ("down") and ``clock_rate_mismatch``


class Driver(Protocol):
    name: str
    capabilities: frozenset[str]

    def pump(self) -> None:
        """Move what is due into the inbox (for sources the loop drives; a no-op for callbacks)."""

    def stats(self) -> dict:
        """Counters for diagnostics (received, dropped, rates, link health)."""

    def close(self) -> None: ...


class Inbox:
    """A thread-safe hand-over from a transport callback to the loop, bounded in records and in
    bytes. Drop policy: when full, the *new* record is dropped and counted (``dropped_overflow``
    and ``dropped_<kind>``), so what is held stays in arrival order and the estimator sees a gap
    (bridged, and flagged), never a reordering. A record larger than ``max_record_bytes`` is
    dropped on arrival (``dropped_too_large``) without being held."""

    def __init__(self, maxlen: int = MAX_PENDING, max_bytes: int = MAX_BYTES,
                 max_record_bytes: int = MAX_RECORD_BYTES):
        self._q: deque = deque()
        self.maxlen = int(maxlen)
        self.max_bytes = int(max_bytes)
        self.max_record_bytes = int(max_record_bytes)
        self.bytes = 0
        self.peak_bytes = 0
        self.counters: Counter[str] = Counter()
        self._lock = threading.Lock()
        #: Called after a record is taken (on the transport's thread): wakes the loop at once.
        self.on_put: Callable[[], None] | None = None

    def put(self, item) -> bool:
        kind, payload = item
        size = len(payload) if isinstance(payload, (bytes, bytearray, memoryview)) else 0
        with self._lock:
            if size > self.max_record_bytes:
                self.counters["dropped_too_large"] += 1
                self.counters[f"dropped_too_large_{kind}"] += 1
                return False
            if len(self._q) >= self.maxlen or self.bytes + size > self.max_bytes:
                self.counters["dropped_overflow"] += 1
                self.counters[f"dropped_{kind}"] += 1
                return False
            self._q.append((item, size))
            self.bytes += size
            self.peak_bytes = max(self.peak_bytes, self.bytes)
            self.counters["received"] += 1
        if self.on_put is not None:
            self.on_put()
        return True

    def pop(self):
        """The oldest record, or None."""
        with self._lock:
            if not self._q:
                return None
            item, size = self._q.popleft()
            self.bytes -= size
        return item

    def drain(self, max_records: int | None = None) -> list:
        out: list = []
        while max_records is None or len(out) < max_records:
            item = self.pop()
            if item is None:
                break
            out.append(item)
        return out

    def __len__(self) -> int:
        return len(self._q)

    def stats(self) -> dict:
        return {**self.counters, "held": len(self._q), "bytes": self.bytes, "peak_bytes": self.peak_bytes}
