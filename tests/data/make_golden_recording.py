"""Make tests/data/golden-run.mcap: a live service recording a short simulated run (the densemap
scenario, 10 s of data at 5x real time, seed 3) over real zenoh on loopback, with a few hostile
inputs on the wire so that rejections are counted too. Run it only to replace the recording (the
golden replay output then changes too: regenerate it, docs/recording.md):

    .venv/bin/python tests/data/make_golden_recording.py tests/data/golden-run.mcap
"""
from __future__ import annotations

import asyncio
import dataclasses
import socket
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from service import config, protocol  # noqa: E402
from service.loop import Service  # noqa: E402
from service.session import client_config, open_session  # noqa: E402
from sim.publishers import SimPublisher  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.simulate import simulate  # noqa: E402

DURATION, SPEED, SEED = 10.0, 5.0, 3


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def main(path: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = config.load(env={}, overrides={"zenoh": {"listen": endpoint}, "loop": {"latency": "1.0", "rate_hz": "50"}})
    svc = Service(cfg, record_path=path)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    await asyncio.wait_for(svc.started.wait(), 10)
    session = open_session(client_config([endpoint]))
    run = simulate(dataclasses.replace(load_scenario("densemap"), duration_max=DURATION), SEED)
    pub = SimPublisher(session, cfg.keys, run, speed=SPEED)
    await asyncio.sleep(0.3)
    try:
        sending = asyncio.create_task(pub.run_realtime())
        await asyncio.sleep(0.8)
        keys = cfg.keys
        for bad in (b"\xc1", protocol.pack({"t": float("nan"), "wz": 0, "fx": 0, "fy": 0}),
                    protocol.pack({"batch": [[1.0, 1e9, 0, 0]]})):
            session.put(keys.imu, bad)
        session.put(keys.bearings, protocol.pack({"t": 0.5, "pan": 0.0, "obs": [[1, "x"]]}))
        await sending
        await asyncio.sleep(0.3)
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
        pub.close()
        session.close()
    print(f"{path}: {svc.recorder.count} inputs, {sum(svc.recorder.counts.values())} messages", file=sys.stderr)


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1] if len(sys.argv) > 1 else str(ROOT / "tests/data/golden-run.mcap")))
