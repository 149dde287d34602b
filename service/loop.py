"""The service process: an asyncio fixed-rate tick around the engine, talking zenoh.

Each tick takes the input records the drivers collected, ingests them in order, publishes the
state (every tick), the per-measurement status records, the map and the diagnostics (at their
own rates), and answers queued queries. zenoh callbacks only hand data over; all zenoh calls
are made here, on the loop.
"""
from __future__ import annotations

import asyncio
import logging
import signal
import time
from collections import deque

from drivers.base import Inbox

from . import protocol
from .config import ServiceConfig
from .engine import Engine, RateLimitedLog
from .health import Flag
from .recording import Recorder
from .session import open_session

log = logging.getLogger("bslam")


def make_imu_driver(cfg: ServiceConfig, session, inbox):
    source = cfg.section("imu")["source"]
    if source == "zenoh":
        from drivers.zenoh_imu import ZenohImuDriver

        return ZenohImuDriver(session, cfg.keys, inbox)
    if source == "sim":
        from drivers.sim_source import SimImuDriver

        s = cfg.section("sim")
        return SimImuDriver(inbox, s["scenario"], s["seed"], s["speed"], s["epoch"])
    if source == "mavlink":
        from drivers.mavlink_imu import MavlinkImuDriver

        m = cfg.section("mavlink")
        return MavlinkImuDriver(inbox, m["url"], rate_hz=m["rate_hz"], fallback_after=m["fallback_after"],
                                odometry_rate_hz=m["odometry_rate_hz"], system_id=m["system_id"],
                                link_timeout=m["link_timeout"], retry_preferred_every=m["retry_preferred_every"])
    raise RuntimeError(f"imu.source {source!r}: unknown")


