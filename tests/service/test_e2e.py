"""End to end over real zenoh sessions on loopback: simulator -> service -> subscribers."""
import asyncio
import dataclasses
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from service import config, protocol
from service.loop import Service
from service.session import client_config, open_session
from service.tools import replay
from sim.publishers import SimPublisher
from sim.scenario import load_scenario
from sim.simulate import simulate

SPEED = 5.0  # faster starves the service on a slow or busy 2-core machine (frames dropped as late)


def service_config(endpoint, **extra):
    # The health limit on fusion lag is in data time, meant for real time: at SPEED times real
    # time the same wall-clock allowance is SPEED times as long (the test checks the estimate,
    # not how fast this machine is).
    over = {"zenoh": {"listen": endpoint}, "loop": {"latency": "1.0"},
            "health": {"fusion_lag_max": str(0.5 * SPEED)}}
    for section, kv in extra.items():
        over.setdefault(section, {}).update(kv)
    return config.load(env={}, overrides=over)


class Collector:
    def __init__(self, session, keys):
        self.msgs = {n: [] for n in ("state", "map", "diagnostics", "status", "truth")}
        self.subs = [
            session.declare_subscriber(getattr(keys, n), (lambda n: lambda s: self.msgs[n].append(protocol.unpack(s.payload.to_bytes())))(n))
            for n in self.msgs
        ]


def position_errors(states, truths):
    """Estimate minus truth (interpolated from its 10 Hz samples) at each state's time."""
    tt = np.array([m["t"] for m in truths])
    tx, ty = np.array([m["x"] for m in truths]), np.array([m["y"] for m in truths])
    ts = np.array([s["t"] for s in states if s["t"] is not None and tt[0] <= s["t"] <= tt[-1]])
    xs = np.array([[s["x"], s["y"]] for s in states if s["t"] is not None and tt[0] <= s["t"] <= tt[-1]])
    return np.hypot(xs[:, 0] - np.interp(ts, tt, tx), xs[:, 1] - np.interp(ts, tt, ty))


async def get(session, key):
    def query():
        return [protocol.unpack(r.ok.payload.to_bytes()) for r in session.get(key, timeout=2.0) if r.ok is not None]

    return await asyncio.to_thread(query)


async def alive(session, key):
    return await asyncio.to_thread(lambda: [r for r in session.liveliness().get(key, timeout=1.0) if r.ok is not None])


async def run_scenario(endpoint, tmp_path, duration=30.0, record=None):
    cfg = service_config(endpoint)
    svc = Service(cfg, record_path=record)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    client = open_session(client_config([endpoint]))
    col = Collector(client, cfg.keys)
    sim_session = open_session(client_config([endpoint]))
    run = simulate(dataclasses.replace(load_scenario("densemap"), duration_max=duration), 5)
    pub = SimPublisher(sim_session, cfg.keys, run, speed=SPEED)
    await asyncio.sleep(0.3)
    return svc, stop, task, client, col, sim_session, pub, run


@pytest.mark.asyncio
async def test_sim_service_subscriber_end_to_end(endpoint, tmp_path):
    svc, stop, task, client, col, sim_session, pub, run = await run_scenario(endpoint, tmp_path)
    keys = svc.cfg.keys
    try:
        pub_task = asyncio.create_task(pub.run_realtime(linger=5.0))  # lingers answering truth queries
        while not pub.finished:
            await asyncio.sleep(0.1)
        await asyncio.sleep(1.2)  # over health.imu_timeout since the last IMU sample
        # Queryables answer with the latest; the liveliness token is there while it runs.
        (state,) = await get(client, keys.state)
        (map_msg,) = await get(client, keys.map)
        # The inputs stopped over a second ago: the latest state says so rather than claim tracking.
        assert state["status"] == "stale" and "imu_stale" in state["flags"] and state["age"] > 0.4
        assert state["v"] == protocol.VERSION
        assert len(await alive(client, keys.alive)) == 1
        truth_map = {i: np.array([x, y]) for i, x, y in (await get(client, keys.truth_map))[0]["landmarks"]}
        pub_task.cancel()
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
    await asyncio.sleep(0.3)
    try:
        errs = position_errors(col.msgs["state"], col.msgs["truth"])
        diag = col.msgs["diagnostics"][-1]
        assert errs.size > 20
        live = [m["status"] for m in col.msgs["state"] if m["t"] is not None and m["t"] > 5.0]
        while live and live[-1] == "stale":  # the end, after the inputs stopped: checked above
            live.pop()
        assert live.count("tracking") > 0.8 * len(live), (set(live), [(m["t"], m["flags"]) for m in col.msgs["state"] if m["status"] == "degraded"][:3])
        assert np.sqrt(np.mean(errs**2)) < 3.0 and errs[-1] < 4.0, (errs.max(), errs[-1], diag["rejected"])
        lm_err = [np.hypot(x - truth_map[i][0], y - truth_map[i][1]) for i, x, y, *_ in map_msg["landmarks"]]
        assert len(lm_err) >= 15 and np.median(lm_err) < 3.0
        # At 10x real time in one process a slow tick can delay a frame past the latency: a few.
        assert diag["accepted"]["imu"] == len(run.imu) and diag["accepted"]["frame"] >= 0.9 * len(run.frames)
        assert diag["loop"]["ticks"] > 0 and "deadline_misses" in diag["loop"]
        records = [r for m in col.msgs["status"] for r in m["records"]]
        assert any(r[6] for r in records)  # per-measurement status records, some fused
        # Clean shutdown: a last state after stop, and the liveliness token is gone.
        assert col.msgs["state"][-1]["seq"] == svc.engine.state_seq
        assert await alive(client, keys.alive) == []
    finally:
        pub.close()
        sim_session.close()
        client.close()


