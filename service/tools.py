"""The tools around the service: sim, echo, record, replay, health."""
from __future__ import annotations

import asyncio
import json
import math
import sys
import time

from . import protocol
from .protocol import Keys
from .recording import Recorder, read
from .session import open_session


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


def record(path: str, keys: Keys, zenoh_cfg: dict, duration: float | None) -> int:
    """Record every input on the wire (IMU and bearings keys), in arrival order."""
    from drivers.base import Inbox

    session = open_session(zenoh_cfg)
    inbox = Inbox()
    subs = [
        session.declare_subscriber(keys.imu, lambda s: inbox.put(("imu", s.payload.to_bytes()))),
        session.declare_subscriber(keys.bearings, lambda s: inbox.put(("bearings", s.payload.to_bytes()))),
    ]
    rec = Recorder(path, {"keys": [keys.prefix, keys.vehicle], "source": "wire"})
    end = None if duration is None else time.monotonic() + duration
    try:
        while end is None or time.monotonic() < end:
            for kind, payload in inbox.drain():
                rec.write(kind, payload)
            time.sleep(0.01)
    except KeyboardInterrupt:
        pass
    finally:
        for kind, payload in inbox.drain():
            rec.write(kind, payload)
        for s in subs:
            s.undeclare()
        session.close()
        rec.close()
    print(f"recorded {rec.count} inputs to {path}", file=sys.stderr)
    return 0


def replay(path: str, cfg, out: str | None) -> dict:
    """Run the estimator on a recording as fast as it goes; the outputs depend only on it.

    Writes (``out``) the state message after every input and the final map, msgpack-packed.
    """
    from .engine import Engine

    header, records = read(path)
    engine = Engine(cfg, log_interval=math.inf)
    f = open(out, "wb") if out else None
    n = 0
    try:
        for kind, payload in records:
            engine.ingest(kind, payload)
            n += 1
            if f:
                f.write(protocol.pack(engine.state_message()))
        engine.finish()
        final_state, final_map = engine.state_message(), engine.map_message()
        if f:
            f.write(protocol.pack(final_state))
            f.write(protocol.pack(final_map))
    finally:
        if f:
            f.close()
    return {"inputs": n, "state": final_state, "map": final_map, "rejected": dict(engine.rejected)}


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
