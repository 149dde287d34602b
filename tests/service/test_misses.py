"""Deadline misses attributed to what held the loop (service/misses.py), and the remedies: the
frozen heap and the real-time priority. Each cause is produced for real (a long step, a full
collection, a busy thread, an idle process) and the attribution checked; the live service shows
an injected long step in its diagnostics. No timing is asserted beyond "longer than a period"."""
from __future__ import annotations

import asyncio
import gc
import math
import os
import subprocess
import sys
import threading
import time

import pytest

from service import config, protocol
from service.misses import GcPauses, KernelClocks, MissLog, attribute, clear_realtime, set_realtime
from service.loop import Service
from service.session import client_config, open_session

PERIOD = 0.01


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def test_a_step_that_runs_past_the_tick_is_the_loops_own_miss():
    log = MissLog()
    started, c0 = time.perf_counter(), time.thread_time()
    _spin(0.04)
    log.step_done(started, c0, "tick+map")
    cause = log.miss(late_s=0.035, period_s=PERIOD, worker_busy=False)
    assert cause == "step"
    m = log.stats()["latest"][-1]
    assert m["previous_step"] == "tick+map" and m["previous_step_ms"] >= 35


def test_a_full_collection_in_the_delay_is_the_collectors():
    pauses = GcPauses().install()
    junk = [[{} for _ in range(50)] for _ in range(20000)]  # a heap worth scanning
    try:
        log = MissLog(pauses)
        log.step_done(time.perf_counter(), time.thread_time(), "input")
        t0 = time.perf_counter()
        gc.collect()
        late = time.perf_counter() - t0
        assert pauses.count[2] >= 1 and pauses.total_s > 0
        assert log.miss(late_s=late, period_s=PERIOD, worker_busy=False) == "gc"
    finally:
        pauses.remove()
        del junk
    assert pauses._callback not in gc.callbacks


def test_an_idle_process_is_the_schedulers_and_a_busy_thread_is_other_threads():
    log = MissLog()  # no kernel clocks: an idle process cannot be told from the host's pause
    log.step_done(time.perf_counter(), time.thread_time(), "input")
    time.sleep(0.04)  # nobody in this process runs
    assert log.miss(late_s=0.035, period_s=PERIOD, worker_busy=False) == "scheduler"

    log.step_done(time.perf_counter(), time.thread_time(), "input")
    th = threading.Thread(target=_spin, args=(0.06,))
    th.start()
    time.sleep(0.04)  # the loop waits; another thread of the process keeps a core busy
    cause = log.miss(late_s=0.035, period_s=PERIOD, worker_busy=True)
    th.join()
    m = log.stats()["latest"][-1]
    assert m["cpu_share"] > 0.05 and m["worker_busy"]  # the busy thread is seen
    # On a quiet machine the spinning thread has its core (share near 1); on one loaded past
    # its cores it may get under half of one, and then the scheduler is the right answer.
    assert cause == ("other_threads" if m["cpu_share"] >= 0.5 else "scheduler")
    assert sum(log.stats()["by_cause"].values()) == 2


needs_proc = pytest.mark.skipif(KernelClocks().cpu_times() is None or KernelClocks().run_delay_s() is None,
                                reason="no /proc/stat or schedstat here")


def _proc_stat(accounted_ticks: list[int], steal_ticks: list[int]) -> str:
    """A /proc/stat whose CPUs accounted the given ticks (all as user time) and steal."""
    total = [sum(accounted_ticks), sum(steal_ticks)]
    rows = [("cpu ", *total)] + [(f"cpu{i}", a, st) for i, (a, st) in enumerate(zip(accounted_ticks, steal_ticks))]
    return "".join(f"{name} {a} 0 0 0 0 0 0 {st} 0 0\n" for name, a, st in rows) + "intr 0\n"


