"""Real processes for the checkpoint tests and the soak (bench/soak_checkpoint.py).

A simulated vehicle publishes on a zenoh session of this process (listening on a free loopback
port, multicast scouting off); ``bslam run`` runs as a child process that connects to it,
checkpoints to a file at a small interval and is killed with SIGKILL at random moments, then
restarted with ``--resume``. The vehicle keeps driving while the service is down (an outage).
"""
from __future__ import annotations

import dataclasses
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from service import checkpoint, protocol
from service.protocol import Keys
from service.session import open_session
from sim.publishers import SimPublisher
from sim.scenario import load_scenario
from sim.simulate import simulate

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Cycle:
    killed_at_wall: float
    last_state_t: float | None  # newest state the killed process published
    checkpoint_t: float | None
    checkpoint_age_s: float  # wall time from the checkpoint's write to the kill
    data_lost_s: float  # data time the killed process had and the checkpoint has not
    landmarks: int
    mid_write: bool = False  # the temporary file was there: killed inside a write
    restored_ok: bool | None = None  # the next process published every checkpointed landmark
    reset_flagged: bool | None = None  # and flagged filter_reset once the first IMU re-anchored it


@dataclass
class Rig:
    workdir: str
    interval: float = 0.05
    speed: float = 5.0
    latency: float = 0.5
    scenario: str = "densemap"
    seed: int = 7
    duration: float = 2000.0
    cycles: list = field(default_factory=list)
    corrupt: list = field(default_factory=list)

    def __post_init__(self):
        self.path = os.path.join(self.workdir, "bslam.ckpt")
        self.keys = Keys("bslamck", f"v{os.getpid()}")
        self.pub_ep = f"tcp/127.0.0.1:{free_port()}"
        self.session = open_session({"mode": "peer", "listen": [self.pub_ep], "connect": [],
                                     "multicast_scouting": False})
        run = simulate(dataclasses.replace(load_scenario(self.scenario), laps=20, duration_max=self.duration), self.seed)
        self.pub = SimPublisher(self.session, self.keys, run, self.speed, truth=False)
        self._lock = threading.Lock()
        self.states: list = []
        self.maps: list = []
        self._subs = [
            self.session.declare_subscriber(self.keys.state, lambda s: self._on(self.states, s)),
            self.session.declare_subscriber(self.keys.map, lambda s: self._on(self.maps, s)),
        ]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drive, daemon=True)
        self._thread.start()
        self.proc: subprocess.Popen | None = None
        self.log_path = os.path.join(self.workdir, "service.log")

    def _on(self, into, sample):
        msg = protocol.unpack(sample.payload.to_bytes())
        with self._lock:
            into.append(msg)

    def _drive(self):
        start = time.monotonic()
        while not self._stop.is_set() and not self.pub.finished:
            self.pub.step((time.monotonic() - start) * self.speed)
            time.sleep(0.005)

    # --- the service process -------------------------------------------------------------------
    def start(self) -> None:
        with self._lock:
            self.states.clear()
            self.maps.clear()
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=ROOT)
        for k in list(env):
            if k.startswith("BSLAM_"):
                del env[k]
        cmd = [sys.executable, "-m", "service", "--log-level", "WARNING", "run",
               "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", self.pub_ep,
               "--prefix", self.keys.prefix, "--vehicle", self.keys.vehicle, "--latency", str(self.latency),
               "--checkpoint", self.path, "--resume", "--set", f"checkpoint.interval={self.interval}"]
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT)

    def wait_for(self, pred, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"service exited ({self.proc.returncode}) waiting for {what}: {self.log_tail()}")
            with self._lock:
                ok = pred()
            if ok:
                return ok
            time.sleep(0.02)
        raise TimeoutError(f"waiting for {what}: {self.log_tail()}")

    def log_tail(self) -> str:
        try:
            with open(self.log_path, "rb") as fh:
                return fh.read()[-3000:].decode(errors="replace")
        except OSError:
            return ""

    def fusing_states(self, n: int = 5) -> bool:
        """The process fuses data: states with a time, advancing (past the first ticks, which
        write the first checkpoint of this process)."""
        ts = [m["t"] for m in self.states if m["t"] is not None]
        return len(ts) >= n and ts[-1] > ts[0]

    def landmarks(self) -> int:
        return len(self.maps[-1]["landmarks"]) if self.maps else 0

    def kill9(self, extra_wait: float, in_write: bool = False) -> Cycle:
        """SIGKILL after ``extra_wait`` s (``in_write``: then as soon as a write has begun, when
        its temporary file appears); then read the checkpoint it left."""
        time.sleep(extra_wait)
        tmp = os.path.join(self.workdir, ".bslam.ckpt.tmp")
        deadline = time.monotonic() + 2.0
        while in_write and not os.path.exists(tmp) and time.monotonic() < deadline:
            time.sleep(0.0005)  # the write lasts a few ms; sleeping lets the publisher thread run
        self.proc.send_signal(signal.SIGKILL)
        killed = time.time()
        self.proc.wait(10)
        mid_write = os.path.exists(os.path.join(self.workdir, ".bslam.ckpt.tmp"))
        self._log.close()
        with self._lock:
            ts = [m["t"] for m in self.states if m["t"] is not None]
        c = self._inspect(killed, max(ts) if ts else None)
        c.mid_write = mid_write
        return c

    def terminate(self) -> tuple[int, Cycle]:
        with self._lock:
            n = len(self.states)
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(20)
        self._log.close()
        time.sleep(0.3)  # the last state, published on the way down
        with self._lock:
            ts = [m["t"] for m in self.states[n:] if m["t"] is not None] or [m["t"] for m in self.states if m["t"] is not None]
        return rc, self._inspect(time.time(), ts[-1] if ts else None)

    def _inspect(self, killed: float, last_t) -> Cycle:
        try:
            ck = checkpoint.read(self.path)
        except checkpoint.CheckpointError as e:
            self.corrupt.append(str(e))
            c = Cycle(killed, last_t, None, float("inf"), float("inf"), 0)
        else:
            lost = 0.0 if last_t is None or ck.t is None else max(0.0, last_t - ck.t)
            c = Cycle(killed, last_t, ck.t, killed - ck.meta["wall"], lost, len(ck.landmark_ids))
            self.last_ids = set(ck.landmark_ids)
        self.cycles.append(c)
        return c

    def restored(self, timeout: float = 30.0) -> bool:
        """After a restart: the first map the new process publishes holds every landmark of the
        checkpoint it resumed from."""
        ids = getattr(self, "last_ids", set())
        self.wait_for(lambda: bool(self.maps), timeout, "the first map after a resume")
        with self._lock:
            first = {row[0] for row in self.maps[0]["landmarks"]}
        ok = ids <= first
        self.wait_for(lambda: any("filter_reset" in m["flags"] for m in self.states), timeout, "filter_reset")
        if self.cycles:
            self.cycles[-1].restored_ok = ok
            self.cycles[-1].reset_flagged = True
        return ok

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self._stop.set()
        self._thread.join(5)
        for s in self._subs:
            s.undeclare()
        self.pub.close()
        self.session.close()


def kill_cycles(rig: Rig, cycles: int, rng: random.Random, warmup_landmarks: int = 10,
                max_wait: float = 0.6, log=None) -> None:
    """Start, fuse, SIGKILL at a random moment (every other time as soon as a write begins),
    check the file, restart with --resume; ``cycles`` times."""
    rig.start()
    rig.wait_for(lambda: rig.landmarks() >= warmup_landmarks, 120, f"{warmup_landmarks} landmarks")
    for i in range(cycles):
        rig.wait_for(rig.fusing_states, 60, "fused states")
        c = rig.kill9(rng.uniform(0.0, max_wait), in_write=i % 2 == 1)  # every other one aimed at a write
        if log:
            log(i, c)
        rig.start()
        rig.restored()
