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

from . import protocol
from .checkpoint import Writer
from .config import ServiceConfig
from .engine import Engine, RateLimitedLog
from .health import Flag
from .inputs import Inputs
from .outputs import Outputs
from .recording import Recorder
from .sensors import Registry
from .session import open_session

log = logging.getLogger("bslam")


class Service:
    """The process: a fixed-rate tick that moves records from the inputs into the engine and
    its messages to the outputs. The parts, one job each: ``Engine`` (the estimator, no I/O),
    ``Inputs`` (drivers and the inbox), ``Outputs`` (publishers and queryables), the recorder
    and the checkpoint writer. ``async with service:`` opens the zenoh side and closes it (with
    a last fuse, state, map and checkpoint); ``run`` does both around the loop."""

    def __init__(self, cfg: ServiceConfig, record_path: str | None = None, session=None, resume=None,
                 sensors: Registry | None = None):
        self.cfg = cfg
        lp = cfg.section("loop")
        self.engine = Engine(cfg, sensors=sensors)
        if resume is not None:  # a checkpoint read by service.checkpoint.read
            self.engine.restore(resume)
        ck = cfg.section("checkpoint")
        self.checkpointer: Writer | None = (
            Writer(ck["path"], ck["interval"], cfg.raw, {"vehicle": cfg.keys.vehicle}) if ck["path"] else None)
        self.record_path = record_path
        self._record_meta = {"resumed_from_checkpoint": resume is not None}  # such a run replays differently
        self.session = session
        self._own_session = session is None
        # Opened by __aenter__, closed by __aexit__.
        self.inputs: Inputs | None = None
        self.outputs: Outputs | None = None
        self.recorder: Recorder | None = None
        self.started = asyncio.Event()
        self.stop_event: asyncio.Event | None = None
        # Loop statistics.
        self.ticks = 0
        self.deadline_misses = 0
        self.max_tick_s = 0.0
        self.tick_faults = 0
        self.backlog = 0
        self._dropped_seen = 0
        self._t_start = time.monotonic()
        self._period = 1.0 / lp["rate_hz"]
        self._map_period = 1.0 / lp["map_rate_hz"]
        self._diag_period = 1.0 / lp["diagnostics_rate_hz"]
        self._next_map = self._next_diag = 0.0
        self._budget_s = lp["tick_budget"] * self._period
        self._tick_log = RateLimitedLog(lp["log_interval"])

    # --- the parts -----------------------------------------------------------------------------
    async def __aenter__(self) -> "Service":
        if self.session is None:
            self.session = open_session(self.cfg.section("zenoh"))
        try:
            self.inputs = Inputs(self.cfg, self.session, self.engine.sensors)
            self.outputs = Outputs(self.session, self.cfg.keys, self._fresh)
            if self.record_path:  # the inputs as taken from the inbox, every output as published
                self.recorder = Recorder(self.record_path, self.cfg.keys, self.cfg.raw, "service", self._record_meta)
                self.outputs.tap = self.recorder.write_output
        except BaseException:
            self._close()
            raise
        return self

    async def __aexit__(self, *exc) -> None:
        try:
            self._finish()
        finally:
            self._close()

    # Kept for the tests and tools that look at the inputs directly.
    @property
    def imu(self):
        return None if self.inputs is None else self.inputs.imu

    @property
    def inbox(self):
        return None if self.inputs is None else self.inputs.inbox

    def _fresh(self, name: str) -> dict:
        return self.engine.state_message() if name == "state" else self.engine.map_message()

    # --- the tick ----------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        eng, inputs, outputs = self.engine, self.inputs, self.outputs
        assert inputs is not None and outputs is not None, "tick() outside `async with service`"
        inputs.pump()
        for d in inputs.links:  # a MAVLink link's health becomes the estimator's
            st = d.stats()
            eng.health.set(Flag.IMU_CLOCK_RATE, bool(st.get("clock_rate_mismatch")))
            eng.health.set(Flag.IMU_LINK_DOWN, st.get("link") == "down")
        # Inputs for at most the tick budget: the rest waits in the inbox (which is bounded and
        # drops the excess), so a flood can slow fusion but never stop publication.
        deadline = time.perf_counter() + self._budget_s
        while time.perf_counter() < deadline:
            item = inputs.pop()
            if item is None:
                break
            kind, payload = item
            if self.recorder:
                self.recorder.write(kind, payload)
            eng.ingest(kind, payload, now)
        self.backlog = len(inputs)
        dropped = inputs.inbox.counters["dropped_overflow"]
        if dropped > self._dropped_seen:
            self._dropped_seen = dropped
            eng.health.event(Flag.OVERLOAD, eng.filt.t)
        for r in eng.take_results():
            outputs.publish("status", protocol.status_message(r.t, r.statuses, r.sample))
        outputs.publish("state", eng.state_message(now))
        t, xv, P = eng.last_output  # the estimate just published, not predicted again
        if t is not None:
            for sink in inputs.estimate_sinks:
                sink.set_estimate(t, xv, P)
        # Each output on its own: one that fails is counted and skipped to its next time, and
        # never holds back the others (a failing map once stopped diagnostics and checkpoints).
        if now >= self._next_map:
            self._next_map = now + self._map_period
            self._guarded("map", lambda: outputs.publish("map", eng.map_message()))
        if now >= self._next_diag:
            self._next_diag = now + self._diag_period
            self._guarded("diagnostics", lambda: outputs.publish(
                "diagnostics", eng.diagnostics(self.loop_stats(), self.input_stats(), now)))
        self._guarded("queries", outputs.answer_queries)
        if self.checkpointer is not None:
            ckw = self.checkpointer
            self._guarded("checkpoint", lambda: ckw.maybe_write(now, eng))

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
        return {} if self.inputs is None else self.inputs.stats()

    # --- the loop ----------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event | None = None) -> None:
        async with self:
            await self._loop(stop)

    async def _loop(self, stop: asyncio.Event | None) -> None:
        loop = asyncio.get_running_loop()
        self.stop_event = stop = stop or asyncio.Event()
        period = self._period
        self._t_start = time.monotonic()
        self._next_map = self._next_diag = 0.0
        next_tick = loop.time()
        self.started.set()
        log.info("bslam running: vehicle %s, imu %s", self.cfg.keys.vehicle, self.imu.name if self.imu else "?")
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

    def _finish(self) -> None:
        """Fuse what waits behind the latency horizon and publish it: the last state is the best
        one, and it is what a replay of the recording ends with; then the last checkpoint."""
        eng, outputs, now = self.engine, self.outputs, time.monotonic()
        try:
            if outputs is not None:
                self._guarded("finish", eng.finish)
                eng.take_results()
                self._guarded("state", lambda: outputs.publish("state", eng.state_message(now)))
                self._guarded("map", lambda: outputs.publish("map", eng.map_message()))
                self._guarded("diagnostics", lambda: outputs.publish(
                    "diagnostics", eng.diagnostics(self.loop_stats(), self.input_stats(), now)))
        finally:
            if self.checkpointer is not None:  # the last one, after the final fuse
                try:
                    eng.finish()
                    self.checkpointer.close(eng)
                except Exception as e:
                    log.error("final checkpoint: %s: %s", type(e).__name__, e)

    def _close(self) -> None:
        if self.recorder:
            self.recorder.close()
        if self.inputs is not None:
            self.inputs.close()
        if self.outputs is not None:
            self.outputs.close()
        if self._own_session and self.session is not None:
            self.session.close()
        log.info("bslam stopped after %d ticks", self.ticks)


def install_signal_handlers(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
