"""``bslam view``: a live view of a running service in a web browser (Rerun's web viewer, served
from this machine by rerun-sdk: the ``view`` extra). It subscribes to the service's outputs
and the simulator's truth over zenoh, turns them into Rerun entities (service/view_model.py)
and serves them; ``--save`` also writes them to a Rerun recording (``.rrd``) and ``--open``
serves a recorded one.

Two servers: the viewer's page (HTTP, ``--web-port``) and the data (Rerun's gRPC proxy,
``--grpc-port``, on ``--bind``, loopback by default). The page itself is rerun-sdk's static
viewer (rerun-sdk gives it no bind address: it listens on every interface); the data goes only
where ``--bind`` lets it.
"""
from __future__ import annotations

import asyncio
import logging
import sys
import time
import urllib.parse
from typing import Any

from . import protocol
from .protocol import Keys

log = logging.getLogger("bslam.view")

#: Output keys the view subscribes to (Keys attribute names; the leaf names of ViewModel.on).
LEAVES = ("state", "map", "status", "diagnostics", "truth")
#: Streams shown as their newest message per poll (``POLL_S``).
DECIMATED = ("state", "status", "truth")
POLL_S = 0.1
INSTALL_HINT = "the live view needs the view extra: pip install -e '.[view]' (rerun-sdk)"


def available() -> bool:
    try:
        from . import view_model  # noqa: F401  (imports rerun, quietly)
    except ImportError:
        return False
    return True


def viewer_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The address to open: the viewer's page, told where its data is."""
    data = f"rerun+http://{host}:{grpc_port}/proxy"
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(data, safe='')}"


class PortInUse(RuntimeError):
    pass


def _check_free(bind: str, port: int, flag: str) -> None:
    """rerun-sdk only logs a port it cannot listen on, then fails at the first flush: ask first."""
    import socket

    for host in {bind, "0.0.0.0"} if flag == "--web-port" else {bind}:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, port))
            except OSError as e:
                raise PortInUse(f"cannot listen on {host}:{port} ({flag}): {e.strerror}; choose another with {flag}") from None


def _serve(rec, bind: str, web_port: int, grpc_port: int, save: str | None, blueprint) -> str:
    import rerun as rr

    _check_free(bind, grpc_port, "--grpc-port")
    _check_free(bind, web_port, "--web-port")
    sinks: list[Any] = [rr.GrpcServerSink(bind_ip=bind, port=grpc_port)]
    if save:
        sinks.append(rr.FileSink(save))
    rr.set_sinks(*sinks, default_blueprint=blueprint, recording=rec)
    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=f"rerun+http://{host}:{grpc_port}/proxy")
    return viewer_url(web_port, grpc_port, host)


class LiveView:
    """Subscribes to one vehicle's outputs and logs them to a Rerun recording stream."""

    def __init__(self, session, keys: Keys, rec):
        from drivers.base import Inbox

        from .view_model import ViewModel

        self.session, self.keys, self.rec = session, keys, rec
        self.model = ViewModel()
        self.inbox = Inbox()
        self.subs = [
            session.declare_subscriber(getattr(keys, leaf), self._callback(leaf)) for leaf in LEAVES
        ]
        self.bad = 0  # messages that did not decode
        self._next_truth_query = 0.0
        self.truth_map = False

    def _callback(self, leaf):
        return lambda s: self.inbox.put((leaf, s.payload.to_bytes()))

    def start(self) -> None:
        from .view_model import log_all

        log_all(self.rec, self.model.static())

    def poll(self) -> int:
        """Log what arrived; ask the simulator for its true map until it answers."""
        from .view_model import log_all

        n = 0
        wall = time.monotonic()  # the arrival, to the poll interval: for the loop rate only
        batch = self.inbox.drain()
        # The fast streams (state at the tick rate, truth and frames at k times their rates in a
        # run at k times real time) only as their newest per poll: a browser fed every one falls
        # behind (on a software rasterizer, tens of seconds). Map and diagnostics: every one.
        newest = {leaf: i for i, (leaf, _) in enumerate(batch) if leaf in DECIMATED}
        for i, (leaf, payload) in enumerate(batch):
            if leaf in DECIMATED and newest[leaf] != i:
                continue
            try:
                msg = protocol.unpack(payload)
            except protocol.ProtocolError:
                self.bad += 1
                continue
            log_all(self.rec, self.model.on(leaf, msg, wall))
            n += 1
        now = time.monotonic()
        if not self.truth_map and now >= self._next_truth_query and self.model.counts["truth"]:
            self._next_truth_query = now + 2.0
            for reply in self.session.get(self.keys.truth_map, timeout=1.0):
                if reply.ok is not None:
                    try:
                        msg = protocol.unpack(reply.ok.payload.to_bytes())
                    except protocol.ProtocolError:
                        self.bad += 1
                        continue
                    log_all(self.rec, self.model.on("truth_map", msg))
                    self.truth_map = True
        return n

    def close(self) -> None:
        for s in self.subs:
            try:
                s.undeclare()
            except Exception:
                pass


