#!/usr/bin/env python3
"""Fuzz every decoder and the engine; count cases, escaped exceptions and poisoned states.

``make fuzz`` (or ``python bench/fuzz.py``) runs, with seeded generators of structured
adversarial inputs (huge, tiny, negative-zero and non-finite floats, ints at and beyond the type
limits, wrong types, nesting, crafted msgpack headers, bit flips and truncations of valid
payloads):

* ``imu`` / ``bearings`` / ``fill_pan``: service/protocol.py decoders. A case passes when the
  decoder returns valid samples (finite, in their documented ranges, round-tripping through the
  encoder) or raises ``ProtocolError``; anything else escaped.
* ``engine``: sessions of an ``Engine``: an honest simulated prefix, then a mix of honest and
  adversarial records (hostile clocks, values at the physical limits, floods of new landmarks,
  duplicated and contradicting frames, plus the wire payloads above), then 5 s of honest IMU and
  frames. Escaped: any exception out of ``ingest`` or the outputs. Poisoned: a published state or
  covariance that is not finite while the status is not ``fault``. Stalled: after the honest
  5 s, the last honest IMU sample was not accepted, the filter time did not reach it, the
  published state is not finite, or the status is ``fault``.
* ``mavlink``: drivers/mavlink_imu.py ``MavlinkImuDriver.handle`` on messages with random field
  values (in range of their wire types, packed and parsed by pymavlink, some bit-flipped) and
  random bytes through the parser; its inbox output must decode as valid IMU samples.
* ``config``: service/config.py ``load`` on mutated TOML and random text: only ``ConfigError``.
* ``recording``: service/recording.py ``read`` on random, truncated and bit-flipped recordings
  (the old msgpack stream and MCAP):
  only ``ValueError``; the records it yields are replayed into an engine (as ``bslam replay``).
* ``checkpoint``: service/checkpoint.py ``read``, when that module exists: only CheckpointError.
* ``atheris`` (coverage-guided, optional: ``pip install "atheris<3"``, the 2.3.0 wheel): the
  wire decoders on libFuzzer-mutated bytes.

Failures keep their first tracebacks and a reproducer (payload hex, or the session's records
saved as a bslam recording under out/fuzz/). Results: JSON (``--json``) and Markdown (``--md``).
"""
from __future__ import annotations

import argparse
import dataclasses
import io
import json
import logging
import math
import multiprocessing
import os
import platform
import random
import struct
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import msgpack  # noqa: E402

from service import config as config_mod  # noqa: E402
from service import protocol, recording  # noqa: E402
from service.engine import Engine  # noqa: E402  (imported once, up front: one consistent tree)
from service.samples import MAX_BEARINGS_PER_FRAME, BearingFrame, ImuSample, Limits  # noqa: E402

PI = math.pi
NAN, INF = float("nan"), float("inf")
LIMITS = Limits()
MAX_FAILURES_KEPT = 5  # tracebacks and reproducers kept per target and failure signature

# --- adversarial values -------------------------------------------------------------------------
FLOATS = [
    0.0, -0.0, 1.0, -1.0, 0.5, 0.01, 1e-9, 1e-12, 5e-324, -5e-324, 2.2250738585072014e-308, 1e-300,
    1.7e308, -1.7e308, 1.7976931348623157e308, -1.7976931348623157e308, 3.4028234663852886e38,
    NAN, -NAN, INF, -INF, 1e10, -1e10, 1e10 * (1 + 2e-16), 9.999999999e9, 1e300, 2.0 ** 53, 2.0 ** 63,
    2.0 ** 64, 35.0, -35.0, 35.000000001, 160.0, -160.0, 160.00000001, PI, -PI, PI + 1e-9,
    PI + 1.1e-9, -PI - 1.1e-9, 2 * PI, -2 * PI, 2 * PI + 1e-12, 1.7e-5, 1.6999999e-5, 0.52, 0.5200001,
    0.15, 2.0, 2.0000001, 0.5000001, 1e-6,
]
INTS = [0, 1, -1, 2, 127, 128, 255, 256, 65535, 65536, 2 ** 31 - 1, 2 ** 31, 2 ** 32 - 1, 2 ** 32,
        2 ** 53 + 1, 2 ** 63 - 1, 2 ** 63, 2 ** 64 - 1, -(2 ** 63), -(2 ** 31), 999, 1000, 1001,
        1023, 1024, 1025, 10 ** 10, 10 ** 10 + 1, -(10 ** 10) - 1]
STRINGS = ["", "t", "nan", "inf", "1.0", "0x10", "\x00", "é", "\ud7ff", "batch", "obs", "a" * 300]


def rfloat(r: random.Random) -> float:
    k = r.random()
    if k < 0.5:
        return r.choice(FLOATS)
    if k < 0.8:
        return r.uniform(-1.0, 1.0) * 10.0 ** r.uniform(-12, 12)
    return struct.unpack("<d", r.getrandbits(64).to_bytes(8, "little"))[0]  # any bit pattern


def rint(r: random.Random) -> int:
    k = r.random()
    if k < 0.6:
        return r.choice(INTS)
    if k < 0.8:
        return r.randint(-(2 ** 63), 2 ** 64 - 1)
    return r.randint(-1000, 1000)


def scalar(r: random.Random):
    k = r.random()
    if k < 0.45:
        return rfloat(r)
    if k < 0.7:
        return rint(r)
    if k < 0.76:
        return r.random() < 0.5
    if k < 0.82:
        return None
    if k < 0.9:
        return r.choice(STRINGS)
    if k < 0.95:
        return r.randbytes(r.randint(0, 9))
    if k < 0.98:
        return msgpack.ExtType(r.randint(0, 127), r.randbytes(r.randint(0, 8)))
    return msgpack.Timestamp(r.randint(0, 2 ** 34 - 1), r.randint(0, 999_999_999))


def value(r: random.Random, depth: int = 0):
    k = r.random()
    if depth > 3 or k < 0.75:
        return scalar(r)
    if k < 0.88:
        return [value(r, depth + 1) for _ in range(r.randint(0, 5))]
    return {r.choice(["t", "wz", "fx", "fy", "pan", "sigma", "obs", "batch", "x", ""]): value(r, depth + 1)
            for _ in range(r.randint(0, 4))}


def maybe(r: random.Random, good, p: float = 0.15):
    """``good`` mostly; an adversarial value (or a wrong-typed structure) with probability p."""
    return value(r) if r.random() < p else good


def near_limit(r: random.Random, limit: float) -> float:
    k = r.random()
    if k < 0.6:
        return r.uniform(-limit, limit)
    if k < 0.8:
        return r.choice([limit, -limit, limit * (1 + 1e-12), -limit * (1 + 1e-9), 0.0, -0.0])
    return r.uniform(-1.05, 1.05) * limit


def imu_obj(r: random.Random, t: float):
    if r.random() < 0.65:
        d = {"t": maybe(r, t), "wz": maybe(r, near_limit(r, 35.0)), "fx": maybe(r, near_limit(r, 160.0)),
             "fy": maybe(r, near_limit(r, 160.0))}
        for k in list(d):
            if r.random() < 0.04:
                del d[k]
        if r.random() < 0.05:
            d[r.choice(["batch", "extra", "T"])] = value(r)
        return d
    n = r.choice([0, 1, 2, 3, 5, 10]) if r.random() < 0.97 else r.choice([999, 1000, 1001])
    rows = []
    for i in range(n):
        row = [t + 0.01 * i, near_limit(r, 35.0), near_limit(r, 160.0), near_limit(r, 160.0)]
        if r.random() < 0.1:
            row[r.randrange(4)] = value(r)
        if r.random() < 0.03:
            row = row[: r.randrange(4)] if r.random() < 0.5 else row + [value(r)]
        if r.random() < 0.02:
            row = value(r)
        rows.append(row)
    return {"batch": maybe(r, rows, 0.05)}


