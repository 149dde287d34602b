"""The real service (service.loop.Service, in-process) started with a shipped ACL config through
zenoh.config_file: a viewer's injected IMU samples never reach the estimator while the vehicle's
do, and the viewer still reads the outputs."""
import asyncio

import pytest

from service import config, protocol, recording
from service.loop import Service
from service.samples import ImuSample

from .zsec import Inbox, close_all, free_port, open_plain, passwords, render, tls_identity, usrpwd_identity

HONEST_AFTER_ROUTE = 50


def identity(variant, pki, who):
    if variant == "mtls":
        return tls_identity(pki, who)
    user = f"bslam-{who}"
    return usrpwd_identity(user, passwords(pki)[user])


@pytest.mark.asyncio
@pytest.mark.parametrize("variant", ["usrpwd", "mtls"])
async def test_service_with_acl_ignores_a_viewers_injected_imu(variant, pki, tmp_path):
    scheme = "tls" if variant == "mtls" else "tcp"
    endpoint = f"{scheme}/127.0.0.1:{free_port()}"
    zconf = render(f"service-acl-{variant}.json5", pki, tmp_path)
    cfg = config.load(env={}, overrides={"zenoh": {"listen": endpoint, "config_file": str(zconf)},
                                         "loop": {"latency": "1.0"}})
    keys = cfg.keys
    rec = tmp_path / "run.mcap"
    svc = Service(cfg, record_path=str(rec))
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    sessions = []
    try:
        await asyncio.wait_for(svc.started.wait(), 10)
        vehicle = open_plain("client", connect=[endpoint], **identity(variant, pki, "vehicle"))
        viewer = open_plain("client", connect=[endpoint], **identity(variant, pki, "viewer"))
        sessions += [vehicle, viewer]
        state, diagnostics = Inbox(viewer, keys.state), Inbox(viewer, keys.diagnostics)

        t, after_route = 0.0, 0
        for _ in range(1000):  # ~10 s at most
            t += 0.01
            vehicle.put(keys.imu, protocol.encode_imu([ImuSample(t, 0.0, 0.0, 0.0)]))
            # Interleaved and plausible-looking, but a spin and a shove: what an attacker sends.
            viewer.put(keys.imu, protocol.encode_imu([ImuSample(t + 0.005, 3.0, 20.0, -20.0)]))
            await asyncio.sleep(0.01)
            if svc.imu.received:
                after_route += 1
                if after_route >= HONEST_AFTER_ROUTE:
                    break
        assert after_route >= HONEST_AFTER_ROUTE, "the vehicle's samples never reached the service"
        await asyncio.sleep(1.2)  # a diagnostics period

        replies = await asyncio.to_thread(
            lambda: [protocol.unpack(r.ok.payload.to_bytes()) for r in viewer.get(keys.state, timeout=2.0) if r.ok is not None])
        assert len(replies) == 1 and replies[0]["v"] == protocol.VERSION
        assert state.payloads() and diagnostics.payloads()  # the viewer reads the outputs
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
        close_all(*sessions)

    _meta, records = recording.read(rec)
    imu = [s for kind, payload in records if kind == "imu" for s in protocol.decode_imu(payload)]
    assert len(imu) == svc.imu.received >= HONEST_AFTER_ROUTE
    assert all(s.wz == 0.0 and s.fx == 0.0 and s.fy == 0.0 for s in imu), "a viewer's sample reached the estimator"
    diag = protocol.unpack(diagnostics.payloads()[-1])
    assert diag["accepted"].get("imu", 0) >= HONEST_AFTER_ROUTE - 1
    assert not any(k.startswith("imu") for k in diag["rejected"]), diag["rejected"]
