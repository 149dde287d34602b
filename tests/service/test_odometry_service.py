"""Wheel odometry and ranges on the wire and through a live service on zenoh."""
import asyncio
import dataclasses
import math

import numpy as np
import pytest

from service import protocol
from service.config import load
from service.engine import Engine
from service.loop import Service
from service.samples import BearingFrame, OdometrySample
from service.session import client_config, open_session
from sim.evaluation.runner import run_filter
from sim.publishers import SimPublisher
from sim.scenario import load_scenario
from sim.simulate import simulate


def test_odometry_payloads_are_validated_and_counted():
    eng = Engine(load(env={}, overrides={"filter": {"motion": "odometry"}}))
    good = protocol.encode_odometry([OdometrySample(0.1, 1.0, 0.1)])
    assert protocol.decode_odometry(good) == [OdometrySample(0.1, 1.0, 0.1)]
    bad = {
        "missing_field": {"t": 0.2, "v": 1.0},
        "non_finite": {"t": 0.2, "v": float("nan"), "wz": 0.0},
        "bad_type": {"t": 0.2, "v": True, "wz": 0.0},
        "out_of_range": {"t": 0.2, "v": 1e6, "wz": 0.0},
    }
    eng.ingest("odometry", good)
    for payload in bad.values():
        eng.ingest("odometry", protocol.pack(payload))
    for reason in bad:
        assert eng.rejected[f"odometry:{reason}"] == 1, (reason, eng.rejected)
    assert eng.fusion.accepted["odometry"] == 1


def test_a_range_rides_beside_its_bearing_on_the_wire():
    f = BearingFrame(1.0, 0.2, ((3, 0.1), (7, -0.4)), None, ((7, 12.5),))
    back = protocol.decode_bearings(protocol.encode_bearings(f))
    assert back == f
    for obs, reason in (([[7, -0.4, -1.0]], "bad_value"), ([[7, -0.4, float("inf")]], "non_finite"),
                        ([[7, -0.4, "far"]], "bad_type"), ([[7, -0.4, 1.0, 2.0]], "bad_type")):
        with pytest.raises(protocol.ProtocolError) as e:
            protocol.decode_bearings(protocol.pack({"t": 1.0, "pan": 0.0, "obs": obs}))
        assert e.value.reason == reason


def test_the_imu_of_a_robot_that_runs_on_odometry_is_counted_as_unused():
    eng = Engine(load(env={}, overrides={"filter": {"motion": "odometry"}}))
    eng.ingest("odometry", protocol.encode_odometry([OdometrySample(0.1, 1.0, 0.1)]))
    eng.ingest("imu", protocol.pack({"t": 0.1, "wz": 0.0, "fx": 0.0, "fy": 0.0}))
    assert eng.rejected["imu:imu_unused"] == 1 and not any("internal" in k for k in eng.rejected)
    assert "input_rejected" not in eng.state_message()["flags"]  # counted, but not bad input
    eng.ingest("imu", b"not msgpack")
    assert "input_rejected" in eng.state_message()["flags"]


@pytest.mark.asyncio
async def test_a_wheeled_robot_runs_on_odometry_over_zenoh(endpoint):
    sc = load_scenario("webmap_wheels")
    run = simulate(dataclasses.replace(sc, duration_max=45.0), 4)
    cfg = load(env={}, overrides={
        "zenoh": {"listen": [endpoint]}, "filter": {"motion": "odometry", "sigma_bearing": str(sc.camera.sigma)},
        "odometry": {"speed_density": str(sc.odometry.speed_density), "yaw_rate_density": str(sc.odometry.yaw_rate_density)}})
    svc = Service(cfg)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    states = []
    client = open_session(client_config([endpoint]))
    sub = client.declare_subscriber(cfg.keys.state, lambda s: states.append(protocol.unpack(s.payload.to_bytes())))
    sim_session = open_session(client_config([endpoint]))
    pub = SimPublisher(sim_session, cfg.keys, run, speed=4.0, imu=False)
    try:
        await asyncio.sleep(0.3)
        await pub.run_realtime()
        await asyncio.sleep(0.5)
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
        pub.close()
        sub.undeclare()
        client.close()
        sim_session.close()
    eng = svc.engine
    assert eng.fusion.accepted["odometry"] == len(run.odometry)
    assert eng.fusion.accepted["frame"] >= 0.8 * len(run.frames)
    live = [m["status"] for m in states if m["t"] is not None and m["t"] > 10.0]
    assert live and live.count("tracking") > 0.5 * len(live), set(live)
    # As good as the same filter offline on the same run, within what late frames may cost.
    offline = run_filter(run, "constrained").x[-1]
    truth = run.truth_at(eng.filt.t)
    err = math.hypot(*(eng.filt.state.x[3:5] - truth[3:5]))
    err_offline = math.hypot(*(offline[3:5] - run.frame_truth[-1][3:5]))
    assert err < err_offline + 1.0 and len(eng.filt.landmarks) >= 5, (err, err_offline)
    assert np.all(np.isfinite(eng.filt.state.x))


@pytest.mark.parametrize("bad", [1e300, 1e6, 1e-300])
def test_an_absurd_range_is_rejected_and_places_no_landmark(bad):
    """A range no sensor gives (it once placed a landmark 1e12 m away, published as tracking)."""
    run = simulate(dataclasses.replace(load_scenario("webmap_range"), duration_max=20.0), 1)
    eng = Engine(load(env={}))
    frames, hostile = list(run.frames), 0
    for s in run.imu:
        while frames and frames[0].t <= s.t:
            f = frames.pop(0)
            if 2 <= len(run.frames) - len(frames) <= 5 and f.ranges:  # the first frames: new landmarks
                f = dataclasses.replace(f, ranges=tuple((i, bad) for i, _ in f.ranges))
                hostile += 1
            eng.ingest("bearings", protocol.encode_bearings(f))
        eng.ingest("imu", protocol.encode_imu([s]))
    eng.finish()
    assert hostile and eng.rejected["bearings:out_of_range"] == hostile
    far = max(math.hypot(*m) for m, _ in eng.filt.landmark_estimates().values())
    world = max(math.hypot(*p) for p in run.landmarks.values())
    assert far < world + 10.0 and np.all(np.isfinite(eng.filt.state.x))
    assert eng.filt.counters.get("frames_rolled_back", 0) == 0
