"""The estimator behind the service: raw input records in, output messages out. No I/O.

The live loop and ``bslam replay`` both drive this, so they compute the same thing; the only
input is the order of the records.
"""
from __future__ import annotations

import logging
import math
import time
from collections import Counter
from typing import Any

import numpy as np

from . import protocol
from .config import ServiceConfig
from .estimator import bearing, vehicle
from .estimator.filter import EkfSlam
from .fusion import FusionBuffer, GapModel
from .health import Flag, Health, InnovationMonitor, names, status
from .samples import Limits
from .sensors import SENSORS, Registry

log = logging.getLogger("bslam")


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
    def __init__(self, cfg: ServiceConfig, log_interval: float | None = None,
                 sensors: Registry | None = None, executor=None):
        """``executor``: runs the fusion jobs (the service's FusionWorker, off the loop thread);
        None runs them inline (replay, tests, tools). The numbers are the same either way."""
        self.cfg = cfg
        self.executor = executor
        loop = cfg.section("loop")
        h = cfg.section("health")
        self.sensors = sensors or SENSORS
        motion, updates = self.sensors.models(cfg)
        self.filt = EkfSlam(cfg.filter, cfg.make_initializer(), motion=motion, updates=updates)
        self.limits = Limits(**cfg.section("limits"))
        self.health = Health(h["hold"], h["imu_timeout"], h["camera_timeout"])
        self.gap_model = GapModel(h["gap_yaw_rate"], h["gap_accel"], h["gap_max_speed"], h["unknown_gap"])
        self.fusion = FusionBuffer(self.filt, loop["latency"], loop["max_future"], self.gap_model,
                                   h["rejoin_after"], h["min_frame_interval"], self.health, self.sensors,
                                   executor=executor)
        self._run = self.fusion.run  # the same executor: the engine's jobs keep their place in line
        self.monitor = InnovationMonitor()
        self.snapshot_interval = h["snapshot_interval"]
        self.fusion_lag_max = h["fusion_lag_max"]
        self.recovery_sigmas = np.array(h["divergence_sigmas"], dtype=float)
        self.relocalized_sigma = h["relocalized_sigma"]
        self.recovery_interval = h["divergence_recovery_interval"]
        self._last_recovery_t: float | None = None
        self._good: tuple[float | None, Any] = (None, self.filt.snapshot())  # (data time, known-good filter) for repairs
        self._reloc_sigma: float | None = None  # position sigma to get back under, after a reset
        self._sigma_good = self._position_sigma()
        self._resets_seen = 0
        self.rejected: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.recoveries: Counter[str] = Counter()
        self.state_seq = 0
        self.last_output: tuple[float | None, Any, Any] = (None, None, None)
        self.map_seq = 0
        self.logger = RateLimitedLog(loop["log_interval"] if log_interval is None else log_interval)
        self._results: list = []
        self._nis: list[float] = []
        self._nis_count = 0
        self._nis_over = 0
        self._state_errors_seen = 0  # filter_StateError count at the last supervision
        self._healthy = True  # the filter's health at the last check_health (behind a worker)

    # --- input -------------------------------------------------------------------------------
    def ingest(self, kind: str, payload: bytes, wall: float | None = None) -> None:
        """One raw record. ``wall``: its arrival on the service's monotonic clock (for the
        staleness flags only; a replay passes None and computes the same numbers)."""
        if not isinstance(kind, str):
            self._reject("unknown_kind", f"record kind of type {type(kind).__name__}")
            return
        self.received[kind] += 1
        sensor = self.sensors.get(kind)
        if sensor is None:
            self._reject(f"{kind}:unknown_kind", "no decoder")
            return
        try:
            samples = sensor.decode(payload)
        except protocol.ProtocolError as e:
            self._reject(f"{kind}:{e.reason}", str(e))
            return
        for s in samples:
            bad = self.limits.check(s)
            if bad:
                self._reject(f"{kind}:out_of_range", f"{bad}={getattr(s, bad)} is outside its physical range")
                continue
            try:
                reason = self.fusion.add(s)
            except Exception as e:  # a bug must not end the process: count it, flag it, go on
                self._reject(f"{kind}:internal_error", f"{type(e).__name__}: {e}")
                self.health.event(Flag.TICK_FAULT, self.t)
                continue
            if reason:
                # A kind this filter has no model for is counted, but it is not bad input.
                self._reject(f"{kind}:{reason}", f"t={s.t}", bad_input=self.fusion.uses(s))
            elif isinstance(s, self.filt.motion.sample_type):
                self.health.imu_arrived(wall)
            elif sensor.camera:
                self.health.frame_arrived(wall)
            self._run(self._supervise_after_sample)

    def job_failed(self, description: str) -> None:
        """A fusion job raised on the worker (a bug: the filter rolled back its transaction)."""
        self.rejected["fusion:internal_error"] += 1
        self.health.event(Flag.TICK_FAULT, self.t)

    def _reject(self, reason: str, message: str, bad_input: bool = True) -> None:
        self.rejected[reason] += 1
        if bad_input:
            self.health.event(Flag.INPUT_REJECTED, self.t)
        self.logger.warn(reason, message)

    @property
    def t(self) -> float | None:
        """The data time of the published estimate (the fused anchor's)."""
        return self.fusion.anchor_t

    def finish(self) -> None:
        """Fuse everything held. Behind an executor, only while in (the jobs run here)."""
        self.fusion.flush()
        self._run(self._supervise, False)
        if self.executor is not None:
            self.executor.run_pending()

    # --- supervision: divergence, repair, known-good copies (jobs of the back) ---------------
    def _supervise_after_sample(self) -> None:
        errors = self.fusion.rejected["filter_StateError"]
        repair, self._state_errors_seen = errors != self._state_errors_seen, errors
        self._supervise(repair)

    def _supervise(self, repair: bool) -> None:
        results = list(self.fusion.results)
        self.fusion.results.clear()
        for r in results:
            # Every bearing of something already in the map: a point landmark's, or a feature's
            # (a forward camera's map is mostly features). Coherence is judged on the points
            # only, so a frame of features alone can flag a failure but never grow the covariance.
            watched = [st for st in r.statuses if st.kind in ("landmark", "inverse-depth")]
            mapped = [st for st in watched if st.kind == "landmark"]
            failing, due = self.monitor.add_frame([not st.fused for st in watched], self._coherent(mapped))
            self.health.set(Flag.INNOVATION_FAILURES, failing)
            if due and self._may_recover():
                self._recover("divergence", self.recovery_sigmas)
            elif due:
                self.recoveries["divergence_withheld"] += 1
        self._results += results
        del self._results[:-256]
        filt = self.filt
        if repair and not filt.state.is_healthy():
            self._repair()
        resets = self.health.counts.get("filter_reset", 0)
        if resets != self._resets_seen:  # the fusion re-anchored or bridged a long outage
            self._resets_seen = resets
            if self._reloc_sigma is None:
                self._reloc_sigma = self._relocalized_bound(self._sigma_good)
        if self._reloc_sigma is not None and self._position_sigma() <= self._reloc_sigma:
            self._reloc_sigma = None
        self.health.set(Flag.RELOCALIZING, self._reloc_sigma is not None)
        t_good = self._good[0]
        if filt.t is not None and (t_good is None or filt.t - t_good >= self.snapshot_interval or filt.t < t_good):
            if filt.state.is_healthy() and self._reloc_sigma is None:
                # Overwrites the old copy: never two copies of the covariance at once.
                self._good = (filt.t, filt.snapshot(reuse=self._good[1]))
                self._sigma_good = self._position_sigma()

    def _relocalized_bound(self, sigma_before: float) -> float:
        """Relocalized once the position sigma is back within twice (plus 0.5 m) its value
        before the fault, or under ``health.relocalized_sigma``."""
        return max(2.0 * sigma_before + 0.5, self.relocalized_sigma)

    def _position_sigma(self) -> float:
        return vehicle.position_sigma(self.filt.state.P_vehicle)

    def _coherent(self, mapped) -> bool | None:
        """Does one small pose error (heading, x, y) explain this frame's bearing innovations?
        Least squares on ``nu ~ Z_pose d``; coherent when the residual is at the noise level."""
        if len(mapped) < 5:
            return None
        pose = self.filt.state.x[list(vehicle.POSE)]
        rows, nu, var = [], [], []
        for st in mapped:
            key = self.filt.landmarks.get(st.source_id)
            if key is None or not (math.isfinite(st.innovation) and st.innovation_variance > 0):
                continue
            try:  # the pan does not enter the Jacobian
                _, Z_pose, _ = bearing.predict(pose, self.filt.state.mean(key), 0.0)
            except ValueError:
                continue  # the vehicle on the landmark
            rows.append(Z_pose)
            nu.append(st.innovation)
            var.append(st.innovation_variance)
        if len(rows) < 5:
            return None
        w = 1.0 / np.sqrt(np.array(var))
        H, v = np.array(rows) * w[:, None], np.array(nu) * w
        d, *_ = np.linalg.lstsq(H, v, rcond=None)
        residual = float(np.sum((v - H @ d) ** 2)) / (len(v) - 3)
        return residual < 3.0

    def _may_recover(self) -> bool:
        """One divergence recovery per ``recovery_interval`` of data time: grown covariance
        lets more bearings through the gate, so repeated growth under bearings that are wrong
        (not a vehicle that is lost) would let them pull the state anywhere."""
        t, last = self.filt.t, self._last_recovery_t
        return t is not None and (last is None or t - last >= self.recovery_interval or t < last)

    def _recover(self, why: str, sigmas) -> None:
        self._last_recovery_t = self.filt.t
        before = self._position_sigma()
        self.filt.state.inflate_vehicle(sigmas)
        self.recoveries[why] += 1
        self.health.event(Flag.FILTER_RESET, self.filt.t)
        self._resets_seen = self.health.counts.get("filter_reset", 0)
        self._reloc_sigma = self._relocalized_bound(before if math.isfinite(before) else 0.0)
        log.warning("recovery (%s): vehicle covariance grown, map kept; relocalizing", why)

    def _repair(self) -> None:
        """The state itself is broken (not a frame: those roll back): go back to the last
        known-good copy, keep the current vehicle mean if it is finite, and grow the vehicle
        covariance by the time since that copy."""
        filt = self.filt
        t_now, xv_now = filt.t, filt.state.x[: vehicle.N_VEHICLE].copy()
        t_good, snap = self._good
        filt.restore(snap)
        if t_now is not None:
            gap = 0.0 if t_good is None else max(0.0, t_now - t_good)
            filt.reanchor(t_now, self.gap_model.sigmas(gap + 1.0))
            if np.all(np.isfinite(xv_now)):
                filt.state.x[: vehicle.N_VEHICLE] = xv_now
        self.recoveries["repair"] += 1
        self.health.event(Flag.NUMERICAL_FAULT, filt.t)
        self.health.event(Flag.FILTER_RESET, filt.t)
        self._resets_seen = self.health.counts.get("filter_reset", 0)
        self._reloc_sigma = self._relocalized_bound(self._sigma_good)
        log.error("numerical fault: the filter state was repaired from its copy at t=%s", t_good)

    # --- restart from a checkpoint (service/checkpoint.py) -----------------------------------
    def restore(self, ck) -> None:
        """Continue from a read checkpoint: a fresh filter built from it replaces this one (so a
        bad checkpoint raises CheckpointError before anything changes); the first IMU sample
        re-anchors it, growing the vehicle covariance by the outage, and it relocalizes on the
        restored map."""
        filt = ck.make_filter()
        self.filt = self.fusion.filt = self.fusion.sequencer.filt = filt
        self._good = (filt.t, filt.snapshot())
        self._sigma_good = self._position_sigma()
        self.fusion.resume(filt.t, self._resumed)
        log.warning("resumed from a checkpoint at t=%s: %d landmarks, %d candidates", filt.t,
                    len(filt.landmarks), filt.initializer.candidate_count())

    def _resumed(self, sigma_before: float) -> None:
        self._reloc_sigma = self._relocalized_bound(sigma_before if math.isfinite(sigma_before) else 0.0)
        self._resets_seen = self.health.counts.get("filter_reset", 0)
        self.recoveries["resume"] += 1

    # --- output ------------------------------------------------------------------------------
    def health_word(self, wall: float | None = None) -> int:
        return self.health.word(self.t, wall)

    def status(self, wall: float | None = None, word: int | None = None) -> str:
        word = self.health_word(wall) if word is None else word
        if self.executor is None:
            self.check_health()
        # Behind a worker, the health found when the loop was last in (every tick): a job that
        # breaks the state rolls back, and the check reads the whole covariance.
        return status(word, self.fusion.latest_imu_t is not None, self._healthy,
                      bool(self.filt.landmarks) or self.filt.initializer.feature_count() > 0)

    def check_health(self) -> None:
        """O(n): the filter state's soundness, for the status (while in, behind a worker)."""
        self._healthy = self.filt.state.is_healthy()

    def state_message(self, wall: float | None = None) -> dict:
        # Work handed to the fusion worker and not done yet, in data time (inline: none).
        fused, handed = self.fusion.anchor_t, self.fusion.t_fused
        self.health.set(Flag.FUSION_BEHIND, fused is not None and handed is not None
                        and handed - fused > self.fusion_lag_max)
        t, xv, P = self.last_output = self.fusion.output()  # kept: ODOMETRY sends the same
        self.state_seq += 1
        word = self.health_word(wall)
        return protocol.state_message(t, self.state_seq, xv, P, self.status(wall, word), word,
                                      self.health.age(wall))

    def map_message(self) -> dict:
        self.map_seq += 1
        return protocol.map_message(self.filt.t, self.map_seq, *self.filt.map_estimates())

    def take_results(self) -> list:
        """Fused frames since the last call (for the per-measurement status records)."""
        out = self._results
        self._results = []
        for r in out:
            for s in r.statuses:
                if s.kind == "landmark" and math.isfinite(s.nis):
                    self._nis_count += 1
                    self._nis_over += s.nis > self.filt.config.gate
                    self._nis.append(s.nis)
        del self._nis[:-1000]
        return out

    def diagnostics(self, loop_stats: dict, inputs: dict, wall: float | None = None) -> dict:
        nis = np.array(self._nis) if self._nis else np.zeros(0)
        word = self.health_word(wall)
        return {
            "v": protocol.VERSION,
            "t": self.filt.t,
            "status": self.status(wall, word),
            "health": {"word": word, "flags": names(word), "events": dict(self.health.counts),
                       "recoveries": dict(self.recoveries), "age_s": self.health.age(wall),
                       "last_error": self.fusion.last_error},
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
            "candidates": self.filt.initializer.candidate_count(),
            "features": self.filt.initializer.feature_count(),
            "state_dim": self.filt.state.n,
            "filter": dict(self.filt.counters),
            "initializer": dict(self.filt.initializer.counters),
        }
