"""The tools around the service: sim, echo, record, replay, health."""
from __future__ import annotations

import asyncio
import json
import logging
import math
import sys
import time

from . import protocol
from .protocol import Keys
from .recording import Recorder, open_recording
from .session import open_session

log = logging.getLogger("bslam")


def _jsonable(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, bytes):
        return obj.hex()
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_jsonable(v) for v in obj]
    return obj


def run_sim(keys: Keys, zenoh_cfg: dict, scenario: str, seed: int, speed: float, epoch: float,
            imu: bool, camera: bool, linger: float, mavlink: str | None = None,
            mavlink_out: str | None = None) -> int:
    """The simulated vehicle: IMU and camera on zenoh, or (``mavlink``) the IMU as an autopilot
    speaking MAVLink and the camera on zenoh, both on the host's Unix clock."""
    from sim.publishers import SimPublisher
    from sim.simulate import simulate

    run = simulate(scenario, seed)
    session = open_session(zenoh_cfg)
    vehicle = None
    if mavlink:
        from sim.mavlink_vehicle import MavlinkVehicle

        if speed != 1.0:
            raise SystemExit("bslam sim: --mavlink runs in real time (the autopilot clock is real time)")
        vehicle = MavlinkVehicle(run, listen=mavlink, udp_out=mavlink_out)
        imu = False  # the IMU goes over MAVLink; the camera's epoch follows the vehicle's start
    pub = SimPublisher(session, keys, run, speed, epoch, imu=imu, camera=camera)

    async def main():
        stop = asyncio.Event()
        from .loop import install_signal_handlers

        install_signal_handlers(stop)
        if vehicle is None:
            await pub.run_realtime(stop, linger=linger)
        else:
            from sim.mavlink_vehicle import run_with_camera

            await run_with_camera(vehicle, pub, stop)

    try:
        asyncio.run(main())
    finally:
        pub.close()
        if vehicle is not None:
            vehicle.close()
        session.close()
    print(f"sim {scenario} seed {seed}: sent {pub.sent}", file=sys.stderr)
    return 0


def echo(key: str, zenoh_cfg: dict, count: int | None, raw: bool) -> int:
    session = open_session(zenoh_cfg)
    from drivers.base import Inbox

    inbox = Inbox()
    sub = session.declare_subscriber(key, lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes())))
    n = 0
    try:
        while count is None or n < count:
            for k, payload in inbox.drain():
                try:
                    msg = protocol.unpack(payload)
                except protocol.ProtocolError as e:
                    msg = {"error": str(e), "bytes": len(payload)}
                out = {"key": k, "msg": msg} if not raw else msg
                print(json.dumps(_jsonable(out)), flush=True)
                n += 1
                if count is not None and n >= count:
                    break
            time.sleep(0.01)
    except KeyboardInterrupt:
        pass
    finally:
        sub.undeclare()
        session.close()
    return 0


def record(path: str, keys: Keys, zenoh_cfg: dict, duration: float | None, cfg) -> int:
    """Record every input and output on the wire (one channel per key), in arrival order, with
    ``cfg`` (the configuration a replay of it should run with) as its metadata."""
    from drivers.base import Inbox

    from .outputs import PUBLISHED
    from .recording import topic_of
    from .sensors import SENSORS

    recorder = Recorder(path, keys, cfg.raw, "wire")  # first: a file that cannot be written fails before zenoh opens
    session = open_session(zenoh_cfg)
    inbox = Inbox()
    roles = {**{s.kind: "input" for s in SENSORS}, **{k: "output" for k in PUBLISHED}}
    subs = [session.declare_subscriber(topic_of(keys, kind, role), (lambda kind: lambda s: inbox.put((kind, s.payload.to_bytes())))(kind))
            for kind, role in roles.items()]
    print(f"recording {keys.input('*')} to {path}", file=sys.stderr, flush=True)

    def drain():
        for kind, payload in inbox.drain():
            if roles[kind] == "input":
                recorder.write(kind, payload)
            else:
                recorder.write_output(kind, payload)

    end = None if duration is None else time.monotonic() + duration
    try:
        while end is None or time.monotonic() < end:
            drain()
            time.sleep(0.01)
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            s.undeclare()
        drain()
        session.close()
        recorder.close()
    print(f"recorded {recorder.count} inputs and {sum(recorder.counts.values()) - recorder.count} outputs to {path}",
          file=sys.stderr)
    return 0


