"""Why the loop was late: every deadline miss attributed to what held it.

A tick is missed when the loop wakes more than a period after the tick was due. Between the
end of its last step and that wake the loop thread was only waiting, so the time went to one of:

- ``step``: the loop's own previous step was still running when the tick fell due;
- ``gc``: a garbage collection (in either thread: it holds the GIL) covered most of the delay;
- ``other_threads``: the process's other threads kept a core busy meanwhile: the fusion worker
  holding the GIL (a C call that does not release it), or the loop's own core taken from it;
- ``scheduler``: the process hardly ran at all: the cores went to other processes (or, in a
  virtual machine, to the host).

The process CPU time over the delay tells the last two apart. The counts and the latest misses
go into the diagnostics, so a miss in the field says where to look. The remedies are here too:
the heap frozen at start (``settle_heap``: a full collection then scans only what the run
allocated, not the interpreter's and the libraries' objects) and, where allowed, a real-time
priority for the loop thread (``set_realtime``). bench/null_loop.py measures what the computer
alone costs an empty loop.
"""
from __future__ import annotations

import gc
import os
import time
from collections import deque

CAUSES = ("step", "gc", "other_threads", "scheduler")


class GcPauses:
    """The pauses of the garbage collector, from ``gc.callbacks`` (any thread)."""

    def __init__(self, keep: int = 64):
        self.count = [0, 0, 0]
        self.total_s = 0.0
        self.max_s = 0.0
        self._start: float | None = None
        self._recent: deque = deque(maxlen=keep)  # (start, end, generation)

    def install(self) -> "GcPauses":
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)
        return self

    def remove(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def _callback(self, phase: str, info: dict) -> None:
        now = time.perf_counter()
        if phase == "start":
            self._start = now
            return
        if self._start is None:
            return
        dt = now - self._start
        gen = int(info.get("generation", 0))
        self.count[min(gen, 2)] += 1
        self.total_s += dt
        self.max_s = max(self.max_s, dt)
        self._recent.append((self._start, now, gen))
        self._start = None

    def within(self, t0: float, t1: float) -> float:
        """Seconds of collection inside [t0, t1] (perf_counter)."""
        return sum(max(0.0, min(e, t1) - max(s, t0)) for s, e, _ in self._recent if e > t0 and s < t1)

    def stats(self) -> dict:
        return {"collections": list(self.count), "total_ms": round(1000 * self.total_s, 3),
                "max_ms": round(1000 * self.max_s, 3)}


def attribute(late_s: float, own_s: float, gc_s: float, cpu_share: float) -> str:
    """The cause of a miss ``late_s`` late: the loop's own step if it ran past the due time for
    half the delay or more, else a collection covering half of it, else the process's other
    threads if the process kept half a core busy, else the scheduler."""
    if own_s >= 0.5 * late_s:
        return "step"
    if gc_s >= 0.5 * late_s:
        return "gc"
    if cpu_share >= 0.5:
        return "other_threads"
    return "scheduler"


class MissLog:
    """Counts the misses by cause and keeps the latest ones for the diagnostics."""

    def __init__(self, gc_pauses: GcPauses | None = None, keep: int = 8):
        self.gc = gc_pauses
        self.by_cause = dict.fromkeys(CAUSES, 0)
        self.latest: deque = deque(maxlen=keep)
        self._step_end = time.perf_counter()
        self._cpu_at_end = time.process_time()
        self._step_s = 0.0
        self._step_cpu_s = 0.0
        self._step_what = ""

    def step_done(self, started: float, thread_cpu_at_start: float, what: str) -> None:
        """Called at the end of every loop step (perf_counter and the loop thread's CPU time at
        its start, what it did). A step whose wall time is far above its thread's CPU time was
        waiting: for the GIL, a lock, or a core."""
        self._step_end = time.perf_counter()
        self._cpu_at_end = time.process_time()
        self._step_s = self._step_end - started
        self._step_cpu_s = time.thread_time() - thread_cpu_at_start
        self._step_what = what

    def miss(self, late_s: float, period_s: float, worker_busy: bool) -> str:
        """A miss, detected on waking ``late_s`` after the tick fell due: attribute and count it."""
        now, cpu = time.perf_counter(), time.process_time()
        due = now - late_s
        # The previous step ran past the moment the tick fell due: the loop itself was busy.
        own = max(0.0, self._step_end - due)
        idle_from = max(self._step_end, due)
        idle = max(now - idle_from, 1e-9)
        gc_s = self.gc.within(due, now) if self.gc is not None else 0.0
        cpu_share = (cpu - self._cpu_at_end) / max(now - self._step_end, 1e-9)
        cause = attribute(late_s, own, gc_s, cpu_share)
        self.by_cause[cause] += 1
        self.latest.append({
            "at": round(time.monotonic(), 3), "cause": cause, "late_ms": round(1000 * late_s, 2), "gc_ms": round(1000 * gc_s, 2),
            "idle_ms": round(1000 * idle, 2), "cpu_share": round(cpu_share, 2),
            "worker_busy": worker_busy, "previous_step_ms": round(1000 * self._step_s, 2),
            "previous_step_cpu_ms": round(1000 * self._step_cpu_s, 2),
            "previous_step": self._step_what, "period_ms": round(1000 * period_s, 2)})
        return cause

    def stats(self) -> dict:
        return {"by_cause": dict(self.by_cause), "latest": list(self.latest)}


def settle_heap() -> None:
    """Collect once, then freeze what survives (modules, configuration, the resumed map's
    objects) out of the collector's reach: the full collections of a long run, 15-20 ms each
    at 200 landmarks when they scanned everything, then cost what the run itself keeps."""
    gc.collect()
    gc.freeze()


def unsettle_heap() -> None:
    gc.unfreeze()


def set_realtime(priority: int) -> str:
    """Put the calling thread (the loop's) under SCHED_FIFO at ``priority``; the worker and the
    transport threads, started before, keep the normal scheduler. Returns what happened, for
    the diagnostics: "off", "fifo:N", or "refused: ..." (no CAP_SYS_NICE, or not Linux).
    Threads and processes it starts later get the normal scheduler (SCHED_RESET_ON_FORK)."""
    if priority <= 0:
        return "off"
    try:
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, policy, os.sched_param(priority))  # 0: this thread (Linux)
    except (AttributeError, OSError) as e:
        return f"refused: {type(e).__name__}: {e}"
    return f"fifo:{priority}"


def clear_realtime() -> None:
    """Back to the normal scheduler (the loop ended; the thread may go on, as in tests)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