def test_a_virtual_cpu_away_for_the_delay_is_the_hosts(tmp_path):
    """The host stands in as /proc/stat: over a 60 ms sleep one CPU accounts all of its time and
    the other only a tenth of it (the rest never reached the guest, as in this VM's pauses):
    the host's miss. Accounted in full, the same sleep is the scheduler's."""
    hz = os.sysconf("SC_CLK_TCK")
    stat, sched = tmp_path / "stat", tmp_path / "schedstat"
    sched.write_text("100 200 3\n")
    for lost, cause in ((0.9, "host"), (0.0, "scheduler")):
        stat.write_text(_proc_stat([1000, 1000], [0, 0]))
        log = MissLog(clocks=KernelClocks(schedstat=str(sched), stat=str(stat)))
        log.step_done(time.perf_counter(), time.thread_time(), "input")
        t0 = time.perf_counter()
        time.sleep(0.06)
        ticks = math.ceil((time.perf_counter() - t0) * hz) + 1  # all the wall time, however long the sleep
        stat.write_text(_proc_stat([1000 + ticks, 1000 + round((1 - lost) * ticks)], [0, 0]))
        assert log.miss(late_s=0.05, period_s=PERIOD, worker_busy=False) == cause
        m = log.stats()["latest"][-1]
        assert m["run_delay_ms"] == 0.0 and m["steal_ms"] == 0.0
        assert (m["vcpu_away_ms"] >= 25) == (cause == "host")
        log.clocks.close()


def test_kernel_clocks_read_this_machine_or_say_none(tmp_path):
    clocks = KernelClocks(schedstat=str(tmp_path / "missing"), stat=str(tmp_path / "missing"))
    assert clocks.run_delay_s() is None and clocks.cpu_times() is None
    log = MissLog(clocks=clocks)  # unknown: no cause beyond the scheduler is claimed
    log.step_done(time.perf_counter(), time.thread_time(), "input")
    time.sleep(0.03)
    assert log.miss(late_s=0.025, period_s=PERIOD, worker_busy=False) == "scheduler"
    assert log.stats()["latest"][-1]["vcpu_away_ms"] is None
    (tmp_path / "garbled").write_text("cpu0 a b c\n")
    assert KernelClocks(stat=str(tmp_path / "garbled")).cpu_times() is None
    here = KernelClocks()
    if here.cpu_times() is not None:
        assert len(here.cpu_times()) >= 1 and all(a >= 0 and st >= 0 for a, st in here.cpu_times())


@needs_proc
def test_a_thread_that_waits_for_a_core_taken_by_other_processes_is_the_schedulers():
    """Pinned with three spinning processes to one core, at the lowest priority (so the kernel
    does not favour it for having slept), a thread that wakes every half millisecond spends most
    of the time runnable but not running, and the core's time is accounted to the spinners: the
    scheduler's miss."""
    cpu = min(os.sched_getaffinity(0))
    spin = f"import os, time\nos.sched_setaffinity(0, {{{cpu}}})\nend = time.time() + 3\nwhile time.time() < end: pass"
    hogs = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(3)]
    result: dict = {}

    def pinned():
        os.sched_setaffinity(0, {cpu})  # this thread only, as is its nice value (Linux)
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        log = MissLog(clocks=KernelClocks())
        time.sleep(0.5)  # the hogs are spinning
        t0 = time.perf_counter()
        log.step_done(t0, time.thread_time(), "input")
        while time.perf_counter() - t0 < 0.2:
            time.sleep(0.0005)
        result["cause"] = log.miss(late_s=time.perf_counter() - t0, period_s=PERIOD, worker_busy=False)
        result["miss"] = log.stats()["latest"][-1]

    th = threading.Thread(target=pinned)
    th.start()
    th.join()
    for h in hogs:
        h.kill()
        h.wait()
    assert result["miss"]["run_delay_ms"] > 100, result  # three hogs: about 3/4 of the 200 ms
    # A pause of this VM inside the 200 ms (they come every few minutes here) would be the host's.
    assert result["cause"] == ("host" if result["miss"]["vcpu_away_ms"] >= 0.5 * result["miss"]["late_ms"]
                               else "scheduler"), result