def recorded_config(path: str) -> dict | None:
    """The configuration a recording was made with, as this version reads it (unknown keys
    dropped, missing ones at their defaults, each said on the log); None in an old-format file."""
    from .config import adopt

    rec = open_recording(path)
    if rec.config is None:
        return None
    cfg, notes = adopt(rec.config)
    for note in notes:
        log.info("replay: %s", note)
    return cfg


def _replay_config(rec, cfg):
    """The recording's configuration, or ``cfg``; every key where ``cfg`` differs from the
    recorded one is warned about by name (a replay is exact only with the recorded values)."""
    from .config import ServiceConfig, adopt, differences, load

    if rec.config is None:
        if cfg is None:
            cfg = load(env={})
        log.warning("replay: %s holds no configuration (old format): running with the current one", rec.path)
        return cfg
    recorded, _ = adopt(rec.config)
    if cfg is None:
        return ServiceConfig.from_dict(recorded)
    for key, was, now in differences(recorded, cfg.raw):
        log.warning("replay: %s overridden: recorded %s, replaying with %s", key, json.dumps(was), json.dumps(now))
    return cfg


def _progress(total: int | None, enabled: bool | None):
    """A progress bar on stderr (tqdm, from the eval extra) if asked, or by default on a
    terminal; nothing if tqdm is not installed."""
    if enabled is False or (enabled is None and not sys.stderr.isatty()):
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        if enabled:
            log.warning("replay: no progress bar: tqdm is not installed (pip install 'bearing-slam[eval]')")
        return None
    return tqdm(total=total, unit=" inputs", desc="replay", file=sys.stderr, mininterval=0.5)


def replay(path: str, cfg=None, out: str | None = None, progress: bool | None = False,
           golden_out: str | None = None) -> dict:
    """Run the estimator on a recording as fast as it goes; the outputs depend only on it.

    ``cfg``: None runs with the recorded configuration; another one is used as given, with a
    warning per key that differs from the recorded. Writes (``out``) the state message after
    every input and the final map, msgpack-packed; ``golden_out``: the summary that
    tests/service/test_golden_replay.py compares (docs/recording.md).
    """
    import hashlib

    from .engine import Engine

    rec = open_recording(path)
    cfg = _replay_config(rec, cfg)
    if rec.meta.get("resumed_from_checkpoint") == "True":
        log.warning("replay: the recorded run resumed from a checkpoint; a replay starts from an empty map and differs")
    engine = Engine(cfg, log_interval=math.inf)
    trace = hashlib.sha256() if golden_out else None
    f = open(out, "wb") if out else None
    bar = _progress(rec.total_inputs, progress)
    n = 0
    try:
        for kind, payload in rec.inputs():
            engine.ingest(kind, payload)
            engine.take_results()  # as the live loop does each tick (the NIS statistics)
            n += 1
            if f or trace:
                b = protocol.pack(engine.state_message())
                if f:
                    f.write(b)
                if trace:
                    trace.update(b)
            if bar is not None and n % 1000 == 0:
                bar.update(1000)
        engine.finish()
        engine.take_results()
        final_state, final_map = engine.state_message(), engine.map_message()
        if f:
            f.write(protocol.pack(final_state))
            f.write(protocol.pack(final_map))
    finally:
        if f:
            f.close()
        if bar is not None:
            bar.update(n % 1000)
            bar.close()
    result = {"inputs": n, "state": final_state, "map": final_map, "rejected": dict(engine.rejected),
              "initializer": cfg.section("initializer")["name"], "truncated": rec.truncated,
              "matches_recorded_map": _matches_recorded_map(rec, final_map)}
    if golden_out and trace is not None:
        from pathlib import Path

        Path(golden_out).write_text(golden_text(engine, result, trace.hexdigest(), Path(path).name))
    return result


