"""Why the loop was late: every deadline miss attributed to what held it.

A tick is missed when the loop wakes more than a period after the tick was due. Between the
end of its last step and that wake the loop thread was only waiting, so the time went to one of:

- ``host``: a virtual CPU was away for half the delay or more, over the previous step and the
  wait after it: the guest's own CPU accounting (/proc/stat, every field but steal) covers less
  than the wall time on it. In a virtual machine that is the host running something else, or
  pausing the machine, reported as steal or (as on this project's development VM) not at all;
- ``step``: the loop's own previous step was still running when the tick fell due;
- ``gc``: a garbage collection (in either thread: it holds the GIL) covered most of the delay;
- ``other_threads``: the process's other threads kept a core busy meanwhile: the fusion worker
  holding the GIL (a C call that does not release it), or the loop's own core taken from it;
- ``scheduler``: the process hardly ran, and the cores went to other processes of the guest (the
  loop thread's run-delay, from the kernel's schedstat, is recorded beside it; it grows in a
  pause of the whole machine too, so it does not decide).

The process CPU time over the delay tells ``other_threads`` from ``scheduler`` (where /proc/stat
is missing, a host's pause is ``scheduler`` too, or ``step`` if it fell inside one). The counts and the latest misses
go into the diagnostics, so a miss in the field says where to look. The remedies are here too:
the heap frozen at start (``settle_heap``: a full collection then scans only what the run
allocated, not the interpreter's and the libraries' objects) and, where allowed, a real-time
priority for the loop thread (``set_realtime``). bench/null_loop.py measures what the computer
alone costs an empty loop.
"""
from __future__ import annotations

import gc
import os
import threading
import time
from collections import deque

CAUSES = ("step", "gc", "other_threads", "scheduler", "host")


class KernelClocks:
    """What the kernel says the calling thread and the machine did: the thread's run-delay
    (seconds runnable but not running, /proc/<pid>/task/<tid>/schedstat) and each CPU's time as
    the guest accounted it (/proc/stat: every field but steal, and steal). Opened in the thread
    it measures; a missing or unreadable file reads None. ``pread`` on open files: about 1 us and
    8 us here. The paths are parameters so a test can stand in for the host."""

    def __init__(self, schedstat: str | None = None, stat: str = "/proc/stat") -> None:
        self._sched = _open(schedstat or f"/proc/self/task/{threading.get_native_id()}/schedstat")
        self._stat = _open(stat)
        self._hz = float(os.sysconf("SC_CLK_TCK")) if hasattr(os, "sysconf") else 100.0

    def run_delay_s(self) -> float | None:
        if self._sched is None:
            return None
        try:
            return int(os.pread(self._sched, 64, 0).split()[1]) * 1e-9
        except (OSError, ValueError, IndexError):
            return None

    def cpu_times(self) -> list[tuple[float, float]] | None:
        """Per CPU: (seconds accounted to anything but steal, seconds of steal)."""
        if self._stat is None:
            return None
        try:
            out = []
            for line in os.pread(self._stat, 8192, 0).split(b"\n"):
                if not line.startswith(b"cpu") or line.startswith(b"cpu "):
                    continue  # "cpuN user nice system idle iowait irq softirq steal ...", ticks
                f = line.split()
                ticks = [int(v) for v in f[1:9]]
                out.append((sum(ticks[:7]) / self._hz, ticks[7] / self._hz))
            return out or None
        except (OSError, ValueError, IndexError):
            return None

    def close(self) -> None:
        for fd in (self._sched, self._stat):
            if fd is not None:
                os.close(fd)
        self._sched = self._stat = None


def _open(path: str) -> int | None:
    try:
        return os.open(path, os.O_RDONLY)
    except OSError:
        return None


