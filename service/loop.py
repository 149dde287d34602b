"""The service process: an asyncio loop around the engine, talking zenoh.

The loop wakes on its fixed-rate tick and whenever an input arrives. Each step takes the input
records the drivers collected and ingests them in order; a motion sample gets its state
published at once (``loop.state_on_motion``), and every tick publishes one if none went out since
the last (so staleness shows). The tick also publishes the per-measurement status records, the
map and the diagnostics (at their own rates) and answers queued queries. zenoh callbacks only
hand data over; all zenoh calls are made here, on the loop.

Fusion runs on a worker thread (service/worker.py, ``loop.fusion_thread``): the loop enters
between two of its jobs to ingest and read the estimator, and when a long job (a frame of a
large map) keeps it out, it still publishes the state from the last fused anchor.
"""
from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import sys
import time

from . import protocol
from .checkpoint import Writer
from .config import ServiceConfig
from .engine import Engine, RateLimitedLog
from .health import Flag
from .inputs import Inputs
from .misses import GcPauses, KernelClocks, MissLog, clear_realtime, set_realtime, settle_heap, unsettle_heap
from .outputs import Outputs
from .recording import Recorder
from .sensors import Registry
from .session import open_session
from .worker import FusionWorker

log = logging.getLogger("bslam")

SWITCH_INTERVAL_S = 0.0005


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
        self.worker: FusionWorker | None = FusionWorker() if lp["fusion_thread"] else None
        self.engine = Engine(cfg, sensors=sensors, executor=self.worker)
        if self.worker is not None:
            self.worker.after = self.engine.fusion.publish_anchor
            self.worker.on_error = self.engine.job_failed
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
        self.steps = 0  # ticks and input wake-ups
        self.states_published = 0
        self.states_while_fusing = 0  # published from the anchor while a job kept the loop out
        self.inputs_held_for_fusion = 0  # steps that left inputs in the inbox: the job queue was full
        self.tick_faults = 0
        self.backlog = 0
        self.gc_pauses = GcPauses()
        self.misses = MissLog(self.gc_pauses)
        self._did: list[str] = []  # what the current step did, for the miss log
        self._dropped_seen = 0
        self._t_start = time.monotonic()
        self._period = 1.0 / lp["rate_hz"]
        self._map_period = 1.0 / lp["map_rate_hz"]
        self._diag_period = 1.0 / lp["diagnostics_rate_hz"]
        self._next_map = self._next_diag = 0.0
        self._budget_s = lp["tick_budget"] * self._period
        self._enter_wait_s = min(0.002, 0.25 * self._period)  # for the job in hand to end
        self._state_on_motion = lp["state_on_motion"]
        self._max_pending = lp["max_pending_jobs"]
        self._state_since_tick = False
        self._inside_due = False  # a step could not enter: the next one tries again
        self._switch_interval: float | None = None
        self._realtime_priority = lp["realtime_priority"]
        self.realtime = "off"
        self._tick_log = RateLimitedLog(lp["log_interval"])

    # --- the parts -----------------------------------------------------------------------------
    async def __aenter__(self) -> "Service":
        self.gc_pauses.install()
        if self.worker is not None:
            # The GIL passes between threads every switch interval (5 ms by default): a loop
            # woken by an input while the worker runs Python would wait that long to publish.
            self._switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(min(self._switch_interval, SWITCH_INTERVAL_S))
            self.worker.start()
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

    @contextlib.contextmanager
    def paused(self, timeout: float = 30.0):
        """Read the estimator from outside the loop (tests, tools): between two fusion jobs."""
        worker = self.worker
        if worker is not None and not worker.try_enter(timeout):
            raise TimeoutError("the fusion worker did not reach the end of its job")
        try:
            yield self.engine
        finally:
            if worker is not None:
                worker.leave()

    # Kept for the tests and tools that look at the inputs directly.
    @property
    def imu(self):
        return None if self.inputs is None else self.inputs.imu

    @property
    def inbox(self):
        return None if self.inputs is None else self.inputs.inbox

    def _fresh(self, name: str) -> dict:
        return self.engine.state_message() if name == "state" else self.engine.map_message()

    # --- a step: the tick, or an input's arrival -----------------------------------------------
    def step(self, now: float, tick: bool) -> None:
        """Inputs are taken and the state published on every step, beside a running fusion
        job (the fusion front shares nothing with it but the health word and the job queue);
        what reads the estimator (status records, map, diagnostics, queries, its health)
        waits until the loop is in, between two jobs."""
        self.steps += 1
        self._did = ["tick" if tick else "input"]
        eng = self.engine
        latest = eng.fusion.latest_imu_t
        self._take_inputs(now)
        if self._state_on_motion and eng.fusion.latest_imu_t != latest:
            self._publish_state(now)
        worker = self.worker
        if tick or self._inside_due:
            if worker is None or worker.try_enter(self._enter_wait_s if tick else 0.0):
                self._inside_due = False
                try:
                    self._step_inside(now, tick)
                finally:
                    if worker is not None:
                        worker.leave()
            else:
                # A long job holds the estimator: the worker parks after it and wakes the loop.
                self._inside_due = True
                if tick and not self._state_since_tick:
                    self.states_while_fusing += 1
                    self._did.append("anchor_state")
                    self._publish_state(now)  # from the last fused anchor
        if tick:
            self._state_since_tick = False

    def _publish_state(self, now: float) -> None:
        eng, inputs, outputs = self.engine, self.inputs, self.outputs
        assert inputs is not None and outputs is not None
        outputs.publish("state", eng.state_message(now))
        self.states_published += 1
        self._state_since_tick = True
        t, xv, P = eng.last_output  # the estimate just published, not predicted again
        if t is not None:
            for sink in inputs.estimate_sinks:
                sink.set_estimate(t, xv, P)

    def _take_inputs(self, now: float) -> None:
        eng, inputs = self.engine, self.inputs
        assert inputs is not None and self.outputs is not None, "step() outside `async with service`"
        inputs.pump()
        for d in inputs.links:  # a MAVLink link's health becomes the estimator's
            st = d.stats()
            eng.health.set(Flag.IMU_CLOCK_RATE, bool(st.get("clock_rate_mismatch")))
            eng.health.set(Flag.IMU_LINK_DOWN, st.get("link") == "down")
        # Inputs for at most the tick budget, and while the fusion keeps up: the rest waits in
        # the inbox (which is bounded and drops the excess), so a flood can slow fusion but
        # never stop publication.
        deadline = time.perf_counter() + self._budget_s
        worker = self.worker
        while time.perf_counter() < deadline:
            if worker is not None and worker.pending >= self._max_pending:
                self.inputs_held_for_fusion += 1
                eng.health.event(Flag.OVERLOAD, eng.t)
                break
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
            eng.health.event(Flag.OVERLOAD, eng.t)

    def _step_inside(self, now: float, tick: bool) -> None:
        eng, outputs, worker = self.engine, self.outputs, self.worker
        assert outputs is not None
        if worker is not None:  # inline, every status computes it afresh
            eng.check_health()
        for r in eng.take_results():
            outputs.publish("status", protocol.status_message(r.t, r.statuses, r.sample))
        if tick and not self._state_since_tick:
            self._publish_state(now)
        # Each output on its own: one that fails is counted and skipped to its next time, and
        # never holds back the others (a failing map once stopped diagnostics and checkpoints).
        if now >= self._next_map:
            self._next_map = now + self._map_period
            self._did.append("map")
            self._guarded("map", lambda: outputs.publish("map", eng.map_message()))
        if now >= self._next_diag:
            self._next_diag = now + self._diag_period
            self._did.append("diagnostics")
            self._guarded("diagnostics", lambda: outputs.publish(
                "diagnostics", eng.diagnostics(self.loop_stats(), self.input_stats(), now)))
        self._guarded("queries", outputs.answer_queries)
        if self.checkpointer is not None and tick:
            ckw = self.checkpointer
            if worker is None:
                self._guarded("checkpoint", lambda: ckw.maybe_write(now, eng))
            elif now >= ckw.next_due:  # encoding copies the covariance: a job, off the loop
                worker.submit(ckw.maybe_write, now, eng)

    def _guarded(self, what: str, fn) -> None:
        try:
            fn()
        except Exception as e:
            self.tick_faults += 1
            self.engine.health.event(Flag.TICK_FAULT, self.engine.t)
            self._tick_log.warn(f"tick_fault_{what}", f"{what}: {type(e).__name__}: {e}")

    def loop_stats(self) -> dict:
        elapsed = max(time.monotonic() - self._t_start, 1e-9)
        return {
            "rate_hz": round(self.ticks / elapsed, 2),
            "target_hz": self.cfg.section("loop")["rate_hz"],
            "ticks": self.ticks,
            "steps": self.steps,
            "deadline_misses": self.deadline_misses,
            "misses": self.misses.stats(),
            "realtime": self.realtime,
            "gc": self.gc_pauses.stats(),
            "states": self.states_published,
            "states_while_fusing": self.states_while_fusing,
            "inputs_held_for_fusion": self.inputs_held_for_fusion,
            "fusion": None if self.worker is None else self.worker.stats(),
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
        wake = asyncio.Event()

        def notify() -> None:  # from any thread
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:  # the loop is closed: shutting down
                pass

        if self.worker is not None:
            self.worker.on_parked = notify
        if self._state_on_motion and self.inputs is not None:
            self.inputs.inbox.on_put = notify
        period = self._period
        settle_heap()
        self.realtime = set_realtime(self._realtime_priority)
        if self.realtime.startswith("refused"):
            log.warning("loop.realtime_priority=%d %s: the loop runs under the normal scheduler",
                        self._realtime_priority, self.realtime)
        self.misses.use_clocks(KernelClocks())  # this thread's run-delay: the host or the scheduler
        self._t_start = time.monotonic()
        self._next_map = self._next_diag = 0.0
        next_tick = loop.time()
        self.started.set()
        log.info("bslam running: vehicle %s, imu %s, fusion %s", self.cfg.keys.vehicle,
                 self.imu.name if self.imu else "?", "on a worker thread" if self.worker else "inline")
        stopping = asyncio.ensure_future(stop.wait())
        woken: asyncio.Future | None = None
        try:
            while not stop.is_set():
                delay = next_tick - loop.time()
                if delay > 0:
                    if woken is None:
                        woken = asyncio.ensure_future(wake.wait())
                    done, _ = await asyncio.wait({woken, stopping}, timeout=delay,
                                                 return_when=asyncio.FIRST_COMPLETED)
                    if stopping in done:
                        break
                    if woken in done:
                        woken = None
                        wake.clear()
                now = loop.time()
                tick = now >= next_tick
                if tick and now - next_tick > period:
                    # Late by more than a whole period: count it and start afresh from now,
                    # rather than firing a burst of catch-up ticks.
                    self.deadline_misses += 1
                    self.misses.miss(now - next_tick, period, self.worker is not None and self.worker.busy)
                    next_tick = now
                t0, c0 = time.perf_counter(), time.thread_time()
                self._guarded("tick", lambda: self.step(time.monotonic(), tick))  # a bug never ends the process
                self.misses.step_done(t0, c0, "+".join(self._did))
                if tick:
                    self.max_tick_s = max(self.max_tick_s, time.perf_counter() - t0)
                    self.ticks += 1
                    next_tick += period
        finally:
            self.misses.use_clocks(None)
            unsettle_heap()
            if self.realtime.startswith("fifo"):
                clear_realtime()
            if self.inputs is not None:
                self.inputs.inbox.on_put = None
            for f in (stopping, woken):
                if f is not None:
                    f.cancel()

    def _finish(self) -> None:
        """Fuse what waits behind the latency horizon and publish it: the last state is the best
        one, and it is what a replay of the recording ends with; then the last checkpoint."""
        eng, outputs, now = self.engine, self.outputs, time.monotonic()
        worker = self.worker
        if worker is not None:  # the jobs waiting run here; the worker stops after the one in hand
            worker.try_enter(timeout=60.0)
            worker.close()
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
        self.gc_pauses.remove()
        if self.worker is not None:
            self.worker.close()
            if self._switch_interval is not None:
                sys.setswitchinterval(self._switch_interval)
                self._switch_interval = None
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