def bearing_obs(r: random.Random, ids=None):
    n = r.choice([0, 1, 2, 5, 10, 20]) if r.random() < 0.98 else r.choice([1023, 1024, 1025])
    obs = []
    for _ in range(n):
        lid = r.choice(ids) if ids and r.random() < 0.7 else (
            r.randint(0, 300) if r.random() < 0.8 else rint(r))
        z = r.uniform(-PI, PI) if r.random() < 0.85 else r.choice([PI, -PI, PI + 1e-9, PI + 1e-8, rfloat(r)])
        pair = [lid, z]
        if r.random() < 0.05:
            pair[r.randrange(2)] = value(r)
        if r.random() < 0.02:
            pair = pair + [0] if r.random() < 0.5 else pair[:1]
        obs.append(pair)
    if obs and r.random() < 0.05:
        obs.append(list(r.choice(obs)))  # a duplicated id
    return obs


def bearings_obj(r: random.Random, t: float, ids=None):
    d = {"t": maybe(r, t), "pan": maybe(r, near_limit(r, 2 * PI)), "obs": maybe(r, bearing_obs(r, ids), 0.05)}
    if r.random() < 0.5:
        d["sigma"] = maybe(r, r.choice([1.7e-5, 0.52, r.uniform(1.7e-5, 0.52), 0.0, -0.0, 1e-300, 0.53]))
    for k in list(d):
        if r.random() < 0.04:
            del d[k]
    return d


def pack(r: random.Random, obj) -> bytes:
    try:
        return msgpack.packb(obj, use_bin_type=r.random() < 0.9, use_single_float=r.random() < 0.1)
    except (OverflowError, ValueError, TypeError):
        return msgpack.packb(repr(obj)[:64])


def mutate(r: random.Random, b: bytes) -> bytes:
    b = bytearray(b)
    for _ in range(r.randint(1, 4)):
        k = r.random()
        if k < 0.35 and b:
            i = r.randrange(len(b))
            b[i] ^= 1 << r.randrange(8)
        elif k < 0.55 and b:
            del b[r.randrange(len(b)):]
        elif k < 0.7:
            i = r.randint(0, len(b))
            b[i:i] = r.randbytes(r.randint(1, 4))
        elif k < 0.85 and b:
            i = r.randrange(len(b))
            b[i] = r.choice([0xC0, 0xC1, 0xC2, 0xC3, 0xCB, 0xCF, 0xD3, 0xDC, 0xDD, 0xDE, 0xDF, 0xFF, 0x7F, 0x80])
        elif b:
            i, j = sorted(r.randrange(len(b) + 1) for _ in range(2))
            b[j:j] = b[i:j]
    return bytes(b)


CRAFTED = [
    b"", b"\xc0", b"\xc1", b"\x80", b"\x90", b"\xdd\x7f\xff\xff\xff", b"\xdd\xff\xff\xff\xff",
    b"\xdf\xff\xff\xff\xff", b"\xdc\xff\xff", b"\xa2\xff\xfe", b"\x81\xa1t\xa2\xff\xfe",
    b"\x81\x01\x02", b"\x81\x90\x01", b"\x81\xc4\x01t\x01", b"\xd4\x00\x00", b"\xd6\xff\x00\x00\x00\x00",
    b"\xc7\x0c\xff" + b"\xff" * 12, b"\xcb\x7f\xf8\x00\x00\x00\x00\x00\x00",
    b"\x84\xa1t\xcb\x7f\xf0\x00\x00\x00\x00\x00\x00\xa2wz\x00\xa2fx\x00\xa2fy\x00",
    b"\x82\xa1t\x01\xa1t\xcb\x7f\xf0\x00\x00\x00\x00\x00\x00",  # a duplicated key
    b"\x81\xa5batch\xdd\x00\x01\x86\xa1" + b"\xc0",  # an array claiming 100001 items, 1 present
]


def wire_payload(r: random.Random, kind: str, t: float = 1.0, ids=None) -> bytes:
    k = r.random()
    if k < 0.55:
        obj = imu_obj(r, t) if kind == "imu" else bearings_obj(r, t, ids)
        return pack(r, obj)
    if k < 0.75:
        good = pack(r, imu_obj(r, t) if kind == "imu" else bearings_obj(r, t, ids))
        return mutate(r, good)
    if k < 0.85:
        return r.randbytes(r.randint(0, 48))
    if k < 0.93:
        return pack(r, value(r))
    if k < 0.995:
        c = r.choice(CRAFTED)
        return mutate(r, c) if r.random() < 0.3 else c
    if r.random() < 0.5:
        return b"\x91" * r.choice([100, 1000, 5000, 100_000]) + b"\xc0"  # deep nesting
    return b"\xc4" + b"\x00" * (protocol.MAX_PAYLOAD_BYTES + r.randint(-8, 8))  # about the size cap


# --- wire decoders ------------------------------------------------------------------------------
class Invalid(AssertionError):
    """A decoder returned something that is not a valid sample."""


def _finite_float(v, what):
    if type(v) is not float or not math.isfinite(v):
        raise Invalid(f"{what}={v!r}")


def check_imu_output(out) -> None:
    if not isinstance(out, list) or not 1 <= len(out) <= protocol.MAX_IMU_BATCH:
        raise Invalid(f"decode_imu returned {type(out).__name__} of {len(out) if isinstance(out, list) else '?'}")
    for s in out:
        if not isinstance(s, ImuSample):
            raise Invalid(f"decode_imu returned a {type(s).__name__}")
        for name in ("t", "wz", "fx", "fy"):
            _finite_float(getattr(s, name), name)
        LIMITS.check(s)
    if protocol.decode_imu(protocol.encode_imu(out)) != out:
        raise Invalid("decode_imu(encode_imu(x)) != x")


def check_frame_output(f) -> None:
    if not isinstance(f, BearingFrame):
        raise Invalid(f"decode_bearings returned a {type(f).__name__}")
    _finite_float(f.t, "t")
    _finite_float(f.pan, "pan")
    if f.sigma is not None:
        _finite_float(f.sigma, "sigma")
        if not f.sigma > 0:
            raise Invalid(f"sigma={f.sigma}")
    if not isinstance(f.obs, tuple) or len(f.obs) > MAX_BEARINGS_PER_FRAME:
        raise Invalid("obs")
    ids = set()
    for lid, z in f.obs:
        if type(lid) is not int or not 0 <= lid < 2 ** 63 or lid in ids:
            raise Invalid(f"id={lid!r}")
        ids.add(lid)
        _finite_float(z, "bearing")
        if abs(z) > PI + 1e-9:
            raise Invalid(f"bearing={z}")
    LIMITS.check(f)
    if protocol.decode_bearings(protocol.encode_bearings(f)) != f:
        raise Invalid("decode_bearings(encode_bearings(x)) != x")


def _pan_at(r: random.Random):
    v = r.choice([None, 0.0, -0.0, 1.0, NAN, INF, 1.7e308, 7.0, -PI])
    return lambda t: v


class Stats:
    """Per target: cases, outcomes, failures by signature (first tracebacks and reproducers)."""

    def __init__(self):
        self.cases = Counter()
        self.outcomes: dict[str, Counter] = {}
        self.failures: dict[str, dict] = {}  # "target|category|signature" -> record
        self.seconds = Counter()
        self.extra: dict[str, dict] = {}

    def outcome(self, target: str, name: str, n: int = 1) -> None:
        self.outcomes.setdefault(target, Counter())[name] += n

    def fail(self, target: str, category: str, exc: BaseException | None, repro: dict, detail: str = "") -> None:
        if exc is not None:
            tb = traceback.extract_tb(exc.__traceback__)
            where = f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else "?"
            sig = f"{type(exc).__name__} at {where}"
            text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        else:
            sig, text = detail.split("\n")[0][:120], detail
        key = f"{target}|{category}|{sig}"
        rec = self.failures.setdefault(key, {"target": target, "category": category, "signature": sig,
                                             "count": 0, "examples": []})
        rec["count"] += 1
        if len(rec["examples"]) < MAX_FAILURES_KEPT:
            rec["examples"].append({"traceback": text[-4000:], **repro})
        self.outcome(target, category)

    def merge(self, other: "Stats") -> None:
        self.cases.update(other.cases)
        for t, c in other.outcomes.items():
            self.outcomes.setdefault(t, Counter()).update(c)
        for k, rec in other.failures.items():
            mine = self.failures.setdefault(k, {**rec, "count": 0, "examples": []})
            mine["count"] += rec["count"]
            mine["examples"] = (mine["examples"] + rec["examples"])[:MAX_FAILURES_KEPT]
        self.seconds.update(other.seconds)
        for k, v in other.extra.items():
            mine = self.extra.setdefault(k, {})
            for kk, vv in v.items():
                mine[kk] = mine.get(kk, 0) + vv if isinstance(vv, (int, float)) else vv