def _matches_recorded_map(rec, final_map: dict) -> bool | None:
    """Is the replay's final map the one the recorded run published last (at its clean stop,
    after the same final fuse)? None when the recording holds no map."""
    last = rec.last_output("map")
    if last is None:
        return None
    try:
        recorded = protocol.unpack(last)
    except protocol.ProtocolError:
        return False
    same = all(recorded.get(k) == final_map[k] for k in ("t", "landmarks", "initializing"))
    if not same:
        log.warning("replay: the final map differs from the one the recorded run published last")
    return same


def golden_text(engine, result: dict, trace_sha256: str, name: str) -> str:
    """What a replay computed, every number with all its digits (repr: exact), one value or row
    a line so that a changed number shows as a changed line in review."""
    st = engine.filt.state
    x, P = st.x, st.P
    layout = [[str(k), st.block(k).offset, st.block(k).size] for k in st.keys()]
    diag = engine.diagnostics({}, {})
    counters = {k: v for k, v in diag.items() if k not in ("loop", "inputs", "v")}
    doc = {
        "format": "bslam-golden-replay",
        "version": 1,
        "recording": name,
        "inputs": result["inputs"],
        "state_after_each_input_sha256": trace_sha256,
        "final_state": result["state"],
        "state_x": [float(v) for v in x],
        "state_P_diagonal": [float(v) for v in P.diagonal()],
        "state_layout": layout,
        "landmarks [id, x, y, sxx, sxy, syy]": result["map"]["landmarks"],
        "initializing [id, sightings, x, y]": result["map"]["initializing"],
        "counters": counters,
    }
    return _lines(_jsonable_exact(doc), 0) + "\n"


def _jsonable_exact(obj):
    """JSON values; non-finite floats as the strings "nan", "inf", "-inf" (JSON has none)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return repr(obj)
    if isinstance(obj, dict):
        return {str(k): _jsonable_exact(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable_exact(v) for v in obj]
    return obj


def _lines(obj, depth: int) -> str:
    """Maps one key a line; lists of scalars one value a line; lists of lists one row a line."""
    pad, inner = " " * depth, " " * (depth + 1)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{inner}{json.dumps(k)}: {_lines(v, depth + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, list) and obj and all(isinstance(v, (list, dict)) for v in obj):
        return "[\n" + ",\n".join(inner + json.dumps(v) for v in obj) + "\n" + pad + "]"
    if isinstance(obj, list) and len(obj) > 1:
        return "[\n" + ",\n".join(inner + json.dumps(v) for v in obj) + "\n" + pad + "]"
    return json.dumps(obj)


def convert(src: str, dst: str, cfg=None) -> int:
    from .recording import convert as convert_recording

    n = convert_recording(src, dst, None if cfg is None else cfg.raw)
    print(f"{src}: {n} inputs written to {dst}" + ("" if cfg else " (no configuration: the old format holds none)"),
          file=sys.stderr)
    return 0


#: Statuses a health probe reports as unhealthy: the estimate is broken, or no longer current.
UNHEALTHY = ("fault", "stale")


def health(keys: Keys, zenoh_cfg: dict, timeout: float) -> int:
    """Exit 0 if the service answers a query for its state and that state is neither broken
    (``fault``) nor frozen (``stale``); 1 otherwise, with the reason and the flags."""
    try:
        session = open_session(zenoh_cfg)
    except RuntimeError as e:
        print(e, file=sys.stderr)
        return 1
    try:
        for reply in session.get(keys.state, timeout=timeout):
            if reply.ok is not None:
                msg = protocol.unpack(reply.ok.payload.to_bytes())
                status, flags = msg.get("status"), ",".join(msg.get("flags") or []) or "-"
                if status in UNHEALTHY:
                    print(f"unhealthy: {status} t={msg.get('t')} age={msg.get('age')} flags={flags}", file=sys.stderr)
                    return 1
                print(f"ok: {status} t={msg.get('t')} flags={flags}")
                return 0
        print("no answer from the service", file=sys.stderr)
        return 1
    finally:
        session.close()