def run_view(keys: Keys, zenoh_cfg: dict, bind: str = "127.0.0.1", web_port: int = 9090, grpc_port: int = 9876,
             save: str | None = None, duration: float | None = None, ready=None) -> int:
    """Serve the live view until SIGINT/SIGTERM (or ``duration`` wall seconds); ``ready``
    gets the address once the servers are up."""
    if not available():
        print(f"bslam view: {INSTALL_HINT}", file=sys.stderr)
        return 2
    import rerun as rr

    from .session import open_session
    from .view_model import blueprint

    rec = rr.RecordingStream("bearing-slam", recording_id=f"{keys.prefix}/{keys.vehicle}/{time.time():.0f}")
    try:
        url = _serve(rec, bind, web_port, grpc_port, save, blueprint())
    except PortInUse as e:
        print(f"bslam view: {e}", file=sys.stderr)
        return 1
    try:
        session = open_session(zenoh_cfg)
    except RuntimeError as e:
        print(f"bslam view: {e}", file=sys.stderr)
        return 1
    view = LiveView(session, keys, rec)
    view.start()
    print(f"bslam view: open {url}", flush=True)
    if save:
        print(f"bslam view: saving to {save}", flush=True)
    if ready:
        ready(url)

    async def main():
        from .loop import install_signal_handlers

        stop = asyncio.Event()
        install_signal_handlers(stop)
        end = None if duration is None else time.monotonic() + duration
        while not stop.is_set() and (end is None or time.monotonic() < end):
            view.poll()
            await asyncio.sleep(POLL_S)

    try:
        asyncio.run(main())
    finally:
        view.poll()
        view.close()
        session.close()
        rec.flush()
        rr.disconnect(recording=rec)  # closes the file sink: the .rrd is complete
    counts = ", ".join(f"{k} {v}" for k, v in view.model.counts.items())
    print(f"bslam view: shown {counts}; undecodable {view.bad}", file=sys.stderr)
    return 0


def open_recording(path: str, bind: str = "127.0.0.1", web_port: int = 9090, grpc_port: int = 9876,
                   duration: float | None = None) -> int:
    """Serve a saved ``.rrd`` in the web viewer until SIGINT/SIGTERM."""
    if not available():
        print(f"bslam view: {INSTALL_HINT}", file=sys.stderr)
        return 2
    import rerun as rr

    from .view_model import blueprint

    try:
        reader = rr.chunk.RrdReader(path)
        stream = reader.stream()
    except Exception as e:  # a missing or damaged file: say which
        print(f"bslam view: cannot read {path}: {e}", file=sys.stderr)
        return 1
    rec = rr.RecordingStream("bearing-slam", recording_id=f"file:{path}")
    try:
        url = _serve(rec, bind, web_port, grpc_port, None, blueprint())
    except PortInUse as e:
        print(f"bslam view: {e}", file=sys.stderr)
        return 1
    rr.send_chunks(stream, recording=rec)
    rec.flush()
    print(f"bslam view: {path}: open {url}", flush=True)

    async def main():
        from .loop import install_signal_handlers

        stop = asyncio.Event()
        install_signal_handlers(stop)
        end = None if duration is None else time.monotonic() + duration
        while not stop.is_set() and (end is None or time.monotonic() < end):
            await asyncio.sleep(0.1)

    asyncio.run(main())
    rr.disconnect(recording=rec)
    return 0
