"""Honest simulated input streams as raw records, and a driver that feeds an engine with them
on a wall clock equal to the data time (so staleness flags behave as in a live run)."""
from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import numpy as np

from service import config, protocol
from service.engine import Engine
from service.samples import ImuSample
from sim.scenario import load_scenario
from sim.simulate import simulate


@lru_cache(maxsize=4)
def honest_run(duration: float = 60.0, seed: int = 11, scenario: str = "densemap"):
    return simulate(dataclasses.replace(load_scenario(scenario), duration_max=duration), seed)


def records(run, t_from: float = -math.inf, t_to: float = math.inf, shift: float = 0.0):
    """(arrival time, kind, payload) in time order, for samples in [t_from, t_to)."""
    out = []
    for e in run.events():
        if not (t_from <= e.t < t_to):
            continue
        if isinstance(e, ImuSample):
            out.append((e.t + shift, "imu", protocol.encode_imu([dataclasses.replace(e, t=e.t + shift)])))
        else:
            d = {"t": e.t + shift, "pan": e.pan, "obs": [list(o) for o in e.obs]}
            if e.sigma is not None:
                d["sigma"] = e.sigma
            out.append((e.t + shift, "bearings", protocol.pack(d)))
    return out


def engine(**overrides) -> Engine:
    over = {s: {k: str(v) for k, v in kv.items()} for s, kv in overrides.items()}
    return Engine(config.load(env={}, overrides=over), log_interval=math.inf)


def feed(eng: Engine, recs, wall_offset: float = 0.0, every: float = 0.1):
    """Ingest ``recs``; returns the state messages published every ``every`` s of arrival time
    (a 10 Hz subscriber), each with the arrival time it was taken at."""
    states = []
    next_pub = None
    for wall, kind, payload in recs:
        w = wall + wall_offset
        eng.ingest(kind, payload, w)
        if next_pub is None or w >= next_pub:
            msg = eng.state_message(w)
            msg["wall"] = w
            states.append(msg)
            next_pub = w + every
    return states


def error_at(run, msg) -> float:
    truth = run.truth_at(msg["t"])
    return float(np.hypot(msg["x"] - truth[3], msg["y"] - truth[4]))
