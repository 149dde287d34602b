"""Load soak: a real `bslam run` fed by a real `bslam sim` at 10x real time, then a flood on top
(frames at 1000 Hz, 1 MiB payloads, junk on every input key), then SIGTERM.

    .venv/bin/python bench/soak_load.py [--seconds 30] [--out docs/soak-load.json]

Prints and writes: the loop rate and deadline misses from the service's own diagnostics, the
states received per second, the resident memory before, during and after the flood, the
position error against the simulator's truth, what was dropped and counted, and how long
SIGTERM took. Part of `make soak`; the figures go into docs/reliability.md.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service import protocol  # noqa: E402
from service.session import client_config, open_session  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def flood(session, keys, stop: threading.Event, sent: list, now) -> None:
    big = b"\x00" * (1024 * 1024)
    k = 0
    while not stop.is_set():
        t = now()
        for j in range(10):  # ~1000 Hz of frames for unknown ids at plausible (current) times
            session.put(keys.bearings, protocol.pack({"t": t + 0.02 + 0.011 * j, "pan": 0.0, "obs": [[900000 + k % 500, 0.1]]}))
        session.put(keys.bearings, big)
        session.put(keys.imu, big)
        session.put(keys.imu, b"\xc1junk")
        session.put(keys.bearings, b"\xc1junk")
        sent[0] += 14
        k += 1
        time.sleep(0.01)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="flood duration")
    ap.add_argument("--out", default=str(ROOT / "docs" / "soak-load.json"))
    args = ap.parse_args()
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    svc = subprocess.Popen([sys.executable, "-m", "service", "run", "--listen", ep, "--latency", "1.0"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    client = open_session(client_config([ep]))
    keys = protocol.Keys()
    states, truths, diags = [], [], []
    subs = [client.declare_subscriber(keys.state, lambda s: states.append((time.monotonic(), protocol.unpack(s.payload.to_bytes())))),
            client.declare_subscriber(keys.truth, lambda s: truths.append(protocol.unpack(s.payload.to_bytes()))),
            client.declare_subscriber(keys.diagnostics, lambda s: diags.append(protocol.unpack(s.payload.to_bytes())))]
    time.sleep(3.0)
    sim = subprocess.Popen([sys.executable, "-m", "service", "sim", "--connect", ep, "--scenario", "densemap",
                            "--speed", "10", "--epoch", str(time.time())], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, env=env)
    time.sleep(5.0)
    rss_before = rss_mb(svc.pid)
    stop, sent = threading.Event(), [0]
    latest_t = lambda: next((m["t"] for _, m in reversed(states[-5:]) if m["t"] is not None), 0.0)  # noqa: E731
    th = threading.Thread(target=flood, args=(client, keys, stop, sent, latest_t), daemon=True)
    t0 = time.monotonic()
    th.start()
    rss_peak = rss_before
    while time.monotonic() - t0 < args.seconds:
        time.sleep(1.0)
        rss_peak = max(rss_peak, rss_mb(svc.pid))
    stop.set()
    th.join(5)
    t1 = time.monotonic()
    time.sleep(5.0)
    rss_after = rss_mb(svc.pid)
    sim.terminate()
    sim.wait(15)
    t_term = time.monotonic()
    svc.send_signal(signal.SIGTERM)
    svc.wait(30)
    sigterm_s = time.monotonic() - t_term
    time.sleep(0.5)
    for s in subs:
        s.undeclare()
    client.close()

    flood_states = [m for ts, m in states if t0 + 1 <= ts <= t1]
    tt = np.array([m["t"] for m in truths])
    errs = []
    for _, m in states:
        if m["t"] is not None and len(tt) and tt[0] <= m["t"] <= tt[-1]:
            i = int(np.searchsorted(tt, m["t"]))
            tr = truths[min(i, len(truths) - 1)]
            errs.append(math.hypot(m["x"] - tr["x"], m["y"] - tr["y"]))
    last = diags[-1] if diags else {}
    result = {
        "command": "python bench/soak_load.py --seconds %g" % args.seconds,
        "flood_seconds": round(t1 - t0, 1),
        "flood_records_sent": sent[0],
        "states_per_s_during_flood": round(len(flood_states) / max(t1 - t0 - 1, 1e-9), 1),
        "statuses_during_flood": {s: sum(1 for m in flood_states if m["status"] == s) for s in {m["status"] for m in flood_states}},
        "loop": last.get("loop"),
        "inbox": (last.get("inputs") or {}).get("inbox"),
        "rejected": last.get("rejected"),
        "rss_mb": {"before": round(rss_before, 1), "peak": round(rss_peak, 1), "after": round(rss_after, 1)},
        "position_error_m": {"median": round(float(np.median(errs)), 3) if errs else None,
                             "p95": round(float(np.percentile(errs, 95)), 3) if errs else None},
        "sigterm_to_exit_s": round(sigterm_s, 3),
        "exit_code": svc.returncode,
    }
    text = json.dumps(result, indent=2)
    print(text)
    Path(args.out).write_text(text + "\n")
    return 0 if svc.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
