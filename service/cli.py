"""The ``bslam`` command: run | sim | echo | record | replay | convert | view | demo | config | health | dataset | eval."""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys

from drivers import IMU_SOURCES

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _overrides(args) -> dict:
    """Flags of ``bslam run`` as configuration overrides (text, parsed like env variables)."""
    o: dict = {}

    def put(section, key, value):
        if value is not None:
            o.setdefault(section, {})[key] = value

    put("zenoh", "listen", ",".join(args.listen) if args.listen else None)
    put("zenoh", "connect", ",".join(args.connect) if args.connect else None)
    put("zenoh", "vehicle", args.vehicle)
    put("zenoh", "prefix", args.prefix)
    put("zenoh", "config_file", args.zenoh_config)
    put("zenoh", "mode", args.mode)
    put("imu", "source", args.imu)
    put("mavlink", "url", args.mavlink)
    put("sim", "scenario", args.scenario)
    put("sim", "seed", None if args.seed is None else str(args.seed))
    put("sim", "speed", None if args.speed is None else str(args.speed))
    put("sim", "epoch", None if args.epoch is None else str(args.epoch))
    put("loop", "rate_hz", None if args.rate is None else str(args.rate))
    put("loop", "latency", None if args.latency is None else str(args.latency))
    put("initializer", "name", args.initializer)
    put("checkpoint", "path", getattr(args, "checkpoint", None))
    _put_sets(o, args.set)
    return o


def _put_sets(o: dict, items) -> None:
    for item in items or []:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot:
            raise SystemExit(f"--set {item!r}: expected SECTION.KEY=VALUE")
        o.setdefault(section, {})[name] = value


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML configuration file (see bslam config --print-defaults)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help=f"zenoh endpoint to listen on (default {DEFAULT_ENDPOINT}); repeatable")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="zenoh endpoint to connect to; repeatable")
    p.add_argument("--mode", choices=("peer", "client", "router"))
    p.add_argument("--zenoh-config", metavar="FILE", help="a full zenoh JSON5 configuration")
    p.add_argument("--vehicle", help="vehicle id (default v1)")
    p.add_argument("--prefix", help="key prefix (default bslam)")
    p.add_argument("--imu", choices=tuple(IMU_SOURCES), help="IMU source (default zenoh): "
                   + "; ".join(f"{k}: {what}" for k, (_, what) in IMU_SOURCES.items()))
    p.add_argument("--mavlink", metavar="URL", help="pymavlink connection string for --imu mavlink")
    p.add_argument("--scenario", help="simulator scenario for --imu sim")
    p.add_argument("--seed", type=int)
    p.add_argument("--speed", type=float)
    p.add_argument("--epoch", type=float)
    p.add_argument("--rate", type=float, help="tick rate (Hz)")
    p.add_argument("--latency", type=float, help="bearing latency accepted (s)")
    p.add_argument("--initializer", help="constrained, parallax-threshold, first-pair, inverse-depth")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="any configuration key")
    p.add_argument("--record", metavar="FILE.mcap", help="record every input and output, and the configuration, to FILE (MCAP, docs/recording.md)")


def _load_config(args, base: dict | None = None):
    from .config import ConfigError, load

    try:
        return load(args.config, overrides=_overrides(args), base=base)
    except ConfigError as e:
        raise SystemExit(f"bslam: configuration error: {e}") from None


def _config_flags(p: argparse.ArgumentParser) -> None:
    """The configuration flags of a tool that stores a configuration (record, convert)."""
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument("--initializer", help="constrained, parallax-threshold, first-pair, inverse-depth")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="any configuration key")


def _stored_config(args, keys=None):
    """The configuration a recording tool stores: defaults < file < environment < flags."""
    from .config import ConfigError, load

    over: dict = {}
    if keys is not None:
        over["zenoh"] = {"prefix": keys.prefix, "vehicle": keys.vehicle}
    if args.initializer:
        over.setdefault("initializer", {})["name"] = args.initializer
    _put_sets(over, args.set)
    try:
        return load(args.config, overrides=over)
    except ConfigError as e:
        raise SystemExit(f"bslam: configuration error: {e}") from None


def _need_mcap() -> None:
    try:
        import mcap  # noqa: F401
    except ImportError:
        from .recording import INSTALL_HINT

        raise SystemExit(f"bslam: {INSTALL_HINT}") from None