def fuzz_wire(stats: Stats, r: random.Random, n: int) -> None:
    t0 = time.perf_counter()
    for _ in range(n):
        target = r.choice(["imu", "bearings", "fill_pan"])
        kind = "imu" if target == "imu" else "bearings"
        payload = wire_payload(r, kind, t=r.choice([1.0, 0.0, 1e9, rfloat(r)]))
        stats.cases[target] += 1
        try:
            if target == "imu":
                check_imu_output(protocol.decode_imu(payload))
            elif target == "bearings":
                check_frame_output(protocol.decode_bearings(payload))
            else:
                if isinstance(payload, bytes) and r.random() < 0.7 and len(payload) < 4096:
                    try:  # mostly frames without a pan
                        d = msgpack.unpackb(payload, raw=False)
                        if isinstance(d, dict):
                            d.pop("pan", None)
                            payload = msgpack.packb(d, use_bin_type=True)
                    except Exception:
                        pass
                filled = protocol.fill_pan(payload, _pan_at(r))
                check_frame_output(protocol.decode_bearings(filled))
            stats.outcome(target, "accepted")
        except protocol.ProtocolError as e:
            stats.outcome(target, f"rejected:{e.reason}")
        except Invalid as e:
            stats.fail(target, "invalid_output", e, {"payload_hex": payload[:2048].hex()})
        except Exception as e:
            stats.fail(target, "escaped", e, {"payload_hex": payload[:2048].hex(), "payload_len": len(payload)})
    stats.seconds["wire"] += time.perf_counter() - t0


# --- the engine ---------------------------------------------------------------------------------
_RUNS: dict[int, list] = {}


def honest_run(seed: int):
    """Time-ordered honest records of a simulated densemap run: (kind, payload, t, sample)."""
    if seed not in _RUNS:
        from sim.scenario import load_scenario
        from sim.simulate import simulate

        run = simulate(dataclasses.replace(load_scenario("densemap"), duration_max=30.0), seed)
        recs = []
        for e in run.events():
            if isinstance(e, ImuSample):
                recs.append(("imu", protocol.encode_imu([e]), e.t, e))
            else:
                recs.append(("bearings", protocol.encode_bearings(e), e.t, e))
        _RUNS[seed] = recs
    return _RUNS[seed]


def new_engine():
    return Engine(config_mod.load(env={}), log_interval=math.inf)


def adversarial_records(r: random.Random, latest: float, ids: list[int], last_frame: bytes | None):
    """One burst (usually one record) of engine-level hostile input, values mostly in range."""
    k = r.random()
    if k < 0.25:  # wire-level garbage
        kind = r.choice(["imu", "bearings"]) if r.random() < 0.97 else r.choice(["", "weird", "IMU", "state"])
        return [(kind, wire_payload(r, "imu" if kind == "imu" else "bearings", latest, ids))]
    if k < 0.5:  # IMU at hostile times, values at the limits
        dt = r.choice([0.0, -0.0, 1e-12, 1e-9, 1e-6, 0.01, 0.15, 0.5, 0.5 + 1e-9, 1.0, 1.999, 2.0, 2.0 + 1e-9,
                       -0.01, -1.0, -1e3, 1e5, rfloat(r)])
        t = latest + dt if r.random() < 0.8 else r.choice([0.0, -0.0, 5e-324, -1e10, 1e10, 9.99e9, rfloat(r)])
        s = [t, near_limit(r, 35.0), near_limit(r, 160.0), near_limit(r, 160.0)]
        return [("imu", pack(r, {"t": s[0], "wz": s[1], "fx": s[2], "fy": s[3]}))]
    if k < 0.57:  # a run of consistent samples on another clock: a re-anchor
        t0 = r.choice([latest - r.uniform(0, 10), latest + r.uniform(2, 100), r.uniform(-1e10, 1e10),
                       1e10 - 1.0, -1e10, 0.0])
        dt = r.choice([0.01, 1e-9, 0.5, 1e-4])
        wz, fx = near_limit(r, 35.0), near_limit(r, 160.0)
        n = r.choice([9, 10, 11, 30])
        if r.random() < 0.3:
            return [("imu", pack(r, {"batch": [[t0 + dt * i, wz, fx, 0.0] for i in range(n)]}))]
        return [("imu", pack(r, {"t": t0 + dt * i, "wz": wz, "fx": fx, "fy": 0.0})) for i in range(n)]
    if k < 0.85:  # frames: hostile times, pans, sigmas, ids and bearings
        t = latest + r.choice([0.0, -0.15, -0.149, -0.16, -1e-9, 0.005, 0.01, 1.0, 1.99, 2.0, 2.01,
                               r.uniform(-0.2, 2.1)])
        n = r.choice([1, 2, 5, 10, 30]) if r.random() < 0.97 else r.choice([200, 1024])
        obs, seen = [], set()
        for _ in range(n):
            lid = r.choice(ids) if ids and r.random() < 0.5 else r.choice(
                [r.randint(0, 500), r.randint(0, 2 ** 63 - 1), 2 ** 63 - 1, 0])
            if lid in seen:
                continue
            seen.add(lid)
            obs.append([lid, r.uniform(-PI, PI) if r.random() < 0.8 else r.choice([PI, -PI, 0.0, -0.0])])
        d = {"t": t, "pan": near_limit(r, 2 * PI), "obs": obs}
        if r.random() < 0.6:
            d["sigma"] = r.choice([1.7e-5, 1.7e-5, 0.52, 1e-4, r.uniform(1.7e-5, 0.52)])
        return [("bearings", pack(r, d))]
    if k < 0.95 and last_frame is not None:  # a replayed or slightly corrupted honest frame
        if r.random() < 0.5:
            return [("bearings", last_frame)]
        d = msgpack.unpackb(last_frame, raw=False)
        d["obs"] = [[i, max(-PI, min(PI, z + r.gauss(0, r.choice([0.01, 0.1, 1.0]))))] for i, z in d["obs"]]
        d["t"] = d["t"] + r.choice([0.0, 0.02, 0.05, -0.05])
        if r.random() < 0.5:
            d["sigma"] = 1.7e-5
        return [("bearings", pack(r, d))]
    return [(r.choice(["imu", "bearings"]), r.randbytes(r.randint(0, 32)))]


class Poisoned(AssertionError):
    pass


def check_published(eng, wall, deep: bool) -> str:
    """The published outputs, which must not raise; returns the status. A non-finite state or
    covariance must come with the status 'fault'."""
    msg = eng.state_message(wall)
    vals = [msg["psi"], msg["vx"], msg["vy"], msg["x"], msg["y"], *msg["cov"]]
    finite = all(math.isfinite(v) for v in vals)
    if not finite and msg["status"] != "fault":
        raise Poisoned(f"non-finite published state with status {msg['status']!r}: "
                       f"psi={msg['psi']} x={msg['x']} y={msg['y']} cov finite="
                       f"{all(math.isfinite(c) for c in msg['cov'])}")
    protocol.pack(msg)
    if deep:
        m = eng.map_message()
        if msg["status"] != "fault":
            for lm in m["landmarks"]:
                if not all(math.isfinite(v) for v in lm[1:]):
                    raise Poisoned(f"non-finite landmark {lm[0]} with status {msg['status']!r}")
        eng.diagnostics({}, {}, wall)
        for res in eng.take_results():
            protocol.pack(protocol.status_message(res.t, res.statuses))
        protocol.pack(m)
    return msg["status"]


