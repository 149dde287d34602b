"""The whole service, fed from another process through zenoh.

A real ``bslam run`` is started from a checkpoint holding a benchmark scene of N landmarks
(bench/perf_scene.py); this process publishes IMU samples at 200 Hz and frames of 10 bearings
of mapped landmarks at 20 Hz, in real time, on the scene's trajectory, and subscribes to the
state and the diagnostics. Measured over a window after a warm-up: the loop's ticks and deadline
misses (the service's own counters, from its diagnostics), the service's CPU share
(/proc/PID/stat), its resident memory (/proc/PID/status), the intervals between received states
(tick jitter as seen by a subscriber), and the latency from an IMU sample's publication to the
first received state whose time includes it.
"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from service import checkpoint, config, protocol
from service.session import client_config, open_session

import perf_scene as ps

ROOT = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def pct(a, q) -> float | None:
    return float(np.percentile(a, q)) if len(a) else None


def run_service(n: int, seconds: float, warmup: float = 4.0, seed: int = 0, progress=None,
                rss_every: float = 1.0, settings: tuple[str, ...] = ()) -> dict:
    """One service run at ``n`` landmarks: ``warmup`` s, then ``seconds`` s measured."""
    cfg = config.load(env={})
    scene = ps.build(n, seed, config=cfg.filter)
    tmp = tempfile.mkdtemp(prefix="bslam-bench-")
    ck = os.path.join(tmp, "map.ckpt")
    checkpoint.write(ck, scene.filt, cfg.raw, {"bench": n})
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "service", "run", "--listen", ep, "--checkpoint", ck, "--resume",
           "--set", "checkpoint.interval=1000000"]
    for kv in settings:  # e.g. loop.realtime_priority=10
        cmd += ["--set", kv]
    svc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    keys = protocol.Keys()
    states: list[tuple[float, float | None, str]] = []
    diags: list[tuple[float, dict]] = []
    session = open_session(client_config([ep]))
    subs = [
        session.declare_subscriber(keys.state, lambda s: states.append(
            (time.perf_counter(), *(lambda m: (m["t"], m["status"]))(protocol.unpack(s.payload.to_bytes()))))),
        session.declare_subscriber(keys.diagnostics, lambda s: diags.append(
            (time.perf_counter(), protocol.unpack(s.payload.to_bytes())))),
    ]
    pub_imu = session.declare_publisher(keys.imu)
    pub_cam = session.declare_publisher(keys.bearings)
    try:
        t_end = time.monotonic() + 60.0
        while not states and time.monotonic() < t_end:
            if svc.poll() is not None:
                raise RuntimeError(f"the service exited: {svc.stderr.read()[-2000:]}")
            time.sleep(0.1)
        if not states:
            raise RuntimeError("no state from the service in 60 s")
        t0_data = scene.filt.t
        k0 = scene.k
        ratio = int(ps.IMU_HZ / ps.FRAME_HZ)
        total = int((warmup + seconds) * ps.IMU_HZ)
        pub_t = np.full(total, np.nan)
        data_t = t0_data + (np.arange(total) + 1) / ps.IMU_HZ
        stop = threading.Event()
        rss: list[tuple[float, float]] = []

        def feed():
            start = time.perf_counter() + 0.05
            for i in range(total):
                if stop.is_set():
                    return
                target = start + i / ps.IMU_HZ
                delay = target - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                t = float(data_t[i])
                s = scene.circle.imu(t - t0_data + k0 / ps.IMU_HZ)
                pub_t[i] = time.perf_counter()
                pub_imu.put(protocol.pack({"t": t, "wz": s.wz, "fx": s.fx, "fy": s.fy}))
                if (i + 1) % ratio == 0:
                    ids = scene.next_ids()
                    tt = t - t0_data + k0 / ps.IMU_HZ
                    obs = [[lid, scene.bearing(lid, tt)] for lid in ids]
                    pub_cam.put(protocol.pack({"t": t, "pan": 0.0, "obs": obs}))

        th = threading.Thread(target=feed, daemon=True)
        th.start()
        # The platform's floor, measured over the same window beside the service.
        rt = next((kv.split("=", 1)[1] for kv in settings if kv.startswith("loop.realtime_priority=")), "0")
        null = subprocess.Popen([sys.executable, str(ROOT / "bench" / "null_loop.py"), "--warmup", str(warmup),
                                 "--seconds", str(seconds), "--realtime-priority", rt],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
        time.sleep(warmup)
        w0 = time.perf_counter()
        c0 = cpu_s(svc.pid)
        next_rss = 0.0
        while th.is_alive():
            now = time.perf_counter()
            if now >= next_rss:
                rss.append((now - w0, rss_mb(svc.pid)))
                next_rss = now + rss_every
                if progress is not None:
                    progress()
            time.sleep(0.05)
        w1 = time.perf_counter()
        c1 = cpu_s(svc.pid)
        try:
            null_out, _ = null.communicate(timeout=30)
            null_loop = json.loads(null_out.strip().splitlines()[-1])
        except (subprocess.TimeoutExpired, ValueError, IndexError) as e:
            null.kill()
            null_loop = {"error": f"{type(e).__name__}: {e}"}
        time.sleep(1.5)  # the last diagnostics
        rss.append((time.perf_counter() - w0, rss_mb(svc.pid)))
    finally:
        try:
            for s in subs:
                s.undeclare()
            session.close()
        finally:
            svc.send_signal(signal.SIGTERM)
            try:
                svc.wait(60)
            except subprocess.TimeoutExpired:
                svc.kill()
                svc.wait()
            for f in os.listdir(tmp):
                os.unlink(os.path.join(tmp, f))
            os.rmdir(tmp)

    # The window's loop counters: from the first diagnostics after w0 to the last one.
    window = [d for ts, d in diags if ts >= w0]
    first, last = (window[0]["loop"], window[-1]["loop"]) if len(window) >= 2 else ({}, {})
    ticks = last.get("ticks", 0) - first.get("ticks", 0)
    misses = last.get("deadline_misses", 0) - first.get("deadline_misses", 0)
    by0 = first.get("misses", {}).get("by_cause", {})
    by1 = last.get("misses", {}).get("by_cause", {})
    miss_causes = {k: v - by0.get(k, 0) for k, v in by1.items()}
    away_ms = (last.get("misses", {}).get("vcpu_away_in_misses_ms", 0.0)
                - first.get("misses", {}).get("vcpu_away_in_misses_ms", 0.0))
    recv = np.array([s[0] for s in states])
    st_t = np.array([np.nan if s[1] is None else s[1] for s in states])
    in_window = (recv >= w0) & (recv <= w1)
    intervals = np.diff(recv[in_window]) * 1e3
    # Latency: each IMU sample published inside the window, to the first state received after
    # it whose time includes it.
    lat = []
    idx_ok = np.flatnonzero(np.isfinite(st_t))
    r_ok, t_ok = recv[idx_ok], st_t[idx_ok]
    for i in np.flatnonzero((pub_t >= w0) & (pub_t <= w1 - 0.5)):
        j = np.searchsorted(r_ok, pub_t[i])
        hit = np.flatnonzero(t_ok[j:j + 50] >= data_t[i] - 1e-9)
        if hit.size:
            lat.append((r_ok[j + hit[0]] - pub_t[i]) * 1e3)
    lat = np.array(lat)
    statuses = [s[2] for s, ok in zip(states, in_window) if ok]
    rss_v = np.array([v for _, v in rss])
    return {
        "landmarks": n,
        "window_s": round(w1 - w0, 2),
        "ticks": ticks,
        "deadline_misses": misses,
        "miss_causes": miss_causes,  # service/misses.py: what held the loop
        "vcpu_away_in_misses_ms": round(away_ms, 1),  # how long a virtual CPU was away over those misses
        "latest_misses": [m for m in last.get("misses", {}).get("latest", []) if m.get("at", w0) >= w0],
        "null_loop": null_loop,  # bench/null_loop.py: an empty loop's misses in the same window
        "gc": last.get("gc"),
        "miss_rate": misses / ticks if ticks else None,
        "max_tick_ms": last.get("max_tick_ms"),
        "loop_rate_hz": ticks / (w1 - w0) if ticks else None,
        "cpu_share": (c1 - c0) / (w1 - w0),
        "rss_mb": {"median": float(np.nanmedian(rss_v)), "max": float(np.nanmax(rss_v)),
                   "first": float(rss_v[0]), "last": float(rss_v[-1])},
        "rss_series": [(round(t, 2), round(v, 2)) for t, v in rss],
        "state_interval_ms": {"median": pct(intervals, 50), "p99": pct(intervals, 99), "p99.9": pct(intervals, 99.9),
                              "max": float(intervals.max()) if intervals.size else None,
                              "over_20ms": int(np.sum(intervals > 20.0)), "count": int(intervals.size)},
        "latency_ms": {"p50": pct(lat, 50), "p99": pct(lat, 99), "p99.9": pct(lat, 99.9),
                       "max": float(lat.max()) if lat.size else None, "count": int(lat.size)},
        "statuses": {s: statuses.count(s) for s in sorted(set(statuses))},
        "states_received": int(in_window.sum()),
    }
