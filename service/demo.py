"""``bslam demo``: the service and the simulator as separate processes, a live view, plots.

No router, configuration file or network beyond loopback: the service listens on a free
loopback port, the simulator, the web view (``bslam view``, when the ``view`` extra is
installed) and this terminal view connect to it.
"""
from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from . import protocol
from .protocol import Keys
from .session import client_config, open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_or_free(preferred: int) -> int:
    """``preferred`` if nothing listens there (an address to remember), else a free port."""
    try:
        with socket.socket() as s:
            s.bind(("0.0.0.0", preferred))
        return preferred
    except OSError:
        return free_port()


def start_web_view(py: list[str], endpoint: str, args, out: Path, env: dict):
    """``bslam view`` on the demo's service, saving to out/view.rrd; returns (process, address),
    or (None, None) with the reason printed when the view extra is not installed or it fails."""
    from .view import INSTALL_HINT, available

    if not available():
        print(f"web view: not started ({INSTALL_HINT}); then `make demo` serves it too", flush=True)
        return None, None
    web, grpc = port_or_free(args.web_port), port_or_free(args.grpc_port)
    proc = subprocess.Popen(py + ["view", "--connect", endpoint, "--web-port", str(web), "--grpc-port", str(grpc),
                                  "--save", str(out / "view.rrd")],
                            env=env, stdout=subprocess.PIPE, stderr=open(out / "view.log", "w"), text=True)
    deadline = time.monotonic() + 30.0
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if "open http" in line:
            return proc, line.split("open ", 1)[1].strip()
    print(f"web view: did not start (see {out / 'view.log'})", flush=True)
    proc.terminate()
    return None, None


class Scoreboard:
    """Latest state, map and diagnostics, and the estimate-vs-truth history."""

    def __init__(self):
        self.state = self.map = self.diag = None
        self.truth: list[tuple[float, np.ndarray]] = []
        self.track: list[tuple[float, np.ndarray, np.ndarray]] = []

    def on(self, name: str, payload: bytes) -> None:
        msg = protocol.unpack(payload)
        if name == "state":
            self.state = msg
            if msg["t"] is not None:
                xv = np.array([msg[k] for k in ("psi", "vx", "vy", "x", "y")])
                self.track.append((msg["t"], xv, np.array(msg["cov"]).reshape(5, 5)))
        elif name == "map":
            self.map = msg
        elif name == "diagnostics":
            self.diag = msg
        elif name == "truth":
            self.truth.append((msg["t"], np.array([msg[k] for k in ("psi", "vx", "vy", "x", "y")])))

    def error_now(self):
        if not self.truth or not self.state or self.state["t"] is None:
            return None
        t_true, xt = self.truth[-1]
        s = self.state
        e = math.hypot(s["x"] - xt[3], s["y"] - xt[4])
        dpsi = math.degrees(math.remainder(s["psi"] - xt[0], 2 * math.pi))
        return t_true, e, dpsi


def _view(board: Scoreboard, elapsed: float, address: str | None = None) -> str:
    s, d, m = board.state, board.diag, board.map
    lines = [f"bearing-slam demo  {elapsed:6.1f} s wall"]
    if address:
        lines.append(f"  live view: {address}")
    if s:
        lines.append(f"  t {s['t'] or 0:8.2f} s   status {s['status']:<15} x {s['x']:8.2f}  y {s['y']:8.2f}  psi {math.degrees(s['psi']):7.2f} deg")
        sx, sy = math.sqrt(s["cov"][18]), math.sqrt(s["cov"][24])
        lines.append(f"  position sigma x {sx:5.2f} m  y {sy:5.2f} m")
    err = board.error_now()
    if err:
        lines.append(f"  error vs truth: position {err[1]:6.2f} m   heading {err[2]:6.2f} deg")
    if m:
        lines.append(f"  landmarks mapped {len(m['landmarks']):4d}   initializing {len(m['initializing']):3d}")
    if d:
        lp = d["loop"]
        lines.append(f"  loop {lp['rate_hz']:6.1f} Hz (target {lp['target_hz']:.0f})  deadline misses {lp['deadline_misses']}  max tick {lp['max_tick_ms']:.1f} ms")
        rej = d.get("rejected") or {}
        lines.append(f"  rejected inputs: {sum(rej.values())} {rej if rej else ''}")
    return "\n".join(lines)


