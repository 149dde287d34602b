"""The estimator behind the service: raw input records in, output messages out. No I/O.

The live loop and ``bslam replay`` both drive this, so they compute the same thing; the only
input is the order of the records.
"""
from __future__ import annotations

import logging
import math
import time
from collections import Counter

import numpy as np

from . import protocol
from .config import ServiceConfig
from .estimator.filter import EkfSlam
from .fusion import FusionBuffer

log = logging.getLogger("bslam")

DECODERS = {"imu": protocol.decode_imu, "bearings": lambda p: [protocol.decode_bearings(p)]}


class RateLimitedLog:
    """At most one log line per reason per interval, with the count since the last line."""

    def __init__(self, interval: float, clock=time.monotonic):
        self.interval = interval
        self.clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()

    def warn(self, reason: str, message: str) -> None:
        now = self.clock()
        if now - self._last.get(reason, -math.inf) >= self.interval:
            extra = self._suppressed.pop(reason, 0)
            log.warning("rejected %s: %s%s", reason, message, f" (+{extra} more since)" if extra else "")
            self._last[reason] = now
        else:
            self._suppressed[reason] += 1


class Engine:
    def __init__(self, cfg: ServiceConfig, log_interval: float | None = None):
        self.cfg = cfg
        loop = cfg.section("loop")
        self.filt = EkfSlam(cfg.filter, cfg.make_initializer())
        self.fusion = FusionBuffer(self.filt, loop["latency"], loop["max_future"])
        self.rejected: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.state_seq = 0
        self.last_output = (None, None, None)
        self.map_seq = 0
        self.logger = RateLimitedLog(loop["log_interval"] if log_interval is None else log_interval)
        self._nis: list[float] = []
        self._nis_count = 0
        self._nis_over = 0

    # --- input -------------------------------------------------------------------------------
    def ingest(self, kind: str, payload: bytes) -> None:
        self.received[kind] += 1
        try:
            decode = DECODERS[kind]
        except KeyError:
            self._reject(f"{kind}:unknown_kind", "no decoder")
            return
        try:
            samples = decode(payload)
        except protocol.ProtocolError as e:
            self._reject(f"{kind}:{e.reason}", str(e))
            return
        for s in samples:
            reason = self.fusion.add(s)
            if reason:
                self._reject(f"{kind}:{reason}", f"t={s.t}")

    def _reject(self, reason: str, message: str) -> None:
        self.rejected[reason] += 1
        self.logger.warn(reason, message)

    def finish(self) -> None:
        self.fusion.flush()

    # --- output ------------------------------------------------------------------------------
    def status(self) -> str:
        if self.fusion.latest_imu_t is None:
            return "waiting_for_imu"
        if not self.filt.landmarks:
            return "dead_reckoning"
        return "tracking"

    def state_message(self) -> dict:
        t, xv, P = self.last_output = self.fusion.output()  # kept: ODOMETRY sends the same
        self.state_seq += 1
        return protocol.state_message(t, self.state_seq, xv, P, self.status())

    def map_message(self) -> dict:
        self.map_seq += 1
        return protocol.map_message(self.filt.t, self.map_seq, self.filt.landmark_estimates(), self.filt.pending())

    def take_results(self) -> list:
        """Fused frames since the last call (for the per-measurement status records)."""
        out = list(self.fusion.results)
        self.fusion.results.clear()
        for r in out:
            for s in r.statuses:
                if s.kind == "landmark" and math.isfinite(s.nis):
                    self._nis_count += 1
                    self._nis_over += s.nis > self.filt.config.gate
                    self._nis.append(s.nis)
        del self._nis[:-1000]
        return out

    def diagnostics(self, loop_stats: dict, inputs: dict) -> dict:
        nis = np.array(self._nis) if self._nis else np.zeros(0)
        return {
            "v": protocol.VERSION,
            "t": self.filt.t,
            "status": self.status(),
            "loop": loop_stats,
            "inputs": inputs,
            "received": dict(self.received),
            "accepted": dict(self.fusion.accepted),
            "rejected": dict(self.rejected),
            "fusion_rejected": dict(self.fusion.rejected),
            "buffered": self.fusion.buffered,
            "nis": {
                "count": self._nis_count,
                "over_gate": self._nis_over,
                "mean_recent": float(nis.mean()) if nis.size else None,
                "p95_recent": float(np.percentile(nis, 95)) if nis.size else None,
            },
            "landmarks": len(self.filt.landmarks),
            "candidates": len(self.filt.pending()),
            "state_dim": self.filt.state.n,
            "filter": dict(self.filt.counters),
            "initializer": dict(self.filt.initializer.counters),
        }