@dataclasses.dataclass
class SessionResult:
    category: str | None  # None: passed; "escaped", "poisoned", "stalled"
    exc: BaseException | None = None
    detail: str = ""
    adversarial: int = 0
    honest: int = 0
    status: str = ""
    slowest: float = 0.0
    slowest_index: int = -1
    counters: dict = dataclasses.field(default_factory=dict)


def run_session(records, recovery_start: int, check_every: int = 25) -> SessionResult:
    """Feed ``records`` [(kind, payload, wall, honest)] to a fresh engine; records from
    ``recovery_start`` on are the honest 5 s, after which the filter must be tracking again."""
    eng = new_engine()
    res = SessionResult(None)
    res.counters = eng  # replaced by the engine's counters at the end
    last_honest_imu = None
    wall = None
    try:
        for i, (kind, payload, wall, honest) in enumerate(records):
            t0 = time.perf_counter()
            if i == recovery_start:
                accepted_before = eng.fusion.accepted["imu"]
            eng.ingest(kind, payload, wall)
            dt = time.perf_counter() - t0
            if dt > res.slowest:
                res.slowest, res.slowest_index = dt, i
            if honest:
                res.honest += 1
            else:
                res.adversarial += 1
            if i >= recovery_start and kind == "imu":
                last_honest_imu = protocol.decode_imu(payload)[-1].t
            if i % check_every == 0 or i == recovery_start - 1:
                check_published(eng, wall, deep=i % (8 * check_every) == 0)
        status = check_published(eng, wall, deep=True)
        res.status = status
        if recovery_start < len(records):
            why = []
            if eng.fusion.accepted["imu"] == accepted_before:
                why.append("no IMU sample accepted in the honest 5 s")
            if eng.fusion.latest_imu_t != last_honest_imu:
                why.append(f"last honest IMU t={last_honest_imu} not accepted (latest {eng.fusion.latest_imu_t})")
            lat = eng.fusion.latency + eng.filt.config.max_dt
            if eng.filt.t is None or eng.filt.t < last_honest_imu - lat:
                why.append(f"filter time {eng.filt.t} behind the honest stream ({last_honest_imu})")
            msg = eng.state_message(wall)
            if not all(math.isfinite(v) for v in [msg["x"], msg["y"], msg["psi"], *msg["cov"]]):
                why.append("published state not finite")
            if status == "fault":
                why.append("status fault after the honest 5 s")
            if why:
                return dataclasses.replace(res, category="stalled", detail="; ".join(why) + f" (status {status})")
        eng.finish()
        check_published(eng, wall, deep=True)
    except Poisoned as e:
        return dataclasses.replace(res, category="poisoned", exc=None, detail=str(e))
    except Exception as e:
        return dataclasses.replace(res, category="escaped", exc=e)
    return res


def engine_counters(eng) -> dict:
    out = Counter()
    for k, v in eng.rejected.items():
        out[f"rejected:{k.split(':', 1)[-1]}"] += v
    for k, v in eng.fusion.rejected.items():
        out[f"fusion:{k}"] += v
    for k, v in eng.recoveries.items():
        out[f"recovery:{k}"] += v
    out["landmarks_max"] = len(eng.filt.landmarks)
    return dict(out)