def _resume(cfg, wanted: bool):
    """``bslam run --resume``: the checkpoint, read and checked before anything starts, and the
    configuration to run with (the checkpoint's filter and initializer sections: the map was
    built with them). A missing file starts afresh; a bad one refuses to start."""
    if not wanted:
        return cfg, None
    from .checkpoint import CheckpointError, read
    from .config import ConfigError, ServiceConfig

    path = cfg.section("checkpoint")["path"]
    if not path:
        raise SystemExit("bslam: --resume needs a checkpoint file (--checkpoint FILE or checkpoint.path)")
    if not os.path.exists(path):
        logging.getLogger("bslam").warning("no checkpoint at %s: starting with an empty map", path)
        return cfg, None
    try:
        ck = read(path)
    except CheckpointError as e:
        logging.getLogger("bslam").error("cannot resume: %s", e)
        raise SystemExit(f"bslam: cannot resume from checkpoint {e} (move the file away to start afresh)") from None
    raw = {**cfg.raw, "filter": ck.config.raw["filter"], "initializer": ck.config.raw["initializer"]}
    if raw != cfg.raw:
        logging.getLogger("bslam").warning("the checkpoint's filter/initializer configuration differs from this one: using the checkpoint's")
    try:
        cfg = ServiceConfig.from_dict(raw)
    except ConfigError as e:
        raise SystemExit(f"bslam: cannot resume from checkpoint {path}: {e}") from None
    logging.getLogger("bslam").info("resuming from %s (t=%s, %d landmarks, written by %s)", path, ck.t,
                                    len(ck.landmark_ids), ck.package)
    return cfg, ck


def _default_connect() -> list[str]:
    """Where a tool finds the service: BSLAM_CONNECT, else BSLAM_LISTEN (a wildcard host becomes
    loopback, as inside the service's own container), else the default endpoint."""
    if os.environ.get("BSLAM_CONNECT"):
        return [e for e in os.environ["BSLAM_CONNECT"].split(",") if e]
    listen = [e for e in os.environ.get("BSLAM_LISTEN", "").split(",") if e]
    if listen:
        return [e.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for e in listen]
    return [DEFAULT_ENDPOINT]


def _tool_zenoh(args) -> dict:
    from .session import client_config

    cfg = client_config(args.connect or _default_connect(), getattr(args, "zenoh_config", None))
    if getattr(args, "listen", None):
        cfg["listen"] = args.listen
    return cfg


def _keys(args):
    from .protocol import Keys

    try:
        return Keys(args.prefix, args.vehicle)
    except ValueError as e:
        raise SystemExit(f"bslam: {e}") from None


def _add_tool_flags(p, listen=False):
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help=f"service endpoint (default {DEFAULT_ENDPOINT})")
    if listen:
        p.add_argument("--listen", action="append", metavar="ENDPOINT")
    p.add_argument("--vehicle", default=os.environ.get("BSLAM_VEHICLE", "v1"))
    p.add_argument("--prefix", default="bslam")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="zenoh JSON5 configuration with this tool's credentials (default $BSLAM_TOOL_ZENOH_CONFIG)")


#: glibc serves a freed large block's size from its heaps from then on (the dynamic mmap
#: threshold, up to 32 MB), and a heap keeps what it freed: the covariance-sized temporaries of
#: an update then stayed resident (317 MB at 1000 landmarks against 227 MB with the threshold
#: fixed, bench/perf_service.py). Fixed, blocks from 1 MiB up are mapped and given back on free.
MMAP_THRESHOLD = 1 << 20


def _tune_malloc() -> None:
    """Before the service allocates; ``MALLOC_MMAP_THRESHOLD_`` in the environment wins."""
    if "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return
    try:
        import ctypes

        ctypes.CDLL(None).mallopt(-3, MMAP_THRESHOLD)  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass


