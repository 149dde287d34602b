"""MAVLink end to end on loopback: simulated autopilot -> (MAVProxy) -> service, camera on zenoh."""
import asyncio
import dataclasses
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.base import Inbox
from drivers.mavlink_imu import MavlinkImuDriver
from service import config, protocol
from service.loop import Service
from service.session import client_config, open_session
from sim.mavlink_vehicle import MavlinkVehicle, run_with_camera
from sim.publishers import SimPublisher
from sim.scenario import load_scenario
from sim.simulate import simulate
from tests.drivers.test_mavlink import udp_free_port
from tests.service.conftest import free_port
from tests.service.test_e2e import position_errors

DURATION = 14.0  # simulated seconds, in real time as SITL runs


async def session_through(vehicle_listen, driver_url, tmp_path, before=None, gimbal=False):
    """Run a SITL-like session into a service whose IMU comes over MAVLink; returns what a
    subscriber saw. ``gimbal``: the camera publisher sends no pan; the autopilot's gimbal does."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mav = {"url": driver_url, "odometry_rate_hz": "10", "gimbal_pan": "true" if gimbal else "false"}
    cfg = config.load(env={}, overrides={"zenoh": {"listen": endpoint}, "imu": {"source": "mavlink"}, "mavlink": mav})
    run = simulate(dataclasses.replace(load_scenario("densemap"), duration_max=DURATION), 2)
    vehicle = MavlinkVehicle(run, listen=vehicle_listen)
    proc = before() if before else None
    svc = Service(cfg)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    client = open_session(client_config([endpoint]))
    states, truths = [], []
    keys = cfg.keys
    subs = [client.declare_subscriber(keys.state, lambda s: states.append(protocol.unpack(s.payload.to_bytes()))),
            client.declare_subscriber(keys.truth, lambda s: truths.append(protocol.unpack(s.payload.to_bytes())))]
    pub = SimPublisher(client, keys, run, imu=False, pan=not gimbal)
    try:
        await run_with_camera(vehicle, pub)
        await asyncio.sleep(0.5)
        with svc.paused() as eng:
            diag = eng.diagnostics(svc.loop_stats(), svc.input_stats())
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
        for s in subs:
            s.undeclare()
        pub.close()
        vehicle.close()
        client.close()
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=10)
    return states, truths, diag, svc


def check_tracking(states, truths, diag):
    errs = position_errors(states, truths)
    link = diag["inputs"]["imu:mavlink"]
    assert link["message"] == "HIGHRES_IMU" and link["heartbeat_age_s"] < 2.0 and link["max_gap_s"] < 0.05
    assert errs.size > 100 and np.sqrt(np.mean(errs**2)) < 2.0, (errs.max(), diag["rejected"])
    assert diag["landmarks"] >= 10
    assert link.get("odometry_sent", 0) > 50  # the estimate went back to the autopilot


@pytest.mark.asyncio
async def test_straight_from_the_vehicle(tmp_path):
    port = free_port()
    states, truths, diag, _ = await session_through(f"tcpin:127.0.0.1:{port}", f"tcp:127.0.0.1:{port}", tmp_path)
    check_tracking(states, truths, diag)


@pytest.mark.asyncio
async def test_pan_from_the_autopilots_gimbal(tmp_path):
    port = free_port()
    states, truths, diag, _ = await session_through(f"tcpin:127.0.0.1:{port}", f"tcp:127.0.0.1:{port}", tmp_path, gimbal=True)
    check_tracking(states, truths, diag)
    assert diag["inputs"]["imu:mavlink"]["gimbal_reports"] > 50
    assert diag["accepted"]["frame"] > 0.9 * DURATION * 5


@pytest.mark.asyncio
async def test_through_mavproxy_and_replayed_from_its_tlog(tmp_path):
    # The venv's own script first: the suite runs as .venv/bin/python with no venv on PATH.
    beside = Path(sys.executable).parent / "mavproxy.py"
    mavproxy = str(beside) if beside.exists() else shutil.which("mavproxy.py")
    assert mavproxy, "MAVProxy is a test dependency (pip install MAVProxy)"
    v_port, out_port = free_port(), udp_free_port()
    state_dir = tmp_path / "mavproxy"
    state_dir.mkdir()

    def start_mavproxy():
        # As ArduPilot SITL users start it: master to the vehicle, out to our program.
        return subprocess.Popen(
            [mavproxy, f"--master=tcp:127.0.0.1:{v_port}", f"--out=udp:127.0.0.1:{out_port}",
             "--daemon", "--non-interactive", f"--state-basedir={state_dir}", "--logfile=flight.tlog"],
            stdout=open(tmp_path / "mavproxy.log", "w"), stderr=subprocess.STDOUT, cwd=tmp_path)

    states, truths, diag, svc = await session_through(
        f"tcpin:127.0.0.1:{v_port}", f"udpin:127.0.0.1:{out_port}", tmp_path, before=start_mavproxy)
    check_tracking(states, truths, diag)
    live = diag["inputs"]["imu:mavlink"]["samples"]
    # The tlog MAVProxy wrote, replayed through the same driver: the same IMU stream comes out.
    tlogs = list(state_dir.rglob("*.tlog"))
    assert tlogs, f"no tlog in {state_dir}: {(tmp_path / 'mavproxy.log').read_text()[-2000:]}"
    inbox = Inbox()
    d = MavlinkImuDriver(inbox, str(tlogs[0]))
    d._thread.join(timeout=30)
    assert d.finished, "the replay did not reach the end of the log"
    replayed = [s for _, p in inbox.drain() for s in protocol.decode_imu(p)]
    assert abs(len(replayed) - live) <= 0.05 * live, (len(replayed), live)
    t = np.array([s.t for s in replayed])
    assert np.all(np.diff(t) > 0) and np.median(np.diff(t)) == pytest.approx(0.01, abs=1e-3)
    # Mapped onto the same host clock as the live run (from the log's arrival stamps).
    assert abs(t[-1] - states[-1]["t"]) < 1.0