@pytest.mark.asyncio
async def test_recorded_inputs_replay_bit_identically(endpoint, tmp_path):
    rec = tmp_path / "run.mcap"
    svc, stop, task, client, col, sim_session, pub, run = await run_scenario(endpoint, tmp_path, duration=15.0, record=str(rec))
    try:
        await pub.run_realtime()
        await asyncio.sleep(0.3)
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
        pub.close()
        sim_session.close()
        client.close()
    outs = []
    for k in range(2):
        out = tmp_path / f"replay{k}.out"
        result = replay(str(rec), svc.cfg, str(out))
        outs.append(out.read_bytes())
    assert result["inputs"] > 100
    assert outs[0] == outs[1] and len(outs[0]) > 1000
    # The replay is the live run: same inputs in the same order, same final map.
    live = svc.engine.map_message()
    assert result["map"]["landmarks"] == live["landmarks"]


def test_service_process_stops_cleanly_on_sigterm(endpoint, tmp_path):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "service", "run", "--listen", endpoint], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = open_session(client_config([endpoint]))
    try:
        keys = protocol.Keys()
        states = []
        sub = client.declare_subscriber(keys.state, lambda s: states.append(protocol.unpack(s.payload.to_bytes())))
        deadline = time.monotonic() + 15
        while not states and time.monotonic() < deadline:
            time.sleep(0.1)
        assert states and states[-1]["status"] == "waiting_for_imu"
        assert [r for r in client.liveliness().get(keys.alive, timeout=1.0) if r.ok is not None]
        n = len(states)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0, out
        assert "stopped" in out
        time.sleep(0.3)
        assert len(states) > n  # the last state went out on the way down
        assert not [r for r in client.liveliness().get(keys.alive, timeout=1.0) if r.ok is not None]
        sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
        client.close()


@pytest.mark.parametrize(
    "args, key",
    [
        (["--set", "loop.rate_hz=0"], "loop.rate_hz"),
        (["--set", "filter.gyro_density=-1"], "filter"),
        (["--set", "nosuch.key=1"], "nosuch"),
        (["--initializer", "magic"], "initializer.name"),
        (["--vehicle", "a*b"], "zenoh.vehicle"),
    ],
)
def test_bad_configuration_fails_at_start_naming_the_key(args, key):
    proc = subprocess.run([sys.executable, "-m", "service", "run", *args], capture_output=True, text=True, timeout=30)
    assert proc.returncode != 0
    assert key in proc.stderr and "configuration error" in proc.stderr


def test_printed_defaults_are_a_valid_configuration(tmp_path):
    out = subprocess.run([sys.executable, "-m", "service", "config", "--print-defaults"], capture_output=True, text=True, check=True).stdout
    path = tmp_path / "defaults.toml"
    path.write_text(out)
    assert config.load(str(path), env={}).raw == config.defaults()
    assert "[rad/s/sqrt(Hz)]" in out and "[s]" in out  # units are printed


@pytest.mark.asyncio
async def test_garbage_on_the_wire_is_counted_and_the_service_lives_on(endpoint):
    cfg = service_config(endpoint)
    svc = Service(cfg)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    client = open_session(client_config([endpoint]))
    keys = cfg.keys
    try:
        good = [protocol.ImuSample(0.01 * (k + 1), 0.0, 0.2, 0.0) for k in range(20)]
        client.put(keys.imu, protocol.encode_imu(good))
        garbage = [b"", b"\xc1", b"\x93\x01\x02", protocol.pack({"t": float("nan"), "wz": 0, "fx": 0, "fy": 0}),
                   protocol.pack({"batch": [[0.5, 1, 2]]}), b"\xff" * 300_000]
        for g in garbage:
            client.put(keys.imu, g)
            client.put(keys.bearings, g)
        client.put(keys.bearings, protocol.pack({"t": 0.1, "pan": 0.0, "obs": [[1, "x"]]}))
        await asyncio.sleep(1.2)  # over health.imu_timeout (0.5 s) since the last IMU, with margin
        (state,) = await get(client, keys.state)
        # No IMU for over 0.5 s: stale, at the last good time (never "tracking", never frozen silently).
        assert state["status"] == "stale" and state["t"] == pytest.approx(0.2)
        rejected = svc.engine.rejected
        # The oversized payload is dropped on arrival by the inbox, without being held; counted.
        dropped = svc.inbox.counters
        assert dropped["dropped_too_large_imu"] == 1 and dropped["dropped_too_large_bearings"] == 1
        assert sum(v for k, v in rejected.items() if k.startswith("imu:")) == len(garbage) - 1
        assert sum(v for k, v in rejected.items() if k.startswith("bearings:")) == len(garbage)
        assert not task.done()
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
        client.close()


@pytest.mark.asyncio
async def test_imu_from_the_in_process_simulator(endpoint):
    cfg = service_config(endpoint, imu={"source": "sim"}, sim={"scenario": "webmap", "speed": "10", "seed": "4"})
    svc = Service(cfg)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    await asyncio.sleep(2.0)
    stop.set()
    await asyncio.wait_for(task, 10)
    eng = svc.engine
    assert eng.fusion.accepted["imu"] > 500 and not eng.rejected
    # Dead reckoning on the simulated IMU follows the simulated truth over these few seconds.
    truth = svc.imu.run.truth_at(eng.filt.t)
    assert np.hypot(*(eng.filt.vehicle[3:] - truth[3:])) < 1.0