def _away(now: list[tuple[float, float]] | None, then: list[tuple[float, float]] | None,
          wall_s: float) -> tuple[float | None, float | None]:
    """The longest time a CPU was not running the guest over ``wall_s`` (wall time less what the
    guest accounted to it; steal included), and the steal summed over the CPUs."""
    if now is None or then is None or len(now) != len(then):
        return None, None
    away = max(max(0.0, wall_s - (a1 - a0)) for (a1, _), (a0, _) in zip(now, then))
    return away, sum(max(0.0, s1 - s0) for (_, s1), (_, s0) in zip(now, then))


def _ms(v: float | None) -> float | None:
    return None if v is None else round(1000 * v, 2)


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


def attribute(late_s: float, own_s: float, gc_s: float, cpu_share: float,
              away_s: float | None = None) -> str:
    """The cause of a miss ``late_s`` late: the host if a virtual CPU was away for half the delay
    (known from the CPU accounting over the previous step and the wait: a pause inside a step
    makes the step long too), else the loop's own step if it ran past the due time for half the
    delay or more, else a collection covering half of it, else the process's other threads if
    the process kept half a core busy, else the scheduler."""
    if away_s is not None and away_s >= 0.5 * late_s:
        return "host"
    if own_s >= 0.5 * late_s:
        return "step"
    if gc_s >= 0.5 * late_s:
        return "gc"
    if cpu_share >= 0.5:
        return "other_threads"
    return "scheduler"


class MissLog:
    """Counts the misses by cause and keeps the latest ones for the diagnostics."""

    def __init__(self, gc_pauses: GcPauses | None = None, keep: int = 8, clocks: KernelClocks | None = None):
        self.gc = gc_pauses
        self.clocks = clocks  # opened in the loop thread (by ``use_clocks``), or none
        self.by_cause = dict.fromkeys(CAUSES, 0)
        self.away_in_misses_s = 0.0  # how long a virtual CPU was away over the missed delays
        self._run_delay_at_end: float | None = None
        # The CPU accounting at the ends of the last two steps: a miss looks over the previous
        # step and the wait after it.
        self._cpus: deque = deque(maxlen=2)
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
        if self.clocks is not None:
            self._run_delay_at_end = self.clocks.run_delay_s()
            self._cpus.append((self._step_end, self.clocks.cpu_times()))

    def use_clocks(self, clocks: KernelClocks | None) -> None:
        """Measure the run-delay of the calling thread from now on (call it in the loop's thread)."""
        if self.clocks is not None:
            self.clocks.close()
        self.clocks = clocks
        self._run_delay_at_end = None
        self._cpus.clear()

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
        run_delay = away = steal = None
        if self.clocks is not None:
            rd = self.clocks.run_delay_s()
            run_delay = None if rd is None or self._run_delay_at_end is None else max(0.0, rd - self._run_delay_at_end)
            if self._cpus:
                since, cpus = self._cpus[0]
                away, steal = _away(self.clocks.cpu_times(), cpus, now - since)
        cause = attribute(late_s, own, gc_s, cpu_share, away)
        self.by_cause[cause] += 1
        self.away_in_misses_s += away or 0.0
        self.latest.append({
            "run_delay_ms": _ms(run_delay), "vcpu_away_ms": _ms(away), "steal_ms": _ms(steal),
            "at": round(time.monotonic(), 3), "cause": cause, "late_ms": round(1000 * late_s, 2), "gc_ms": round(1000 * gc_s, 2),
            "idle_ms": round(1000 * idle, 2), "cpu_share": round(cpu_share, 2),
            "worker_busy": worker_busy, "previous_step_ms": round(1000 * self._step_s, 2),
            "previous_step_cpu_ms": round(1000 * self._step_cpu_s, 2),
            "previous_step": self._step_what, "period_ms": round(1000 * period_s, 2)})
        return cause

    def stats(self) -> dict:
        return {"by_cause": dict(self.by_cause), "vcpu_away_in_misses_ms": round(1000 * self.away_in_misses_s, 1),
                "latest": list(self.latest)}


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
