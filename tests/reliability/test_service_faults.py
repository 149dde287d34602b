"""Faults around the service process, for real: floods and oversized payloads from another zenoh
session, SIGTERM under load, the zenoh peer the service connects to restarting, a publisher
dying and coming back. No timing is asserted; the measured figures are printed here, and
`make soak` (bench/soak_load.py) measures them properly for docs/reliability.md."""
from __future__ import annotations

import asyncio
import math
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from service import config, protocol
from service.loop import Service
from service.session import client_config, open_session
from tests.service.conftest import free_port


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def wait_for(pred, timeout: float, step: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


def start_service(port: int, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "service", "run", "--listen", f"tcp/127.0.0.1:{port}", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )


def flood(session, keys, stop: threading.Event, counts: dict) -> None:
    """Honest IMU at 200 Hz in batches, frames at 1000 Hz, 1 MiB payloads and junk on every
    input key, as fast as the loop below manages."""
    big = b"\x00" * (1024 * 1024)
    t = 0.0
    k = 0
    while not stop.is_set():
        t += 0.005
        session.put(keys.imu, protocol.encode_imu([protocol.ImuSample(t, 0.0, 0.0, 0.0)]))
        for j in range(5):
            session.put(keys.bearings, protocol.pack({"t": t + 0.001 * j, "pan": 0.0, "obs": [[k % 50, 0.1]]}))
        session.put(keys.bearings, b"\xc1junk")
        if k % 4 == 0:
            session.put(keys.imu, big)
            session.put(keys.bearings, big)
        counts["sent"] += 8
        k += 1
        time.sleep(0.005)


def test_flood_and_megabyte_payloads_keep_the_loop_publishing_memory_bounded_and_sigterm_quick():
    port = free_port()
    proc = start_service(port)
    client = open_session(client_config([f"tcp/127.0.0.1:{port}"]))
    keys = protocol.Keys()
    states: list[tuple[float, dict]] = []
    diags: list[dict] = []
    sub = client.declare_subscriber(keys.state, lambda s: states.append((time.monotonic(), protocol.unpack(s.payload.to_bytes()))))
    dsub = client.declare_subscriber(keys.diagnostics, lambda s: diags.append(protocol.unpack(s.payload.to_bytes())))
    stop = threading.Event()
    counts = {"sent": 0}
    try:
        assert wait_for(lambda: states and diags, 20), "the service never published"
        rss0 = rss_mb(proc.pid)
        th = threading.Thread(target=flood, args=(client, keys, stop, counts), daemon=True)
        th.start()
        t0 = time.monotonic()
        n_diag = len(diags)
        time.sleep(8.0)
        rss_flood = rss_mb(proc.pid)
        n_during = sum(1 for ts, _ in states if ts >= t0 + 1.0)
        during = [m["seq"] for ts, m in states if ts >= t0 + 1.0]
        inbox = diags[-1]["inputs"]["inbox"]
        stop.set()
        th.join(5)
        sent_stop = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
        exit_s = time.monotonic() - sent_stop
        print(f"\nflood: {counts['sent']} records sent in 8 s; {n_during} states in the last 7 s "
              f"(100 Hz loop); RSS {rss0:.0f} -> {rss_flood:.0f} MB; SIGTERM to exit {exit_s:.2f} s")
        assert proc.returncode == 0, out[-3000:]
        # Every tick published its state under the flood (seq counts states; none missing on
        # loopback); how many ticks per second is a benchmark figure (bench/soak_load.py).
        assert len(diags) > n_diag and during and during[-1] > during[0]
        assert len(during) >= 0.95 * (during[-1] - during[0] + 1), "ticks went by without a state"
        assert inbox["dropped_too_large"] > 0  # the 1 MiB payloads never entered the inbox
        assert rss_flood < rss0 + 150, "memory grew with the flood: the inbox bound failed"
        last = states[-1][1]
        assert last["status"] != "tracking" or all(math.isfinite(c) for c in last["cov"])
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
        sub.undeclare()
        dsub.undeclare()
        client.close()


@pytest.mark.asyncio
async def test_the_zenoh_peer_the_service_connects_to_restarts():
    """The service connects to a router (peer) that goes away and comes back on the same port:
    the loop keeps its rate, and a subscriber on the new router gets states again."""
    port = free_port()
    router_ep = f"tcp/127.0.0.1:{port}"
    router_cfg = {"mode": "peer", "listen": [router_ep], "connect": [], "multicast_scouting": False}
    router = open_session(router_cfg)
    cfg = config.load(env={}, overrides={"zenoh": {"listen": "", "connect": router_ep}})
    svc = Service(cfg)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    keys = cfg.keys
    got: list[dict] = []
    try:
        sub = router.declare_subscriber(keys.state, lambda s: got.append(protocol.unpack(s.payload.to_bytes())))
        for _ in range(100):
            if got:
                break
            await asyncio.sleep(0.1)
        assert got, "no state through the router"
        sub.undeclare()
        router.close()
        ticks_before = svc.ticks
        await asyncio.sleep(2.0)
        assert svc.ticks > ticks_before  # the loop kept going while the peer was away
        router = open_session(router_cfg)
        got.clear()
        sub = router.declare_subscriber(keys.state, lambda s: got.append(protocol.unpack(s.payload.to_bytes())))
        for _ in range(200):
            if got:
                break
            await asyncio.sleep(0.1)
        assert got, "the service did not come back to the restarted peer"
        # And inputs flow again: a publisher on the restarted router feeds the service.
        received = svc.engine.received["imu"]
        for k in range(20):
            router.put(keys.imu, protocol.encode_imu([protocol.ImuSample(0.01 * (k + 1), 0.0, 0.0, 0.0)]))
            await asyncio.sleep(0.01)
        for _ in range(50):
            if svc.engine.received["imu"] >= received + 20:
                break
            await asyncio.sleep(0.1)
        assert svc.engine.received["imu"] >= received + 20
        sub.undeclare()
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
        router.close()


@pytest.mark.asyncio
async def test_a_publisher_that_dies_and_returns_is_taken_up_again(endpoint):
    """An IMU publisher stops for 3 s (status goes stale) and a new one resumes on the same clock
    (the outage is bridged): the service tracks the stream again."""
    cfg = config.load(env={}, overrides={"zenoh": {"listen": endpoint}})
    svc = Service(cfg)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    keys = cfg.keys
    t0 = time.monotonic()

    async def publish(seconds: float):
        pub = open_session(client_config([endpoint]))
        try:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                t = time.monotonic() - t0
                pub.put(keys.imu, protocol.encode_imu([protocol.ImuSample(t, 0.0, 0.0, 0.0)]))
                await asyncio.sleep(0.01)
        finally:
            pub.close()

    try:
        await publish(2.0)
        await asyncio.sleep(1.0)
        assert svc.engine.state_message(time.monotonic())["status"] == "stale"
        await asyncio.sleep(2.0)
        await publish(2.0)
        with svc.paused() as eng:
            diag = eng.diagnostics({}, {}, time.monotonic())
        assert diag["fusion_rejected"].get("imu_outage_rejoined", 0) + diag["fusion_rejected"].get("imu_gap", 0) >= 1
        assert "imu_gap_bridged" in diag["health"]["flags"]
        assert svc.engine.fusion.latest_imu_t > 4.5
        assert svc.tick_faults == 0
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)


@pytest.mark.asyncio
async def test_an_exception_in_a_tick_is_counted_flagged_and_survived(endpoint):
    """A bug in the map output (injected) raises on every map tick: the state and the
    diagnostics keep going out, the fault is counted and flagged, the process lives."""
    cfg = config.load(env={}, overrides={"zenoh": {"listen": endpoint}})
    svc = Service(cfg)

    def broken():
        raise RuntimeError("injected")

    svc.engine.map_message = broken
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    client = open_session(client_config([endpoint]))
    got = {"state": [], "diagnostics": []}
    subs = [client.declare_subscriber(getattr(cfg.keys, k), (lambda k: lambda s: got[k].append(protocol.unpack(s.payload.to_bytes())))(k))
            for k in got]
    try:
        await asyncio.sleep(2.5)
        assert svc.tick_faults >= 5 and not task.done()
        assert len(got["state"]) > 50 and got["diagnostics"]
        assert "tick_fault" in got["state"][-1]["flags"]
        assert got["diagnostics"][-1]["loop"]["tick_faults"] >= 1
    finally:
        for s in subs:
            s.undeclare()
        client.close()
        stop.set()
        await asyncio.wait_for(task, 10)