@pytest.mark.parametrize("late, own, gc_s, share, away, cause", [
    (0.03, 0.02, 0.0, 0.9, None, "step"),
    (0.03, 0.02, 0.0, 0.9, 0.02, "host"),  # a long step because the machine was away
    (0.03, 0.01, 0.02, 0.9, 0.01, "gc"),
    (0.03, 0.01, 0.01, 0.9, 0.0, "other_threads"),
    (0.03, 0.0, 0.0, 0.2, None, "scheduler"),  # the CPU accounting unknown
    (0.03, 0.0, 0.0, 0.2, 0.01, "scheduler"),
    (0.03, 0.0, 0.0, 0.2, 0.02, "host"),
    (0.03, 0.0, 0.0, 0.2, 0.015, "host"),  # half the delay is the boundary
    (0.03, 0.015, 0.0, 0.0, None, "step"),
])
def test_the_attribution_rule(late, own, gc_s, share, away, cause):
    assert attribute(late, own, gc_s, share, away) == cause


def test_realtime_priority_is_set_on_the_calling_thread_only_and_cleared():
    """In a thread of its own, so the test process keeps its scheduler whatever happens."""
    seen: dict = {}

    def loop_thread():
        seen["set"] = set_realtime(7)
        seen["policy"] = os.sched_getscheduler(0)
        child: dict = {}
        t = threading.Thread(target=lambda: child.update(policy=os.sched_getscheduler(0)))
        t.start()
        t.join()
        seen["child"] = child["policy"]
        clear_realtime()
        seen["after"] = os.sched_getscheduler(0)

    th = threading.Thread(target=loop_thread)
    th.start()
    th.join()
    assert set_realtime(0) == "off"
    if seen["set"].startswith("refused"):  # no CAP_SYS_NICE here: said so, nothing changed
        assert seen["policy"] == os.SCHED_OTHER
        pytest.skip(f"this machine refuses SCHED_FIFO: {seen['set']}")
    assert seen["set"] == "fifo:7"
    assert seen["policy"] & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO
    assert seen["child"] == os.SCHED_OTHER  # threads it starts get the normal scheduler
    assert seen["after"] == os.SCHED_OTHER
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_realtime_priority_out_of_range_is_refused():
    with pytest.raises(config.ConfigError, match="realtime_priority"):
        config.load(env={}, overrides={"loop": {"realtime_priority": 100}})


@pytest.mark.asyncio
async def test_a_live_service_reports_an_injected_long_step_in_its_diagnostics(endpoint):
    cfg = config.load(env={}, overrides={"zenoh": {"listen": endpoint}, "loop": {"diagnostics_rate_hz": 10.0}})
    svc = Service(cfg)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    client = open_session(client_config([endpoint]))
    diags: list[dict] = []
    sub = client.declare_subscriber(cfg.keys.diagnostics, lambda s: diags.append(protocol.unpack(s.payload.to_bytes())))
    try:
        end = time.monotonic() + 10
        while not diags and time.monotonic() < end:
            await asyncio.sleep(0.05)
        assert diags, "no diagnostics"
        loop0 = diags[-1]["loop"]
        assert loop0["realtime"] == "off" and set(loop0["misses"]["by_cause"]) == {"step", "gc", "other_threads", "scheduler", "host"}
        assert "collections" in loop0["gc"]
        # A query handler that holds the loop for five periods: the next tick is missed by the loop itself.
        outputs = svc.outputs
        answer = outputs.answer_queries
        once = [True]

        def slow_answer():
            if once[0]:
                once[0] = False
                _spin(0.06)
            answer()

        outputs.answer_queries = slow_answer
        n0 = svc.deadline_misses
        end = time.monotonic() + 10
        while (not diags or diags[-1]["loop"]["misses"]["by_cause"]["step"] < 1) and time.monotonic() < end:
            await asyncio.sleep(0.05)
        last = diags[-1]["loop"]
        assert svc.deadline_misses > n0
        assert last["misses"]["by_cause"]["step"] >= 1
        assert any(m["cause"] == "step" and m["previous_step_ms"] >= 50 for m in last["misses"]["latest"])
    finally:
        sub.undeclare()
        client.close()
        stop.set()
        await asyncio.wait_for(task, 20)
    assert not gc.isenabled() or gc.get_freeze_count() == 0  # the heap unfrozen after the loop
