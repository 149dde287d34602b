"""Adding a sensor touches only the registry and the sensor's own module (compass.py): the
engine, the fusion buffer, the sequencer, the service's inputs, the status records, recording
and replay take it as they take the built-in kinds."""
import asyncio
import dataclasses
import math

import numpy as np
import pytest

from service import protocol, recording
from service.config import load
from service.engine import Engine
from service.estimator import vehicle
from service.loop import Service
from service.sensors import SENSORS, Registry, Sensor
from service.session import client_config, open_session
from sim.scenario import load_scenario
from sim.simulate import simulate
from tests.estimator.numdiff import jacobian

from .compass import CompassSample, CompassUpdate, predict

FIELDS = ("heading", "sigma")


def with_compass() -> Registry:
    """The one registration."""
    reg = SENSORS.copy()
    reg.register(Sensor(
        "compass", CompassSample,
        decode=lambda p: protocol.decode_fields(p, "compass", CompassSample, ("heading",), ("sigma",)),
        encode=lambda samples: protocol.encode_fields(samples, FIELDS),
        update=lambda cfg: CompassUpdate()))
    return reg


@pytest.fixture(scope="module")
def run():
    return simulate(dataclasses.replace(load_scenario("webmap"), duration_max=20.0), 4)


def records(run, compass_every=20, sigma=0.02):
    """The run's IMU and frames as wire records, with a compass reading every few IMU samples."""
    out = []
    frames = list(run.frames)
    for i, s in enumerate(run.imu):
        while frames and frames[0].t <= s.t:
            out.append(("bearings", protocol.encode_bearings(frames.pop(0))))
        out.append(("imu", protocol.encode_imu([s])))
        if i % compass_every == 0:
            psi = float(run.truth_at(s.t)[vehicle.PSI])
            z = math.remainder(psi + 0.0, 2 * math.pi)
            out.append(("compass", protocol.pack({"t": s.t, "heading": z, "sigma": sigma})))
    return out


def replay(reg, recs, cfg=None):
    eng = Engine(cfg or load(env={}), sensors=reg)
    results = []
    for kind, payload in recs:
        eng.ingest(kind, payload)
        results += eng.take_results()
    eng.finish()
    return eng, results + eng.take_results()


def test_the_jacobian_matches_numerical_differentiation():
    xv = np.array([0.3, 1.0, -0.5, 4.0, 2.0])
    _, Z_x = predict(xv)
    np.testing.assert_allclose(Z_x, jacobian(lambda x: np.array([predict(x)[0]]), xv)[0], atol=1e-8)


def test_a_registered_kind_is_fused_with_status_records_and_bounds_the_heading(run):
    recs = records(run)
    eng, results = replay(with_compass(), recs)
    compass = [st for r in results for st in r.statuses if st.kind == "compass"]
    assert eng.fusion.accepted["compass"] == sum(k == "compass" for k, _ in recs)
    assert len(compass) == eng.fusion.accepted["compass"] and sum(st.fused for st in compass) > 0.9 * len(compass)
    # Without the compass the global heading is unobservable and its sigma only grows.
    plain, _ = replay(SENSORS, [r for r in recs if r[0] != "compass"])
    assert plain.rejected == eng.rejected  # the first frame, before any IMU sample: nothing else
    sd = lambda e: math.sqrt(e.filt.state.P[vehicle.PSI, vehicle.PSI])  # noqa: E731
    assert sd(eng) < 0.5 * sd(plain), (sd(eng), sd(plain))


def test_without_its_registration_the_kind_is_rejected_by_name(run):
    eng, _ = replay(SENSORS, records(run)[:400])
    assert eng.rejected["compass:unknown_kind"] > 0


def test_its_bad_payloads_are_rejected_and_counted(run):
    recs = records(run)[:300]
    bad = [("compass", protocol.pack({"t": 0.5})),  # missing heading
           ("compass", protocol.pack({"t": 0.5, "heading": float("nan")})),
           ("compass", protocol.pack({"t": 0.5, "heading": 7.0})),  # beyond its physical range
           ("compass", protocol.pack({"t": 0.5, "heading": 0.1, "sigma": -1.0}))]
    eng, _ = replay(with_compass(), recs + bad)
    assert eng.rejected["compass:missing_field"] == 1
    assert eng.rejected["compass:non_finite"] == 1
    assert eng.rejected["compass:out_of_range"] == 1
    assert eng.rejected["compass:bad_value"] == 1


@pytest.mark.asyncio
async def test_the_service_subscribes_records_and_replays_it(run, endpoint, tmp_path):
    reg = with_compass()
    cfg = load(env={}, overrides={"zenoh": {"listen": [endpoint]}, "loop": {"latency": 0.0}})
    rec = tmp_path / "run.rec"
    svc = Service(cfg, record_path=str(rec), sensors=reg)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    got = []
    client = open_session(client_config([endpoint]))
    sub = client.declare_subscriber(cfg.keys.status, lambda s: got.append(protocol.unpack(s.payload.to_bytes())))
    pubs = {k: client.declare_publisher(cfg.keys.input(k)) for k in ("imu", "bearings", "compass")}
    try:
        await asyncio.sleep(0.5)
        for kind, payload in records(run)[:600]:
            pubs[kind].put(payload)
            await asyncio.sleep(0.0005)
        for _ in range(100):
            await asyncio.sleep(0.1)
            if svc.engine.fusion.accepted["compass"] >= 20:
                break
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
        sub.undeclare()
        client.close()
    assert svc.engine.fusion.accepted["compass"] >= 20
    assert any(r[1] == "compass" and r[6] for m in got for r in m["records"])
    header, recorded = recording.read(rec)
    recorded = list(recorded)
    assert sum(k == "compass" for k, _ in recorded) == svc.engine.received["compass"]
    # A replay of the recording computes the same state.
    again, _ = replay(reg, recorded, cfg)
    np.testing.assert_array_equal(again.filt.state.x, svc.engine.filt.state.x)
