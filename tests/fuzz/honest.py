"""Honest simulated input for the fuzz tests: a short densemap run, encoded as on the wire."""
from __future__ import annotations

import dataclasses
import functools
import math

from service import config, protocol
from service.engine import Engine
from service.samples import ImuSample


@functools.lru_cache(maxsize=None)
def records(seed: int = 1, duration: float = 16.0) -> tuple:
    """(kind, payload, t) in time order, as sim/ builds them (see tests/service/test_fusion.py)."""
    from sim.scenario import load_scenario
    from sim.simulate import simulate

    run = simulate(dataclasses.replace(load_scenario("densemap"), duration_max=duration), seed)
    out = []
    for e in run.events():
        if isinstance(e, ImuSample):
            out.append(("imu", protocol.encode_imu([e]), e.t))
        else:
            out.append(("bearings", protocol.encode_bearings(e), e.t))
    return tuple(out)


def engine() -> Engine:
    return Engine(config.load(env={}), log_interval=math.inf)


def published_ok(eng: Engine, wall=None) -> dict:
    """The state message; a non-finite state or covariance must come with status 'fault'."""
    msg = eng.state_message(wall)
    vals = [msg["psi"], msg["vx"], msg["vy"], msg["x"], msg["y"], *msg["cov"]]
    assert all(math.isfinite(v) for v in vals) or msg["status"] == "fault", msg
    protocol.pack(msg)
    eng.map_message()
    return msg


def finite(msg: dict) -> bool:
    return all(math.isfinite(v) for v in [msg["psi"], msg["vx"], msg["vy"], msg["x"], msg["y"], *msg["cov"]])