def main(argv: list[str] | None = None) -> int:
    # One BLAS thread: the second core belongs to the event loop and the other processes.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="bslam", description="bearing-only EKF-SLAM service and tools")
    parser.add_argument("--log-level", default=os.environ.get("BSLAM_LOG_LEVEL", "INFO"))
    sub = parser.add_subparsers(dest="command", required=True)

    p_run = sub.add_parser("run", help="run the estimator service")
    _add_run_flags(p_run)
    p_run.add_argument("--checkpoint", metavar="FILE", help="checkpoint the filter (the map) to FILE (checkpoint.path)")
    p_run.add_argument("--resume", action="store_true", help="restore the filter from the checkpoint file at start, if it exists (a corrupt or incompatible one: refused)")

    p_sim = sub.add_parser("sim", help="publish a simulated vehicle's IMU, camera and truth")
    _add_tool_flags(p_sim, listen=True)
    p_sim.add_argument("--scenario", default="webmap")
    p_sim.add_argument("--seed", type=int, default=0)
    p_sim.add_argument("--speed", type=float, default=1.0, help="simulated seconds per second")
    p_sim.add_argument("--epoch", type=float, default=0.0, help="clock value at simulated time 0 (s)")
    p_sim.add_argument("--no-imu", action="store_true", help="publish the camera (and truth) only")
    p_sim.add_argument("--no-camera", action="store_true", help="publish the IMU (and truth) only")
    p_sim.add_argument("--linger", type=float, default=2.0, help="keep answering truth queries (s)")
    p_sim.add_argument("--mavlink", metavar="URL", help="also be the autopilot: serve the IMU over MAVLink here (e.g. tcpin:127.0.0.1:5760); the zenoh IMU is then off")
    p_sim.add_argument("--mavlink-out", metavar="URL", help="and send MAVLink to this address too (e.g. udpout:127.0.0.1:14550)")

    p_echo = sub.add_parser("echo", help="print decoded messages on a key")
    p_echo.add_argument("key")
    _add_tool_flags(p_echo)
    p_echo.add_argument("--count", type=int)
    p_echo.add_argument("--raw", action="store_true", help="the message only, without its key")

    p_rec = sub.add_parser("record", help="record every input and output on the wire (MCAP)")
    p_rec.add_argument("file", metavar="FILE.mcap")
    _add_tool_flags(p_rec)
    p_rec.add_argument("--duration", type=float)
    _config_flags(p_rec)  # the configuration a replay of it runs with (stored in the file)

    p_rep = sub.add_parser("replay", help="run the estimator on a recording (MCAP or the old format), with the recorded configuration")
    p_rep.add_argument("file")
    _add_run_flags(p_rep)
    p_rep.add_argument("--out", help="write the state after every input and the final map (msgpack stream) to this file")
    p_rep.add_argument("--golden-out", metavar="FILE.json", help="write the replay's summary, every number exact (docs/recording.md)")
    p_rep.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                       help="progress bar on stderr (default: on a terminal; needs tqdm)")

    p_conv = sub.add_parser("convert", help="convert an old-format recording to MCAP")
    p_conv.add_argument("old")
    p_conv.add_argument("new", metavar="NEW.mcap")
    _config_flags(p_conv)  # the configuration it was recorded with, if known (the old format has none)

    p_view = sub.add_parser("view", help="live view of a running service in a web browser (the view extra)")
    _add_tool_flags(p_view)
    p_view.add_argument("--save", metavar="FILE.rrd", help="also save the stream as a Rerun recording")
    p_view.add_argument("--open", metavar="FILE.rrd", help="serve a saved recording instead (no zenoh)")
    p_view.add_argument("--web-port", type=int, default=9090, help="the viewer page's HTTP port (default 9090)")
    p_view.add_argument("--grpc-port", type=int, default=9876, help="the data's port (Rerun gRPC, default 9876)")
    p_view.add_argument("--bind", default="127.0.0.1", help="address the data is served on (default loopback)")
    p_view.add_argument("--duration", type=float, help="stop after this many wall seconds")

    p_demo = sub.add_parser("demo", help="service + simulator + live view, then plots")
    p_demo.add_argument("--scenario", default="webmap")
    p_demo.add_argument("--seed", type=int, default=0)
    p_demo.add_argument("--speed", type=float, default=8.0)
    p_demo.add_argument("--duration", type=float, help="stop after this many wall seconds")
    p_demo.add_argument("--port", type=int, default=0, help="loopback port (default: a free one)")
    p_demo.add_argument("--out", default="out/demo")
    p_demo.add_argument("--no-view", action="store_true", help="no live terminal view")
    p_demo.add_argument("--no-browser-view", action="store_true", help="do not start bslam view (the web view)")
    p_demo.add_argument("--web-port", type=int, default=9090, help="bslam view's page port (default 9090)")
    p_demo.add_argument("--grpc-port", type=int, default=9876, help="bslam view's data port (default 9876)")

    p_cfg = sub.add_parser("config", help="configuration")
    p_cfg.add_argument("--print-defaults", action="store_true")
    p_cfg.add_argument("--check", metavar="FILE", help="validate a configuration file")

    p_health = sub.add_parser("health", help="exit 0 if the service answers")
    _add_tool_flags(p_health)
    p_health.add_argument("--timeout", type=float, default=2.0)

    from sim.datasets import cli as dataset_cli
    from sim.evaluation import cli as eval_cli

    dataset_cli.add_arguments(sub.add_parser("dataset", help="run the filter on a real data set"))

    p_eval = sub.add_parser("eval", help="Monte Carlo evaluation of the initializers")
    eval_cli.add_arguments(p_eval)

    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")

    if args.command == "run":
        import asyncio

        from .loop import Service, install_signal_handlers

        _tune_malloc()
        if args.record:
            _need_mcap()
        cfg = _load_config(args)
        cfg, resume = _resume(cfg, args.resume)
        # Handed over, not kept: the read checkpoint holds a copy of the covariance.
        handover = [resume]
        del resume

        async def serve():
            stop = asyncio.Event()
            install_signal_handlers(stop)
            service = Service(cfg, record_path=args.record, resume=handover.pop())
            await service.run(stop)

        try:
            asyncio.run(serve())
        except (RuntimeError, OSError) as e:  # OSError: e.g. a --record file that cannot be created
            raise SystemExit(f"bslam: {e}") from None
        return 0
    if args.command == "sim":
        from .tools import run_sim

        return run_sim(_keys(args), _tool_zenoh(args), args.scenario, args.seed, args.speed, args.epoch,
                       not args.no_imu, not args.no_camera, args.linger, args.mavlink, args.mavlink_out)
    if args.command == "echo":
        from .tools import echo

        return echo(args.key, _tool_zenoh(args), args.count, args.raw)
    if args.command == "record":
        from .tools import record

        _need_mcap()
        keys = _keys(args)
        return record(args.file, keys, _tool_zenoh(args), args.duration, _stored_config(args, keys))
    if args.command == "replay":
        from .tools import recorded_config, replay

        try:
            base = recorded_config(args.file)  # flags, environment and file override it, with a warning each
            result = replay(args.file, _load_config(args, base), args.out, args.progress, args.golden_out)
        except (OSError, ValueError, RuntimeError) as e:
            raise SystemExit(f"bslam: replay: {e}") from None
        s = result["state"]
        print(json.dumps({"inputs": result["inputs"], "t": s["t"], "x": s["x"], "y": s["y"], "psi": s["psi"],
                          "landmarks": len(result["map"]["landmarks"]), "rejected": result["rejected"],
                          "initializer": result["initializer"], "matches_recorded_map": result["matches_recorded_map"]}))
        return 0
    if args.command == "convert":
        from .tools import convert

        _need_mcap()
        given = args.config or args.initializer or args.set
        try:
            return convert(args.old, args.new, _stored_config(args) if given else None)
        except (OSError, ValueError) as e:
            raise SystemExit(f"bslam: convert: {e}") from None
    if args.command == "view":
        from . import view

        if args.open:
            return view.open_recording(args.open, args.bind, args.web_port, args.grpc_port, args.duration)
        return view.run_view(_keys(args), _tool_zenoh(args), args.bind, args.web_port, args.grpc_port,
                             args.save, args.duration)
    if args.command == "demo":
        from .demo import run_demo

        return run_demo(args)
    if args.command == "config":
        from .config import ConfigError, defaults_toml, load

        if args.check:
            try:
                load(args.check, env={})
            except ConfigError as e:
                raise SystemExit(f"bslam: configuration error: {e}") from None
            print(f"{args.check}: ok")
            return 0
        print(defaults_toml())
        return 0
    if args.command == "health":
        from .tools import health

        return health(_keys(args), _tool_zenoh(args), args.timeout)
    if args.command == "dataset":
        return dataset_cli.main(args)
    if args.command == "eval":
        return eval_cli.main(args, "bslam " + " ".join(argv))
    return 2


if __name__ == "__main__":
    sys.exit(main())