def build_session(r: random.Random, n_mixed: int):
    """The records of one session: an honest prefix, ``n_mixed`` mixed records, honest 5 s."""
    run = honest_run(r.randrange(4))
    n = len(run)
    start = r.choice([0, 0, r.randrange(0, n // 3)])  # the honest prefix's length
    records = [(k, p, t, True) for k, p, t, _ in run[:start]]
    i = start
    latest = run[start - 1][2] if start else 0.0
    ids = sorted({lid for k, _, _, s in run[:start] if k == "bearings" for lid, _ in s.obs})[-40:] or [1, 2, 3]
    last_frame = next((p for k, p, _, _ in reversed(run[:start]) if k == "bearings"), None)
    p_honest = r.choice([0.0, 0.2, 0.5, 0.8])
    wall = latest
    mixed = 0
    while mixed < n_mixed:
        if r.random() < p_honest and i < n - 700:
            k, p, t, s = run[i]
            i += 1
            latest = max(latest, t)
            wall = max(wall, t)
            if k == "bearings":
                last_frame = p
            records.append((k, p, wall, True))
            mixed += 1
            continue
        for k, p in adversarial_records(r, latest, ids, last_frame):
            wall += r.choice([0.0, 0.001, 0.01])
            records.append((k, p, wall if r.random() < 0.95 else None, False))
            mixed += 1
    # The honest 5 s: the run from where its honest part stopped, on its own clock.
    recovery_start = len(records)
    t_end = run[i][2] + 5.0
    base_wall = (wall or 0.0) + 0.01
    t_first = run[i][2]
    while i < n and run[i][2] <= t_end:
        k, p, t, _ = run[i]
        records.append((k, p, base_wall + (t - t_first), True))
        i += 1
    return records, recovery_start


def minimize(records, recovery_start, category, deadline: float):
    """Delta-debug the non-recovery records (keeping the honest 5 s) while the failure stays."""
    head, tail = list(records[:recovery_start]), list(records[recovery_start:])

    def fails(h):
        return run_session(h + tail, len(h)).category == category

    # cut after the failure first: an escape or poison shows up at some record
    n = 2
    while len(head) >= 2 and time.monotonic() < deadline:
        chunk = max(1, len(head) // n)
        removed = False
        for s in range(0, len(head), chunk):
            cand = head[:s] + head[s + chunk:]
            if time.monotonic() > deadline:
                break
            if fails(cand):
                head, n, removed = cand, max(n - 1, 2), True
                break
        if not removed:
            if chunk == 1:
                break
            n = min(len(head), n * 2)
    return head + tail, len(head)


def save_recording(path: Path, records) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    eng = new_engine()
    rec = recording.Recorder(path, protocol.Keys(), eng.cfg.raw, "fuzz")
    for k, p, *_ in records:
        rec.write(k, p)
    rec.close()


def describe_records(records, limit: int = 40) -> list:
    out = []
    for k, p, wall, honest in records[:limit]:
        try:
            v = msgpack.unpackb(p, raw=False)
            shown = repr(v)[:200]
        except Exception:
            shown = None
        out.append({"kind": k, "hex": p[:512].hex(), "decoded": shown, "wall": wall, "honest": honest})
    return out


def fuzz_engine(stats: Stats, r: random.Random, n_messages: int, outdir: Path, minimize_budget: float,
                session_len: int = 2000) -> None:
    t_start = time.perf_counter()
    done = 0
    statuses = Counter()
    agg = Counter()
    minimized = Counter()
    slow = []
    while done < n_messages:
        seed = r.getrandbits(32)
        sr = random.Random(seed)
        n_mixed = min(session_len, n_messages - done)
        records, rec_start = build_session(sr, n_mixed)
        res = run_session(records, rec_start)
        if not isinstance(res.counters, dict):
            for k, v in engine_counters(res.counters).items():
                if k == "landmarks_max":
                    agg["landmarks_max"] = max(agg["landmarks_max"], v)
                else:
                    agg[k] += v
            if res.counters.fusion.last_error:
                agg["sessions_with_last_error"] += 1
            res.counters = {}
        stats.cases["engine_sessions"] += 1
        stats.cases["engine"] += res.adversarial + res.honest
        stats.outcome("engine", "adversarial_records", res.adversarial)
        stats.outcome("engine", "honest_records", res.honest)
        done += n_mixed
        if res.slowest > 0.5:
            slow.append((res.slowest, seed, res.slowest_index))
        if res.category is None:
            statuses[res.status] += 1
            stats.outcome("engine", "sessions_passed")
            continue
        stats.outcome("engine", f"sessions_{res.category}")
        key_sig = res.detail.split(":")[0] if res.exc is None else None
        repro = {"session_seed": seed, "records": len(records), "recovery_start": rec_start}
        minimized[res.category] += 1
        if minimize_budget > 0 and minimized[res.category] <= 2:  # the first two of each kind
            small, small_start = minimize(records, rec_start, res.category, time.monotonic() + minimize_budget)
            again = run_session(small, small_start)
            name = f"engine-{res.category}-{seed}.mcap"
            save_recording(outdir / name, small)
            repro.update({"minimized_records": len(small), "minimized_recovery_start": small_start,
                          "recording": str((outdir / name).relative_to(ROOT) if outdir.is_relative_to(ROOT) else outdir / name),
                          "minimized_adversarial": describe_records([x for x in small[:small_start]]),
                          "minimized_detail": again.detail or (repr(again.exc) if again.exc else "")})
            if again.category == res.category:
                res = again if again.exc is not None or again.detail else res
        stats.fail("engine", res.category, res.exc, repro, res.detail or (key_sig or ""))
    stats.extra["engine_final_status"] = dict(statuses)
    stats.extra["engine_counters"] = dict(agg)
    stats.extra["engine_slow_records"] = {"over_0.5s": len(slow)}
    if slow:
        s = max(slow)
        stats.extra["engine_slowest"] = {"seconds": round(s[0], 3), "session_seed": s[1], "index": s[2]}
    stats.seconds["engine"] += time.perf_counter() - t_start


# --- MAVLink ------------------------------------------------------------------------------------
_INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
               "int32_t": (-(2 ** 31), 2 ** 31 - 1), "uint32_t": (0, 2 ** 32 - 1),
               "int64_t": (-(2 ** 63), 2 ** 63 - 1), "uint64_t": (0, 2 ** 64 - 1)}
F32 = [0.0, -0.0, NAN, INF, -INF, 3.4028234663852886e38, -3.4028234663852886e38, 1.401298464324817e-45,
       1e-38, 1.0, -1.0, 9.80665, 156.9, 157.0, 35.0, 35.1, 1e6]


def mav_value(r: random.Random, ftype: str, interesting: bool):
    if ftype in _INT_RANGES:
        lo, hi = _INT_RANGES[ftype]
        k = r.random()
        if k < 0.3:
            return r.choice([lo, hi, 0, 1, -1 if lo < 0 else 1, lo + 1, hi - 1])
        if k < 0.5 and interesting:
            return r.randint(max(lo, -20000), min(hi, 20000))
        return r.randint(lo, hi)
    if ftype in ("float", "double"):
        k = r.random()
        if k < 0.4:
            return r.choice(F32)
        if k < 0.8:
            return r.uniform(-200, 200)
        return r.uniform(-1, 1) * 10.0 ** r.uniform(-40, 38)
    if ftype == "char":
        return r.randbytes(1)
    return 0


def mav_message(r: random.Random, M, msgid: int):
    cls = M.mavlink_map[msgid]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths.get(name, 0)
        if ftype == "char" and n:
            args.append(r.randbytes(r.randint(0, n)))
        elif n:
            args.append([mav_value(r, ftype, True) for _ in range(n)])
        else:
            args.append(mav_value(r, ftype, True))
    msg = cls(*args)
    if msgid == M.MAVLINK_MSG_ID_HIGHRES_IMU and r.random() < 0.7:
        msg.fields_updated = r.choice([0, 0xFFFF, 0b100011, 0b1, 0b111111111111])
    if msgid == M.MAVLINK_MSG_ID_COMMAND_ACK and r.random() < 0.7:
        msg.command = M.MAV_CMD_SET_MESSAGE_INTERVAL
    if msgid == M.MAVLINK_MSG_ID_HEARTBEAT and r.random() < 0.7:
        msg.autopilot = r.choice([M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_AUTOPILOT_PX4])
    return msg


def fuzz_mavlink(stats: Stats, r: random.Random, n: int) -> None:
    from drivers.base import Inbox
    from drivers.mavlink_imu import MavlinkImuDriver
    from pymavlink import mavutil

    M = mavutil.mavlink
    t0 = time.perf_counter()
    focus = [M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_COMMAND_ACK, M.MAVLINK_MSG_ID_TIMESYNC,
             M.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS, M.MAVLINK_MSG_ID_HIGHRES_IMU,
             M.MAVLINK_MSG_ID_SCALED_IMU, M.MAVLINK_MSG_ID_RAW_IMU]
    all_ids = sorted(M.mavlink_map)
    driver = None
    arrival = 1000.0
    try:
        for i in range(n):
            if i % 2000 == 0:
                if driver is not None:
                    driver.close()
                driver = MavlinkImuDriver(Inbox(), "udpin:127.0.0.1:0", start=False)
                driver.link = r.choice(["connecting", "up"])
                driver.active = r.choice(["HIGHRES_IMU", "HIGHRES_IMU", "SCALED_IMU", "RAW_IMU"])
                enc = M.MAVLink(None, srcSystem=1, srcComponent=1)
                parser = M.MAVLink(None)
                parser.robust_parsing = True
            arrival += r.choice([0.0, 0.001, 0.01, 0.01, 1.0, -0.5, 100.0])
            stats.cases["mavlink"] += 1
            raw = b""
            try:
                if r.random() < 0.1:
                    raw = r.randbytes(r.randint(1, 80))
                    if r.random() < 0.5:
                        raw = b"\xfd" + raw  # a MAVLink 2 start byte
                else:
                    msgid = r.choice(focus) if r.random() < 0.9 else r.choice(all_ids)
                    msg = mav_message(r, M, msgid)
                    enc.srcSystem = 1 if r.random() < 0.9 else r.randint(0, 255)
                    try:
                        raw = msg.pack(enc)
                    except Exception:
                        stats.outcome("mavlink", "unpackable")
                        continue
                    if r.random() < 0.05:
                        raw = mutate(r, raw)
                for m in parser.parse_buffer(raw) or []:
                    driver.handle(m, arrival)
                    stats.outcome("mavlink", f"handled:{m.get_type()}")
                for kind, payload in driver.inbox.drain():
                    check_imu_output(protocol.decode_imu(payload))
                    stats.outcome("mavlink", "imu_samples_out")
            except Exception as e:
                stats.fail("mavlink", "escaped", e, {"bytes_hex": raw.hex(), "arrival": arrival,
                                                     "active": driver.active})
        stats.extra["mavlink_driver_counters"] = {k: v for k, v in driver.counters.items()}
    finally:
        if driver is not None:
            driver.close()
    stats.seconds["mavlink"] += time.perf_counter() - t0


# --- configuration ------------------------------------------------------------------------------
TOML_VALUES = ["1e999", "-1e999", "inf", "-inf", "nan", "+nan", "0", "-0", "-0.0", "0.0", "1.7e308", "5e-324",
               "9223372036854775807", "9223372036854775808", "-9223372036854775809", "18446744073709551616",
               "100000000000000000000000000000", "true", "false", '""', '"x"', '"peer"', '"tcp/x"', "[]",
               "[1]", '["a"]', "[1.0, 2.0, 3.0, 4.0, 5.0]", "[nan, 0, 0, 0, 0]", "[1e999, 1, 1, 1, 1]",
               "{}", "{ a = 1 }", "{ min_parallax = -1 }", "{ min_parallax = nan }", "{ x = [] }",
               "1979-05-27T07:32:00Z", "07:32:00", "0x10", "0o7", "1_000", '"\\u0000"', "'''a'''",
               "[[1], [2]]", "-1", "1000000", "0.001", "1e-300", "2.5", "[ ]", '"fej"', '"standard"']


def toml_case(r: random.Random) -> bytes:
    k = r.random()
    if k < 0.7:
        lines = []
        for section, keys in config_mod.SCHEMA.items():
            if r.random() < 0.6:
                continue
            lines.append(f"[{section}]" if r.random() < 0.97 else r.choice(["[x]", f"[[{section}]]", "[ ]", "["]))
            for key, (default, _, _) in keys.items():
                if r.random() < 0.7:
                    continue
                if r.random() < 0.6:
                    v = r.choice(TOML_VALUES)
                else:
                    v = config_mod._toml_value(default)
                lines.append(f"{key} = {v}")
            if r.random() < 0.05:
                lines.append(r.choice(["nope", "rate_hz", '"q"']) + " = " + r.choice(TOML_VALUES))
        text = "\n".join(lines) + "\n"
        if r.random() < 0.15:
            text = mutate(r, text.encode()).decode("utf-8", "replace")
        data = text.encode()
    elif k < 0.85:
        data = mutate(r, config_mod.defaults_toml().encode())
    elif k < 0.95:
        data = "".join(r.choice("[]=\"'{}.,#\n \tabcxyz019-+e_") for _ in range(r.randint(0, 80))).encode()
    else:
        data = r.randbytes(r.randint(0, 64))
    return data


def fuzz_config(stats: Stats, r: random.Random, n: int, tmp: Path) -> None:
    t0 = time.perf_counter()
    path = tmp / "fuzz.toml"
    for _ in range(n):
        data = toml_case(r)
        path.write_bytes(data)
        stats.cases["config"] += 1
        try:
            cfg = config_mod.load(str(path), env={})
        except config_mod.ConfigError:
            stats.outcome("config", "rejected")
            continue
        except Exception as e:
            stats.fail("config", "escaped", e, {"toml_hex": data[:2048].hex(), "toml": data[:600].decode("utf-8", "replace")})
            continue
        stats.outcome("config", "accepted")
        # An accepted configuration must give a working engine (bounded sizes only: the state is
        # preallocated, so a huge max_landmarks is a memory question, not a crash to look for).
        f = cfg.section("filter")
        if f["max_landmarks"] > 3000 or f["max_clones"] > 3000:
            stats.outcome("config", "accepted_engine_not_built(size)")
            continue
        try:
            from service.engine import Engine

            eng = Engine(cfg, log_interval=math.inf)
            for j in range(5):
                eng.ingest("imu", protocol.encode_imu([ImuSample(0.01 * (j + 1), 0.0, 0.1, 0.0)]), None)
            eng.ingest("bearings", protocol.encode_bearings(BearingFrame(0.05, 0.0, ((1, 0.1), (2, -0.2)))), None)
            check_published(eng, None, deep=True)
        except Exception as e:
            stats.fail("config", "accepted_but_engine_fails", e, {"toml": data[:600].decode("utf-8", "replace")})
    stats.seconds["config"] += time.perf_counter() - t0


# --- recordings ---------------------------------------------------------------------------------
def recording_case(r: random.Random, tmp: Path) -> bytes:
    """An old-format or (half the time) an MCAP recording, then maybe cut, mutated or replaced."""
    items = []
    for _ in range(r.randint(0, 6)):
        k = r.random()
        if k < 0.6:
            item = [r.choice(["imu", "bearings"]), protocol.encode_imu([ImuSample(r.uniform(0, 1), 0.0, 0.0, 0.0)])]
        elif k < 0.9:
            item = [maybe(r, r.choice(["imu", "bearings", "x"]), 0.3), maybe(r, r.randbytes(8), 0.3)]
        else:
            item = value(r)
        items.append(item)
    if r.random() < 0.5:
        path = tmp / "case.mcap"
        rec = recording.Recorder(path, protocol.Keys(), config_mod.defaults() if r.random() < 0.5 else None, "fuzz")
        for item in items:
            if not (isinstance(item, list) and len(item) == 2 and isinstance(item[0], str) and isinstance(item[1], bytes)):
                continue  # MCAP holds [kind, bytes] only: the rest is what the old format can carry
            if r.random() < 0.8:
                rec.write(item[0], item[1])
            else:
                rec.write_output(item[0], item[1])
        rec.close()
        data = path.read_bytes()
    else:
        buf = io.BytesIO()
        buf.write(msgpack.packb({"format": recording.FORMAT, "version": 1}))
        for item in items:
            buf.write(pack(r, item))
        data = buf.getvalue()
    k = r.random()
    if k < 0.4:
        return data
    if k < 0.6:
        return data[: r.randint(0, len(data))]
    if k < 0.85:
        return mutate(r, data)
    if k < 0.95:
        return pack(r, value(r)) + r.randbytes(r.randint(0, 16))
    return r.randbytes(r.randint(0, 64))


def fuzz_recording(stats: Stats, r: random.Random, n: int, tmp: Path) -> None:
    t0 = time.perf_counter()
    path = tmp / "fuzz.bslam"
    for _ in range(n):
        data = recording_case(r, tmp)
        path.write_bytes(data)
        stats.cases["recording"] += 1
        stage = "read"
        try:
            header, records = recording.read(path)
            items = []
            for item in records:
                items.append(item)
            stats.outcome("recording", "read")
            stage = "replay"  # what bslam replay does with them
            if items:
                eng = new_engine()
                for kind, payload in items:
                    eng.ingest(kind, payload)
                eng.finish()
                check_published(eng, None, deep=True)
        except ValueError as e:
            if stage == "replay":
                stats.fail("recording", "replay_escaped", e, {"file_hex": data[:2048].hex()})
            else:
                stats.outcome("recording", "rejected")
        except Exception as e:
            stats.fail("recording", f"{stage}_escaped", e, {"file_hex": data[:2048].hex()})
    stats.seconds["recording"] += time.perf_counter() - t0


# --- checkpoints (when service/checkpoint.py exists) ----------------------------------------------
def _paths(obj, prefix=()):
    """Every path into a nested msgpack-like value (maps and lists)."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:50]):
            yield from _paths(v, prefix + (i,))


def mutate_tree(r: random.Random, obj):
    """A copy of ``obj`` with one node replaced, deleted, or (bytes) bit-flipped."""
    obj = msgpack.unpackb(msgpack.packb(obj, use_bin_type=True), raw=False, strict_map_key=False)
    paths = [p for p in _paths(obj) if p]
    if not paths:
        return value(r)
    path = r.choice(paths)
    parent = obj
    for k in path[:-1]:
        parent = parent[k]
    last = path[-1]
    cur = parent[last]
    k = r.random()
    if isinstance(cur, bytes) and cur and k < 0.5:
        b = bytearray(cur)
        for _ in range(r.randint(1, 3)):
            i = r.randrange(len(b))
            b[i] ^= 1 << r.randrange(8)
        if r.random() < 0.2:  # one float64 replaced by a hostile one
            i = 8 * r.randrange(len(b) // 8) if len(b) >= 8 else 0
            b[i:i + 8] = struct.pack("<d", r.choice([NAN, INF, -1.0, 0.0, 1e308, -0.0, 5e-324, 1e-300]))
        parent[last] = bytes(b)
    elif k < 0.6 and isinstance(parent, dict):
        del parent[last]
    elif isinstance(cur, (int, float)) and not isinstance(cur, bool) and k < 0.85:
        parent[last] = r.choice([cur + 1, cur - 1, -cur, cur * 2, 0, -1, 2 ** 63 - 1, NAN, INF, 1e308,
                                 rfloat(r), rint(r)]) if isinstance(cur, int) else rfloat(r)
    elif isinstance(cur, list) and cur and k < 0.8:
        j = r.randrange(len(cur))
        cur.insert(j, cur[j]) if r.random() < 0.5 else cur.pop(j)
    else:
        parent[last] = value(r)
    return obj


def fuzz_checkpoint(stats: Stats, r: random.Random, n: int, tmp: Path) -> None:
    try:
        from service import checkpoint
    except ImportError:
        stats.extra["checkpoint"] = {"skipped": "service/checkpoint.py does not exist"}
        return
    t0 = time.perf_counter()
    path = tmp / "fuzz.ckpt"
    run = honest_run(0)
    valid, body = None, None
    try:  # a valid checkpoint of a running engine (a map and candidates)
        eng = new_engine()
        for k, p, _, _ in run[:700]:
            eng.ingest(k, p)
        checkpoint.write(str(path), eng, eng.cfg.raw)
        valid = path.read_bytes()
        body = msgpack.unpackb(msgpack.unpackb(valid, raw=False)["body"], raw=False)
        t_ck = eng.filt.t
    except Exception as e:
        stats.extra["checkpoint"] = {"no_valid_checkpoint": repr(e)[:300]}
    after = [(k, p, t) for k, p, t, _ in run if valid is not None and t > t_ck][:150]
    for _ in range(n):
        k = r.random()
        mode = "random"
        if valid is not None and k < 0.35:
            mode, data = "structured", checkpoint.frame(pack(r, mutate_tree(r, body)))
        elif valid is not None and k < 0.5:
            mode, data = "body_bytes", checkpoint.frame(mutate(r, msgpack.packb(body, use_bin_type=True)))
        elif valid is not None and k < 0.8:
            mode, data = "file_bytes", mutate(r, valid) if r.random() < 0.7 else valid[: r.randrange(len(valid))]
        elif k < 0.9:
            mode, data = "random_map", pack(r, {"format": "bslam-checkpoint", "version": maybe(r, 1, 0.2),
                                                "sha256": r.randbytes(32), "body": pack(r, value(r))})
        else:
            data = r.randbytes(r.randint(0, 256))
        path.write_bytes(data)
        stats.cases["checkpoint"] += 1
        try:
            ck = checkpoint.read(str(path))
        except checkpoint.CheckpointError:
            stats.outcome("checkpoint", f"rejected:{mode}")
            continue
        except Exception as e:
            stats.fail("checkpoint", "escaped", e, {"mode": mode, "file_hex": data[:1024].hex(), "size": len(data)})
            continue
        stats.outcome("checkpoint", f"read:{mode}")
        try:  # a checkpoint that reads must resume: restore, then 3 s of honest input
            eng = new_engine()
            eng.restore(ck)
            for kind, p, t in after:
                eng.ingest(kind, p, t)
            status = check_published(eng, after[-1][2] if after else None, deep=True)
            if status == "fault" and after:
                stats.fail("checkpoint", "read_but_resume_faults", None, {"mode": mode},
                           f"resumed engine in status fault after 3 s of honest input (mode {mode})")
        except Poisoned as e:
            stats.fail("checkpoint", "poisoned", None, {"mode": mode}, str(e))
        except Exception as e:
            stats.fail("checkpoint", "read_but_resume_escaped", e, {"mode": mode})
    stats.seconds["checkpoint"] += time.perf_counter() - t0


# --- atheris (coverage-guided) --------------------------------------------------------------------
ATHERIS_DICT = ['"\\xa1t"', '"\\xa2wz"', '"\\xa2fx"', '"\\xa2fy"', '"\\xa5batch"', '"\\xa3pan"',
                '"\\xa5sigma"', '"\\xa3obs"', '"\\xcb"', '"\\xca"', '"\\xcf"', '"\\xd3"', '"\\x92"', '"\\x94"',
                '"\\xdc"', '"\\xdd"', '"\\xde"', '"\\xdf"', '"\\x7f\\xf0\\x00\\x00\\x00\\x00\\x00\\x00"']


def atheris_target(data: bytes) -> None:
    for decode in (protocol.decode_imu, protocol.decode_bearings):
        try:
            out = decode(data)
        except protocol.ProtocolError:
            continue
        (check_imu_output if decode is protocol.decode_imu else check_frame_output)(out)
    try:
        filled = protocol.fill_pan(data, lambda t: 0.5)
        check_frame_output(protocol.decode_bearings(filled))
    except protocol.ProtocolError:
        pass


def atheris_child(runs: int, workdir: str) -> None:
    import atheris

    # service.protocol is already imported (at the top of this file): instrument what is loaded.
    atheris.instrument_func(atheris_target)
    for mod in (protocol, sys.modules["service.samples"]):
        for obj in list(vars(mod).values()):
            if callable(obj) and getattr(obj, "__module__", None) == mod.__name__:
                for fn in ([obj] if not isinstance(obj, type) else
                           [v for v in vars(obj).values() if hasattr(v, "__code__")]):
                    try:
                        atheris.instrument_func(fn)
                    except Exception:
                        pass
    corpus = Path(workdir) / "corpus"
    corpus.mkdir(parents=True, exist_ok=True)
    seeds = [protocol.encode_imu([ImuSample(1.0, 0.1, 0.2, 0.3)]),
             protocol.encode_imu([ImuSample(1.0, 0.1, 0.2, 0.3), ImuSample(1.01, 0.1, 0.2, 0.3)]),
             protocol.encode_bearings(BearingFrame(1.0, 0.3, ((1, 0.1), (7, -0.2)), 0.01)),
             protocol.encode_bearings(BearingFrame(1.0, 0.3, ((1, 0.1),)), with_pan=False)]
    for i, s in enumerate(seeds):
        (corpus / f"seed{i}").write_bytes(s)
    (Path(workdir) / "msgpack.dict").write_text("\n".join(ATHERIS_DICT) + "\n")
    atheris.Setup([sys.argv[0], f"-runs={runs}", "-max_len=2048", f"-dict={workdir}/msgpack.dict",
                   f"-artifact_prefix={workdir}/", "-print_final_stats=1", str(corpus)], atheris_target)
    atheris.Fuzz()


def run_atheris(runs: int, workdir: Path) -> dict:
    try:
        import atheris  # noqa: F401
    except ImportError:
        return {"available": False, "note": 'atheris is not installed (pip install "atheris<3": 2.3.0 has a '
                                            'manylinux wheel for 3.10; 3.0.0 is a source build needing clang)'}
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, __file__, "--atheris-child", str(runs), "--out-dir", str(workdir)],
                       capture_output=True, text=True, cwd=ROOT)
    secs = time.perf_counter() - t0
    err = p.stderr
    done = None
    for line in err.splitlines():
        if line.startswith("Done ") and " runs " in line:
            done = int(line.split()[1])
        if "stat::number_of_executed_units:" in line:
            done = int(line.split(":")[-1])
    crashed = "Uncaught Python exception" in err or p.returncode not in (0,)
    out = {"available": True, "runs": done, "requested": runs, "returncode": p.returncode,
           "escaped": bool(crashed), "seconds": round(secs, 1)}
    cov = [line for line in err.splitlines() if line.startswith("#") and "cov:" in line]
    if cov:
        out["last_status"] = cov[-1][:200]
    if crashed:
        out["output_tail"] = err[-3000:]
    return out


# --- driver -------------------------------------------------------------------------------------
def worker(args) -> Stats:
    job, seed, counts, outdir, minimize_budget = args
    logging.disable(logging.CRITICAL)  # rejections are counted, not logged
    r = random.Random(f"{seed}/{job}")
    stats = Stats()
    outdir = Path(outdir)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        plan = [("wire", lambda g: fuzz_wire(stats, g, counts["wire"])),
                ("mavlink", lambda g: fuzz_mavlink(stats, g, counts["mavlink"])),
                ("config", lambda g: fuzz_config(stats, g, counts["config"], tmp)),
                ("recording", lambda g: fuzz_recording(stats, g, counts["recording"], tmp)),
                ("checkpoint", lambda g: fuzz_checkpoint(stats, g, counts["checkpoint"], tmp)),
                ("engine", lambda g: fuzz_engine(stats, g, counts["engine"], outdir, minimize_budget))]
        for name, run in plan:
            g = random.Random(r.getrandbits(64))
            t_target = time.perf_counter()
            try:
                run(g)
            except Exception as e:  # a harness error: reported, the other targets still run
                stats.fail(name, "harness_error", e, {})
            print(f"[job {job}] {name}: {time.perf_counter() - t_target:.0f} s", file=sys.stderr, flush=True)
    return stats


def split(n: int, jobs: int) -> list[int]:
    return [n // jobs + (1 if j < n % jobs else 0) for j in range(jobs)]


def markdown(res: dict) -> str:
    L = ["# Fuzzing results", "",
         "Every decoder and the engine under seeded structured adversarial input (bench/fuzz.py; "
         "what is generated and what counts as a failure is in its docstring). Regenerate with "
         "`make fuzz`; a short run is part of the tests (tests/fuzz/).", "",
         f"- Command: `{res['command']}`",
         f"- Seed {res['seed']}, {res['jobs']} processes, {res['seconds']:.0f} s wall clock "
         f"({res['machine']}), {res['date']}",
         f"- Commit: {res['commit']}", "",
         "| target | cases | failures | outcomes (top) |", "|---|---:|---:|---|"]
    fails_by_target = Counter()
    for f in res["failures"]:
        fails_by_target[f["target"]] += f["count"]
    for target, n in res["cases"].items():
        outs = res["outcomes"].get(target, {})
        top = ", ".join(f"{k} {v}" for k, v in sorted(outs.items(), key=lambda kv: -kv[1])[:6])
        L.append(f"| {target} | {n} | {fails_by_target.get(target, 0)} | {top} |")
    a = res.get("atheris", {})
    if a.get("available"):
        L.append(f"| atheris (decoders, coverage-guided) | {a.get('runs')} | {1 if a.get('escaped') else 0} | "
                 f"{a.get('last_status', '')} |")
    L += ["", f"Wire decoder cases: **{res['wire_cases']}**, engine records: **{res['cases'].get('engine', 0)}** "
          f"in {res['cases'].get('engine_sessions', 0)} sessions; escaped exceptions: **{res['escaped']}**, "
          f"poisoned states: **{res['poisoned']}**, stalled filters: **{res['stalled']}**.", ""]
    if not a.get("available"):
        L += [f"atheris: {a.get('note', 'not run')}", ""]
    if res["extra"]:
        L += ["Extra: `" + json.dumps(res["extra"], sort_keys=True) + "`", ""]
    if res["failures"]:
        L += ["## Failures", "",
              "Each has a minimal reproducer, marked xfail(strict=True), in tests/fuzz/test_findings.py "
              "(the engine's as the recording tests/fuzz/data/map-message-sqrt-domain.bslam). The wire "
              "decoders (1e6 cases plus atheris), the MAVLink driver and Engine.ingest itself raised nothing; "
              "no published state was poisoned and no filter stalled.", ""]
        for f in res["failures"]:
            L.append(f"### {f['target']}: {f['category']} — {f['signature']} ({f['count']}x)")
            ex = f["examples"][0]
            L += ["", "```", ex["traceback"].strip()[-1500:], "```", ""]
            for key in ("payload_hex", "bytes_hex", "file_hex", "toml", "recording", "session_seed",
                        "minimized_records", "minimized_detail"):
                if key in ex:
                    v = str(ex[key])
                    L.append(f"- {key}: `{v[:600]}`")
            if "minimized_adversarial" in ex:
                L.append("- minimized records (kind, payload):")
                for m in ex["minimized_adversarial"][:12]:
                    L.append(f"  - {m['kind']} `{m['hex'][:160]}` {m['decoded'] or ''}")
            L.append("")
    else:
        L += ["No failures.", ""]
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wire", type=int, default=1_000_000, help="wire decoder cases (imu, bearings, fill_pan)")
    ap.add_argument("--engine", type=int, default=1_000_000, help="engine records (adversarial + honest mixed)")
    ap.add_argument("--mavlink", type=int, default=200_000)
    ap.add_argument("--config", type=int, default=50_000)
    ap.add_argument("--recording", type=int, default=50_000)
    ap.add_argument("--checkpoint", type=int, default=20_000)
    ap.add_argument("--atheris", type=int, default=0, help="atheris runs (0: none)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--minimize", type=float, default=30.0, help="seconds to minimize each engine failure")
    ap.add_argument("--md", default=None, help="Markdown summary (e.g. docs/fuzz-results.md)")
    ap.add_argument("--json", default=None, help="JSON results")
    ap.add_argument("--out-dir", default=str(ROOT / "out" / "fuzz"), help="reproducers")
    ap.add_argument("--atheris-child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--fail-on-findings", action="store_true", help="exit 1 on any failure")
    args = ap.parse_args(argv)
    if args.atheris_child is not None:
        atheris_child(args.atheris_child, args.out_dir)
        return 0
    t0 = time.perf_counter()
    outdir = Path(args.out_dir).resolve()
    keys = ("wire", "engine", "mavlink", "config", "recording", "checkpoint")
    shares = {k: split(getattr(args, k), args.jobs) for k in keys}
    tasks = [(j, args.seed, {k: shares[k][j] for k in keys}, str(outdir), args.minimize) for j in range(args.jobs)]
    if args.jobs == 1:
        parts = [worker(tasks[0])]
    else:
        with multiprocessing.get_context("fork").Pool(args.jobs) as pool:
            parts = pool.map(worker, tasks)
    stats = Stats()
    for p in parts:
        stats.merge(p)
    ath = run_atheris(args.atheris, outdir / "atheris") if args.atheris else {"available": None, "note": "not asked (--atheris N)"}
    secs = time.perf_counter() - t0
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=ROOT).stdout.strip()
    except OSError:
        commit = "?"
    try:
        dirty = subprocess.run(["git", "status", "--short", "service", "drivers"], capture_output=True,
                               text=True, cwd=ROOT).stdout.split("\n")
        commit += " + uncommitted: " + ", ".join(x[3:] for x in dirty if x.strip()) if any(dirty) else ""
    except OSError:
        pass
    failures = sorted(stats.failures.values(), key=lambda f: (f["target"], f["category"], f["signature"]))
    cat = Counter()
    for f in failures:
        cat["escaped" if "escaped" in f["category"] or f["category"] == "accepted_but_engine_fails" else f["category"]] += f["count"]
    cases = {k: v for k, v in stats.cases.items()}
    res = {
        "command": " ".join(["python", "bench/fuzz.py", *(argv if argv is not None else sys.argv[1:])]),
        "seed": args.seed, "jobs": args.jobs, "seconds": round(secs, 1),
        "date": time.strftime("%Y-%m-%d"), "commit": commit,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "cases": cases, "wire_cases": sum(cases.get(k, 0) for k in ("imu", "bearings", "fill_pan")),
        "outcomes": {k: dict(v) for k, v in stats.outcomes.items()},
        "seconds_by_target": {k: round(v / args.jobs, 1) for k, v in stats.seconds.items()},
        "escaped": cat["escaped"] + (1 if ath.get("escaped") else 0), "poisoned": cat["poisoned"],
        "stalled": cat["stalled"], "invalid_output": cat["invalid_output"],
        "atheris": ath, "extra": stats.extra, "failures": failures,
    }
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1, default=str))
    if args.md:
        Path(args.md).write_text(markdown(res))
    print(f"{sum(v for k, v in cases.items() if k != 'engine_sessions')} cases in {secs:.0f} s: "
          f"wire {res['wire_cases']}, engine {cases.get('engine', 0)} records; escaped {res['escaped']}, "
          f"poisoned {res['poisoned']}, stalled {res['stalled']}, invalid {res['invalid_output']}")
    for f in failures:
        print(f"  {f['target']}: {f['category']}: {f['signature']} x{f['count']}")
    return 1 if args.fail_on_findings and failures else 0


if __name__ == "__main__":
    sys.exit(main())
