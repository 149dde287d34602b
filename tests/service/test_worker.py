"""The fusion worker (service/worker.py): jobs in order, off the caller's thread, never beside
the loop while it is in; and an engine behind it computes what the inline engine computes."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from service import protocol
from service.engine import Engine
from service.worker import FusionWorker
from tests.reliability.streams import engine, honest_run, records

WAIT = 10.0  # s: generous, these are not timings


@pytest.fixture
def worker():
    w = FusionWorker().start()
    yield w
    w.close()


def _wait_idle(w: FusionWorker) -> None:
    assert w.wait_idle(WAIT)


def test_jobs_run_in_order_on_the_worker_thread(worker):
    seen = []
    for i in range(200):
        worker.submit(lambda i=i: seen.append((i, threading.current_thread().name)))
    _wait_idle(worker)
    assert worker.try_enter(WAIT)
    try:
        assert [i for i, _ in seen] == list(range(200))
        assert {name for _, name in seen} == {"bslam-fusion"}
        assert worker.jobs_done == 200 and worker.pending == 0
    finally:
        worker.leave()


def test_no_job_runs_while_the_loop_is_in(worker):
    ran = threading.Event()
    assert worker.try_enter(WAIT)
    try:
        worker.submit(ran.set)
        assert not ran.wait(0.3)  # held while we are in
        assert worker.pending == 1
    finally:
        worker.leave()
    assert ran.wait(WAIT)


def test_a_long_job_keeps_the_loop_out_and_the_worker_parks_for_it(worker):
    started, release, parked = threading.Event(), threading.Event(), threading.Event()
    worker.on_parked = parked.set
    worker.submit(lambda: (started.set(), release.wait()))
    _wait_started = threading.Event()
    worker.submit(_wait_started.set)  # queued behind the long job
    assert started.wait(WAIT)
    assert not worker.try_enter(0.05)  # the long job holds the estimator
    release.set()
    assert parked.wait(WAIT)  # it finished the job, saw our request and told us
    assert worker.try_enter(0.0)
    try:
        assert not _wait_started.is_set()  # parked: nothing more ran after the long job
        worker.run_pending()  # while in, the waiting jobs may run here
        assert _wait_started.is_set() and worker.pending == 0
    finally:
        worker.leave()


def test_a_failing_job_is_counted_reported_and_the_next_one_runs(worker):
    errors, done = [], threading.Event()
    worker.on_error = errors.append

    def bad():
        raise ZeroDivisionError("injected")

    worker.submit(bad)
    worker.submit(done.set)
    assert done.wait(WAIT)
    _wait_idle(worker)
    assert worker.errors == 1 and "ZeroDivisionError: injected" in worker.last_error
    assert errors and "injected" in errors[0]


def test_an_engine_behind_the_worker_computes_what_the_inline_engine_computes():
    inline = engine()
    w = FusionWorker().start()
    threaded = Engine(inline.cfg, log_interval=inline.logger.interval, executor=w)
    w.after = threaded.fusion.publish_anchor
    try:
        for i, (_, kind, payload) in enumerate(records(honest_run(30.0, seed=5))):
            inline.ingest(kind, payload)
            assert w.try_enter(WAIT)  # the loop's way: in, ingest, out; the jobs run beside it
            try:
                threaded.ingest(kind, payload)
                if i % 7 == 0:  # a state while jobs may still be waiting: the anchor's prediction
                    t, xv, P = threaded.fusion.output()
                    assert t is None or (np.all(np.isfinite(xv)) and np.all(np.isfinite(P)))
            finally:
                w.leave()
        assert w.try_enter(WAIT)
        threaded.finish()
        inline.finish()
        a, b = inline.filt.state, threaded.filt.state
        assert inline.filt.t == threaded.filt.t and a.n == b.n and len(inline.filt.landmarks) > 5
        assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)  # bit for bit
        sa, sb = inline.state_message(), threaded.state_message()
        assert protocol.pack({**sa, "seq": 0}) == protocol.pack({**sb, "seq": 0})
        assert inline.fusion.rejected == threaded.fusion.rejected
        assert inline.map_message()["landmarks"] == threaded.map_message()["landmarks"]
    finally:
        w.leave()
        w.close()


def test_a_new_clock_waiting_behind_a_job_is_not_predicted_across():
    """The front re-anchors on a clock 1e6 s ahead while the worker is in a long job: the output
    predictor must not cross 1e6 s in max_dt steps (2e7 of them) from the old anchor."""
    import dataclasses

    w = FusionWorker().start()
    eng = engine()
    eng = Engine(eng.cfg, log_interval=eng.logger.interval, executor=w)
    w.after = eng.fusion.publish_anchor
    release, started = threading.Event(), threading.Event()
    try:
        recs = records(honest_run(30.0, seed=5), t_to=8.0)
        for _, kind, payload in recs:
            eng.ingest(kind, payload)
        assert w.wait_idle(WAIT)
        w.submit(lambda: (started.set(), release.wait(WAIT)))
        assert started.wait(WAIT)
        t_last = eng.fusion.latest_imu_t
        for k in range(1, 13):  # rejoin_after (10) consistent samples on the new clock
            s = protocol.ImuSample(t_last + 1e6 + 0.01 * k, 0.0, 0.0, 0.0)
            eng.ingest("imu", protocol.encode_imu([dataclasses.replace(s)]))
        out: list = []
        th = threading.Thread(target=lambda: out.append(eng.fusion.output()), daemon=True)
        th.start()
        th.join(WAIT)
        assert not th.is_alive(), "the output predictor is crossing the clock change"
        t, xv, P = out[0]
        assert t is not None and t < t_last + 1.0 and np.all(np.isfinite(P))
        release.set()
        assert w.wait_idle(WAIT)
        t, xv, P = eng.fusion.output()
        assert t == pytest.approx(t_last + 1e6 + 0.12)  # the new clock, once re-anchored
    finally:
        release.set()
        w.close()