def run_demo(args) -> int:
    port = args.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    py = [sys.executable, "-m", "service"]
    # At k times real time the camera's latency budget shrinks k times in wall time: scale it.
    latency = str(0.15 * max(1.0, args.speed))
    service = subprocess.Popen(py + ["run", "--listen", endpoint, "--latency", latency],
                               env=env, stdout=open(out / "service.log", "w"), stderr=subprocess.STDOUT)
    time.sleep(1.0)
    view, address = (None, None) if args.no_browser_view else start_web_view(py, endpoint, args, out, env)
    if address:
        print(f"\n  live view: open {address}\n", flush=True)
        time.sleep(2.0)  # a moment to open it before the vehicle starts
    session = open_session(client_config([endpoint]))
    board = Scoreboard()
    subs = [session.declare_subscriber(getattr(keys, n), (lambda n: lambda s: board.on(n, s.payload.to_bytes()))(n))
            for n in ("state", "map", "diagnostics", "truth")]
    sim = subprocess.Popen(py + ["sim", "--connect", endpoint, "--scenario", args.scenario, "--seed", str(args.seed),
                                 "--speed", str(args.speed), "--linger", "5"],
                           env=env, stdout=open(out / "sim.log", "w"), stderr=subprocess.STDOUT)
    start = time.monotonic()
    use_rich = not args.no_view and sys.stdout.isatty()
    live = None
    if use_rich:
        try:
            from rich.live import Live
            from rich.text import Text

            live = Live(Text(""), refresh_per_second=4)
            live.start()
        except ImportError:
            live = None
    truth_map = None
    try:
        last_print = 0.0
        while sim.poll() is None:
            time.sleep(0.25)
            elapsed = time.monotonic() - start
            if args.duration and elapsed > args.duration:
                break
            if live is not None:
                from rich.text import Text

                live.update(Text(_view(board, elapsed, address)))
            elif not args.no_view and elapsed - last_print >= 5.0:
                print(_view(board, elapsed, address), flush=True)
                last_print = elapsed
            if truth_map is None and elapsed > 2.0:
                truth_map = _get(session, keys.truth_map)
        if truth_map is None:
            truth_map = _get(session, keys.truth_map)
    finally:
        if live is not None:
            live.stop()
        if sim.poll() is None:
            sim.terminate()
        sim.wait(timeout=10)
        time.sleep(0.5)
        service.terminate()  # SIGTERM: the service publishes its last state and map
        service.wait(timeout=10)
        time.sleep(0.3)
        if view is not None:
            view.terminate()  # SIGTERM: it closes out/view.rrd
            view.wait(timeout=10)
        for s in subs:
            s.undeclare()
        session.close()
    print(_view(board, time.monotonic() - start))
    files = plot_demo(board, truth_map, out)
    summary = summarize(board)
    print("final:", summary)
    if view is not None:
        files.append(out / "view.rrd")
    print("wrote", ", ".join(str(f) for f in files))
    if view is not None:
        print(f"the live view was {address}; to watch the run again: bslam view --open {out / 'view.rrd'}")
    return 0 if board.state else 1


def _get(session, key):
    for reply in session.get(key, timeout=2.0):
        if reply.ok is not None:
            return protocol.unpack(reply.ok.payload.to_bytes())
    return None


def summarize(board: Scoreboard) -> dict:
    if not board.track or not board.truth:
        return {}
    tt = np.array([t for t, _ in board.truth])
    xt = np.array([x for _, x in board.truth])
    errs = []
    for t, xv, _ in board.track:
        i = int(np.searchsorted(tt, t))
        if 0 < i < len(tt) and abs(tt[i] - t) < 0.2:
            errs.append(math.hypot(xv[3] - xt[i, 3], xv[4] - xt[i, 4]))
    if not errs:
        return {}
    return {"position_rmse_m": round(float(np.sqrt(np.mean(np.square(errs)))), 2),
            "final_error_m": round(errs[-1], 2),
            "landmarks": len(board.map["landmarks"]) if board.map else 0}


def plot_demo(board: Scoreboard, truth_map, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: list = []
    if not board.track:
        return files
    est = np.array([xv for _, xv, _ in board.track])
    fig, ax = plt.subplots(figsize=(7, 7))
    if board.truth:
        xt = np.array([x for _, x in board.truth])
        ax.plot(xt[:, 3], xt[:, 4], "k-", lw=0.8, label="truth")
    ax.plot(est[:, 3], est[:, 4], "b-", lw=0.8, label="estimate")
    if truth_map:
        lm = np.array([[x, y] for _, x, y in truth_map["landmarks"]])
        ax.plot(lm[:, 0], lm[:, 1], "k+", label="true landmarks")
    if board.map:
        a = np.linspace(0, 2 * math.pi, 40)
        for _, x, y, sxx, sxy, syy in board.map["landmarks"]:
            w, V = np.linalg.eigh(np.array([[sxx, sxy], [sxy, syy]]))
            pts = (V @ (3 * np.sqrt(np.maximum(w, 0))[:, None] * np.vstack([np.cos(a), np.sin(a)]))).T
            ax.plot(x + pts[:, 0], y + pts[:, 1], "r-", lw=0.5)
            ax.plot(x, y, "r.", ms=3)
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    ax.set_title("trajectory and map (3-sigma ellipses)")
    fig.tight_layout()
    files.append(out / "map.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    if board.truth:
        tt = np.array([t for t, _ in board.truth])
        xt = np.array([x for _, x in board.truth])
        t_est = np.array([t for t, _, _ in board.track])
        P = np.array([P for _, _, P in board.track])
        ok = (t_est >= tt[0]) & (t_est <= tt[-1])
        truth_i = np.array([np.interp(t_est[ok], tt, xt[:, k]) for k in range(5)]).T
        e = est[ok] - truth_i
        e[:, 0] = np.remainder(e[:, 0] + math.pi, 2 * math.pi) - math.pi
        fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        for ax, k, label, scale in zip(axes, (3, 4, 0), ("x error (m)", "y error (m)", "heading error (deg)"), (1, 1, 180 / math.pi)):
            ax.plot(t_est[ok], scale * e[:, k], "b-", lw=0.7)
            s = scale * 3 * np.sqrt(P[ok, k, k])
            ax.plot(t_est[ok], s, "r--", lw=0.7)
            ax.plot(t_est[ok], -s, "r--", lw=0.7)
            ax.set_ylabel(label)
        axes[-1].set_xlabel("t (s)")
        axes[0].set_title("errors against truth with +-3 sigma")
        fig.tight_layout()
        files.append(out / "errors.png")
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
    return files
