"""Fusion off the loop thread, in a live service on zenoh: a fusion job that does not end (injected)
holds back neither the state publications nor the IMU in them; the state says the fusion is
behind, and once the job ends the estimator catches up and says so. No timing is asserted: the
counts below hold on any machine (`make bench` measures the timings)."""
from __future__ import annotations

import asyncio
import threading
import time

import pytest

from service import config, protocol
from service.health import Flag
from service.loop import Service
from service.session import client_config, open_session


async def _until(pred, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        await asyncio.sleep(0.02)
    return pred()


@pytest.mark.asyncio
async def test_a_fusion_job_that_does_not_end_holds_back_neither_states_nor_imu(endpoint):
    cfg = config.load(env={}, overrides={"zenoh": {"listen": endpoint}})
    svc = Service(cfg)
    assert svc.worker is not None  # the default
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    keys = cfg.keys
    client = open_session(client_config([endpoint]))
    states: list[dict] = []
    sub = client.declare_subscriber(keys.state, lambda s: states.append(protocol.unpack(s.payload.to_bytes())))
    t_imu = [0.0]

    async def publish(seconds: float):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t_imu[0] += 0.01
            client.put(keys.imu, protocol.encode_imu([protocol.ImuSample(t_imu[0], 0.0, 0.0, 0.0)]))
            await asyncio.sleep(0.01)

    release = threading.Event()
    try:
        await publish(1.0)
        assert await _until(lambda: states and states[-1]["t"] is not None and states[-1]["t"] > 0.5)
        flags_before = states[-1]["flags"]
        assert "fusion_behind" not in flags_before

        started = threading.Event()
        svc.worker.submit(lambda: (started.set(), release.wait(30)))  # a job that does not end
        assert await _until(started.is_set)
        n0, t0 = len(states), states[-1]["t"]
        await publish(1.5)
        # States keep coming, and they carry the IMU taken beside the stuck job, up to its last sample.
        assert await _until(lambda: states[-1]["t"] == pytest.approx(t_imu[0], abs=1e-9)), \
            f"the newest state is at {states[-1]['t']}, the newest IMU sample at {t_imu[0]}"
        held = states[n0:]
        assert len(held) >= 20, f"{len(held)} states while the fusion job ran"
        assert held[-1]["t"] > t0 + 1.0
        # The estimate is dead reckoning from an old fused one: said so, never `tracking`.
        assert "fusion_behind" in held[-1]["flags"] and held[-1]["status"] != "tracking"
        assert svc.worker.pending > 100  # the work waits, none lost

        release.set()
        assert await _until(lambda: svc.worker.pending == 0)
        n1 = len(states)
        await publish(0.5)
        assert await _until(lambda: len(states) > n1 + 5)
        assert "fusion_behind" not in states[-1]["flags"]
        assert svc.engine.health_word() & Flag.FUSION_BEHIND == 0
        assert svc.worker.errors == 0
        assert svc.engine.fusion.accepted["imu"] == svc.engine.received["imu"]  # every sample fused
    finally:
        release.set()
        sub.undeclare()
        client.close()
        stop.set()
        await asyncio.wait_for(task, 20)
