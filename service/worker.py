"""Fusion off the loop thread: one worker runs the estimator's jobs in the order they were given.

A frame of a large map takes tens of milliseconds (26 ms at 1000 landmarks); run inline, it
holds back every state publication behind it. Here the loop hands the fusion work over as jobs
and keeps publishing the output predictor's state. numpy releases the GIL inside its kernels, so
the covariance update runs on the other core meanwhile.

The rule that makes it safe is mutual exclusion, not locking of every structure: the worker runs
one job at a time, and between two jobs the loop may *enter* (``try_enter``): the worker then
parks until the loop ``leave``s. The loop touches the estimator only while it is in; outside, it
reads only what the estimator published after its last job (the fused anchor, see
``FusionBuffer.output``). The jobs run in submission order whoever runs them, so the numbers are
those of running them inline (a replay is exact).
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Callable

log = logging.getLogger("bslam")


class FusionWorker:
    def __init__(self, name: str = "bslam-fusion"):
        self._cv = threading.Condition()
        self._jobs: deque = deque()
        self._busy = False  # a job is running on the worker
        self._want = False  # the loop asked to enter
        self._inside = False  # the loop is in
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        #: Called from the worker when it parks for a loop that asked to enter and gave up waiting
        #: (so the loop can come in at once rather than at its next tick).
        self.on_parked: Callable[[], None] | None = None
        #: Called after every job, on the thread that ran it (the estimator publishes its anchor).
        self.after: Callable[[], None] | None = None
        #: Called with the description of a job that raised (the engine flags and counts it).
        self.on_error: Callable[[str], None] | None = None
        self.jobs_done = 0
        self.errors = 0
        self.last_error: str | None = None
        self.max_job_s = 0.0
        self.busy_s = 0.0
        self.max_pending = 0

    def start(self) -> "FusionWorker":
        self._thread.start()
        return self

    # --- the loop's side ---------------------------------------------------------------------
    def submit(self, fn: Callable, *args) -> None:
        with self._cv:
            self._jobs.append((fn, args))
            self.max_pending = max(self.max_pending, len(self._jobs))
            self._cv.notify_all()

    def try_enter(self, timeout: float = 0.0) -> bool:
        """Enter if the worker is between jobs within ``timeout`` s. If not, the request stays:
        the worker parks after its job and calls ``on_parked``."""
        with self._cv:
            if not self._thread.is_alive():  # not started, or stopped: nothing runs beside us
                self._inside = True
                return True
            self._want = True
            if not self._cv.wait_for(lambda: not self._busy, timeout):
                return False
            self._want = False
            self._inside = True
            return True

    def leave(self) -> None:
        with self._cv:
            self._inside = False
            self._cv.notify_all()

    @property
    def inside(self) -> bool:
        """Is the caller's side (the loop) in? Reads of the estimator are safe only then."""
        return self._inside

    def run_pending(self) -> None:
        """Run the waiting jobs on the calling thread; only while in (the worker is parked)."""
        assert self._inside, "run_pending() outside try_enter/leave"
        while True:
            with self._cv:
                if not self._jobs:
                    return
                fn, args = self._jobs.popleft()
            self._execute(fn, args)

    def wait_idle(self, timeout: float) -> bool:
        """Wait (outside) until every job given so far has run; False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._jobs and not self._busy, timeout)

    @property
    def busy(self) -> bool:
        """A job is running (read without the lock: for the loop's miss log only)."""
        return self._busy

    @property
    def pending(self) -> int:
        return len(self._jobs)

    def stats(self) -> dict:
        return {"jobs_done": self.jobs_done, "pending": len(self._jobs), "max_pending": self.max_pending,
                "errors": self.errors, "last_error": self.last_error,
                "max_job_ms": round(1000 * self.max_job_s, 3), "busy_s": round(self.busy_s, 3)}

    def close(self, timeout: float = 5.0) -> None:
        """Stop after the job in hand; waiting jobs are left (run them first with run_pending)."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    # --- the worker's side -------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cv:
                parked_told = False
                while not self._closed and (self._inside or self._want or not self._jobs):
                    if self._want and not self._inside and not parked_told and self.on_parked is not None:
                        parked_told = True
                        try:
                            self.on_parked()
                        except Exception as e:  # the loop is gone (shutdown): it will not come
                            log.debug("fusion worker: on_parked: %s", e)
                    self._cv.wait()
                if self._closed:
                    return
                fn, args = self._jobs.popleft()
                self._busy = True
            try:
                self._execute(fn, args)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def _execute(self, fn: Callable, args: tuple) -> None:
        t0 = time.perf_counter()
        try:
            fn(*args)
        except Exception as e:  # a bug must not end fusion: counted, logged, the next job runs
            self.errors += 1
            self.last_error = f"{getattr(fn, '__qualname__', fn)}: {type(e).__name__}: {e}"
            log.error("fusion job failed: %s", self.last_error)
            if self.on_error is not None:
                try:
                    self.on_error(self.last_error)
                except Exception as e2:
                    log.error("fusion worker: on_error: %s", e2)
        finally:
            if self.after is not None:
                try:
                    self.after()
                except Exception as e:
                    self.errors += 1
                    self.last_error = f"after: {type(e).__name__}: {e}"
            dt = time.perf_counter() - t0
            self.jobs_done += 1
            self.busy_s += dt
            self.max_job_s = max(self.max_job_s, dt)