class Service:
    def __init__(self, cfg: ServiceConfig, record_path: str | None = None, session=None, resume=None):
        self.cfg = cfg
        self.engine = Engine(cfg)
        if resume is not None:  # a checkpoint read by service.checkpoint.read
            self.engine.restore(resume)
        ck = cfg.raw.get("checkpoint", {})
        self.checkpointer = None
        if ck.get("path"):
            from .checkpoint import Writer

            self.checkpointer = Writer(ck["path"], ck["interval"], cfg.raw, {"vehicle": cfg.keys.vehicle})
        self._own_session = session is None
        self.session = session
        self.record_path = record_path
        self.recorder: Recorder | None = None
        self.ticks = 0
        self.deadline_misses = 0
        self.max_tick_s = 0.0
        self._queries: deque = deque()
        self._latest: dict[str, bytes] = {}
        self.started = asyncio.Event()
        self.stop_event: asyncio.Event | None = None
        self.tick_faults = 0
        self._imu_reports_link = False
        self.backlog = 0
        self._dropped_seen = 0
        self._budget_s = cfg.section("loop")["tick_budget"] / cfg.section("loop")["rate_hz"]
        self._tick_log = RateLimitedLog(cfg.section("loop")["log_interval"])

    # --- zenoh side --------------------------------------------------------------------------
    def _open(self) -> None:
        from drivers.zenoh_camera import ZenohCameraDriver

        if self.session is None:
            self.session = open_session(self.cfg.section("zenoh"))
        k = self.cfg.keys
        s = self.session
        lp = self.cfg.section("loop")
        # The one input stream, in arrival order, bounded in records and bytes.
        self.inbox = Inbox(lp["inbox_max_records"], lp["inbox_max_bytes"], protocol.MAX_PAYLOAD_BYTES)
        self.imu = make_imu_driver(self.cfg, s, self.inbox)
        self.camera = ZenohCameraDriver(s, k, self.inbox)
        use_gimbal = self.cfg.section("imu")["source"] == "mavlink" and self.cfg.section("mavlink")["gimbal_pan"]
        self.pan_at = self.imu.pan.at if use_gimbal else None
        self._imu_reports_link = self.cfg.section("imu")["source"] == "mavlink"
        self.pubs = {name: s.declare_publisher(getattr(k, name)) for name in ("state", "map", "diagnostics", "status")}
        self.queryables = [
            s.declare_queryable(k.state, self._on_query, complete=True),
            s.declare_queryable(k.map, self._on_query, complete=True),
        ]
        self.token = s.liveliness().declare_token(k.alive)  # keep referenced: dropping undeclares it
        if self.record_path:
            self.recorder = Recorder(self.record_path, {"keys": [k.prefix, k.vehicle]})

    def _on_query(self, query) -> None:
        self._queries.append(query)  # answered on the loop

    def _publish(self, name: str, msg: dict) -> None:
        payload = protocol.pack(msg)
        if name in ("state", "map"):
            self._latest[name] = payload
        self.pubs[name].put(payload)

    def _answer_queries(self) -> None:
        k = self.cfg.keys
        while self._queries:
            q = self._queries.popleft()
            key = str(q.key_expr)
            name = "state" if key == k.state else "map" if key == k.map else None
            if name and name not in self._latest:
                self._latest[name] = protocol.pack(
                    self.engine.state_message() if name == "state" else self.engine.map_message()
                )
            try:
                if name:
                    q.reply(getattr(k, name), self._latest[name])
            finally:
                q.drop()

    # --- the tick ----------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        eng = self.engine
        self.imu.pump()
        self.camera.pump()
        if self._imu_reports_link:
            st = self.imu.stats()  # a MAVLink link's health becomes the estimator's
            eng.health.set(Flag.IMU_CLOCK_RATE, bool(st.get("clock_rate_mismatch")))
            eng.health.set(Flag.IMU_LINK_DOWN, st.get("link") == "down")
        # Inputs for at most the tick budget: the rest waits in the inbox (which is bounded and
        # drops the excess), so a flood can slow fusion but never stop publication.
        deadline = time.perf_counter() + self._budget_s
        while time.perf_counter() < deadline:
            item = self.inbox.pop()
            if item is None:
                break
            kind, payload = item
            if kind == "bearings" and self.pan_at is not None:
                payload = protocol.fill_pan(payload, self.pan_at)  # before recording: replay is exact
            if self.recorder:
                self.recorder.write(kind, payload)
            eng.ingest(kind, payload, now)
        self.backlog = len(self.inbox)
        if self.inbox.counters["dropped_overflow"] > self._dropped_seen:
            self._dropped_seen = self.inbox.counters["dropped_overflow"]
            eng.health.event(Flag.OVERLOAD, eng.filt.t)
        for r in eng.take_results():
            self._publish("status", protocol.status_message(r.t, r.statuses, r.pan, r.obs))
        self._publish("state", eng.state_message(now))
        if getattr(self.imu, "odometry_rate_hz", 0) > 0:
            t, xv, P = eng.last_output  # the estimate just published, not predicted again
            if t is not None:
                self.imu.set_estimate(t, xv, P)
        # Each output on its own: one that fails is counted and skipped to its next time, and
        # never holds back the others (a failing map once stopped diagnostics and checkpoints).
        if now >= self._next_map:
            self._next_map = now + 1.0 / self.cfg.section("loop")["map_rate_hz"]
            self._guarded("map", lambda: self._publish("map", eng.map_message()))
        if now >= self._next_diag:
            self._next_diag = now + 1.0 / self.cfg.section("loop")["diagnostics_rate_hz"]
            self._guarded("diagnostics", lambda: self._publish(
                "diagnostics", eng.diagnostics(self.loop_stats(), self.input_stats(), now)))
        self._guarded("queries", self._answer_queries)
        if self.checkpointer is not None:
            self._guarded("checkpoint", lambda: self.checkpointer.maybe_write(now, eng))

    def _guarded(self, what: str, fn) -> None:
        try:
            fn()
        except Exception as e:
            self.tick_faults += 1
            self.engine.health.event(Flag.TICK_FAULT, self.engine.filt.t)
            self._tick_log.warn(f"tick_fault_{what}", f"{what}: {type(e).__name__}: {e}")

    def loop_stats(self) -> dict:
        elapsed = max(time.monotonic() - self._t_start, 1e-9)
        return {
            "rate_hz": round(self.ticks / elapsed, 2),
            "target_hz": self.cfg.section("loop")["rate_hz"],
            "ticks": self.ticks,
            "deadline_misses": self.deadline_misses,
            "max_tick_ms": round(1000 * self.max_tick_s, 3),
            "tick_faults": self.tick_faults,
            "backlog": self.backlog,
            "checkpoint": None if self.checkpointer is None else self.checkpointer.stats(),
        }

    def input_stats(self) -> dict:
        return {self.imu.name: self.imu.stats(), self.camera.name: self.camera.stats(), "inbox": self.inbox.stats()}

    async def run(self, stop: asyncio.Event | None = None) -> None:
        loop = asyncio.get_running_loop()
        self.stop_event = stop = stop or asyncio.Event()
        self._open()
        period = 1.0 / self.cfg.section("loop")["rate_hz"]
        self._t_start = time.monotonic()
        self._next_map = self._next_diag = 0.0
        next_tick = loop.time()
        self.started.set()
        log.info("bslam running: vehicle %s, imu %s", self.cfg.keys.vehicle, self.imu.name)
        try:
            while not stop.is_set():
                delay = next_tick - loop.time()
                if delay > 0:
                    try:
                        await asyncio.wait_for(stop.wait(), timeout=delay)
                        break
                    except asyncio.TimeoutError:
                        pass
                now = loop.time()
                if now - next_tick > period:
                    # Late by more than a whole period: count it and start afresh from now,
                    # rather than firing a burst of catch-up ticks.
                    self.deadline_misses += 1
                    next_tick = now
                t0 = time.perf_counter()
                self._guarded("tick", lambda: self.tick(time.monotonic()))  # a bug never ends the process
                dt = time.perf_counter() - t0
                self.max_tick_s = max(self.max_tick_s, dt)
                self.ticks += 1
                next_tick += period
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        try:
            if self.session is not None and hasattr(self, "pubs"):
                # Fuse what waits behind the latency horizon: the last state is the best one,
                # and it is what a replay of the recording ends with.
                eng, now = self.engine, time.monotonic()
                self._guarded("finish", eng.finish)
                eng.take_results()
                self._guarded("state", lambda: self._publish("state", eng.state_message(now)))
                self._guarded("map", lambda: self._publish("map", eng.map_message()))
                self._guarded("diagnostics", lambda: self._publish(
                    "diagnostics", eng.diagnostics(self.loop_stats(), self.input_stats(), now)))
        finally:
            if self.checkpointer is not None:  # the last one, after the final fuse
                try:
                    self.engine.finish()
                    self.checkpointer.close(self.engine)
                except Exception as e:
                    log.error("final checkpoint: %s: %s", type(e).__name__, e)
            if self.recorder:
                self.recorder.close()
            for d in ("imu", "camera"):
                if hasattr(self, d):
                    getattr(self, d).close()
            if hasattr(self, "token"):
                self.token.undeclare()
            if self._own_session and self.session is not None:
                self.session.close()
            log.info("bslam stopped after %d ticks", self.ticks)


def install_signal_handlers(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
