"""Recordings: every input record exactly as it arrived, in arrival order, with the configuration
that ran on it; written as MCAP, read back from MCAP or from the old msgpack stream.

MCAP (docs/recording.md): one channel per zenoh key (topic = the key), message encoding
``msgpack``, a JSON schema per channel; the payloads are the received bytes, untouched (rejected
ones too: a replay must reject them the same way). ``log_time`` is the wall clock when the
recorder took the record, forced strictly increasing, so log-time order is arrival order;
``sequence`` counts the records of the file. Metadata ``bslam`` says who wrote it (package version,
git revision, source); metadata ``config`` holds the full effective configuration, one JSON value
per section, whatever the sections are.

The old format (version 1): a msgpack stream, a header map ``{"format": "bslam-record",
"version": 1, ...}`` then one ``[kind, payload]`` array per input. It is read, never written;
``bslam convert`` turns it into MCAP.
"""
from __future__ import annotations

import json
import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

import msgpack

from .buildinfo import git_revision, package_version

log = logging.getLogger("bslam")

FORMAT = "bslam-record"  # the old format's header, and the ``format`` of the MCAP metadata
VERSION = 2  # 1: the old msgpack stream; 2: MCAP
MCAP_MAGIC = b"\x89MCAP0\r\n"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
#: Chunks are closed at least this often (wall clock): what a crash (kill -9) can lose.
FLUSH_INTERVAL = 1.0
INSTALL_HINT = "MCAP recordings need the mcap package: pip install 'bearing-slam[mcap]'"


# --- the schemas of the payloads, JSON Schema draft 7 (docs/protocol.md is the reference) ---------
def _num(unit: str) -> dict:
    return {"type": "number", "description": unit}


_NULLABLE_T = {"type": ["number", "null"], "description": "s, the vehicle clock (null before the first IMU sample)"}
_IMU_ROW = {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4,
            "description": "[t s, wz rad/s, fx m/s^2, fy m/s^2]"}

SCHEMAS: dict[str, dict] = {
    "imu": {
        "title": "bslam.imu", "description": "one IMU sample or a batch of them",
        "oneOf": [
            {"type": "object", "required": ["t", "wz", "fx", "fy"],
             "properties": {"t": _num("s"), "wz": _num("rad/s"), "fx": _num("m/s^2"), "fy": _num("m/s^2")}},
            {"type": "object", "required": ["batch"],
             "properties": {"batch": {"type": "array", "items": _IMU_ROW, "minItems": 1, "maxItems": 1000}}},
        ],
    },
    "bearings": {
        "title": "bslam.bearings", "description": "one camera frame of bearings",
        "type": "object", "required": ["t", "obs"],
        "properties": {
            "t": _num("s"), "pan": _num("rad, camera azimuth from body x, counter-clockwise"),
            "sigma": _num("rad, bearing noise of this frame"),
            "obs": {"type": "array", "maxItems": 1024,
                    "items": {"type": "array", "minItems": 2, "maxItems": 3,
                              "items": [{"type": "integer", "minimum": 0}, _num("rad from the optical axis"),
                                        {"type": "number", "exclusiveMinimum": 0, "description": "m, range (optional)"}]}},
        },
    },
    "odometry": {
        "title": "bslam.odometry", "description": "wheel odometry over the interval ending at t",
        "type": "object", "required": ["t", "v", "wz"],
        "properties": {"t": _num("s"), "v": _num("m/s, forward speed"), "wz": _num("rad/s, yaw rate")},
    },
    "state": {
        "title": "bslam.state", "type": "object",
        "required": ["v", "t", "seq", "psi", "vx", "vy", "x", "y", "cov", "status", "health", "flags", "age"],
        "properties": {
            "v": {"type": "integer"}, "t": _NULLABLE_T, "seq": {"type": "integer"},
            "psi": _num("rad"), "vx": _num("m/s"), "vy": _num("m/s"), "x": _num("m"), "y": _num("m"),
            "cov": {"type": "array", "items": {"type": "number"}, "minItems": 25, "maxItems": 25,
                    "description": "5x5 row-major, order [psi, vx, vy, x, y]"},
            "status": {"type": "string"}, "health": {"type": "integer"},
            "flags": {"type": "array", "items": {"type": "string"}},
            "age": {"type": ["number", "null"], "description": "s since the last accepted IMU sample"},
        },
    },
    "map": {
        "title": "bslam.map", "type": "object", "required": ["v", "t", "seq", "landmarks", "initializing"],
        "properties": {
            "v": {"type": "integer"}, "t": _NULLABLE_T, "seq": {"type": "integer"},
            "landmarks": {"type": "array", "description": "[id, x m, y m, sxx, sxy, syy m^2]",
                          "items": {"type": "array", "minItems": 6, "maxItems": 6}},
            "initializing": {"type": "array", "description": "[id, sightings, x m | null, y m | null]",
                             "items": {"type": "array", "minItems": 4, "maxItems": 4}},
        },
    },
    "status": {
        "title": "bslam.status", "type": "object", "required": ["v", "t", "fields", "records"],
        "properties": {
            "v": {"type": "integer"}, "t": _NULLABLE_T,
            "pan": {"type": ["number", "null"], "description": "rad, the frame's pan (null: not a frame)"},
            "fields": {"type": "array", "items": {"type": "string"}},
            "records": {"type": "array", "items": {"type": "array", "minItems": 8, "maxItems": 9},
                        "description": "[id, kind, innovation, variance, nis, test_ratio, fused, reason, bearing] "
                                       "(bearing since the view; older files have 8)"},
        },
    },
    "diagnostics": {
        "title": "bslam.diagnostics", "type": "object", "required": ["v", "t", "status"],
        "description": "loop, inputs, counters by reason, NIS statistics (docs/protocol.md)",
        "properties": {"v": {"type": "integer"}, "t": _NULLABLE_T, "status": {"type": "string"}},
    },
}


JSON_SCHEMA_DRAFT = "http://json-schema.org/draft-07/schema#"


def schema_for(kind: str) -> dict:
    """A kind without a schema of its own (a sensor added later) gets an open one."""
    schema = SCHEMAS.get(kind) or {"title": f"bslam.{kind}", "description": "msgpack payload"}
    return {"$schema": JSON_SCHEMA_DRAFT, **schema}


def _mcap():
    try:
        from mcap import reader, writer
    except ImportError:
        raise RuntimeError(INSTALL_HINT) from None
    return reader, writer


# --- writing ---------------------------------------------------------------------------------
def topic_of(keys, kind: str, role: str) -> str:
    """The zenoh key of a kind: an input's (service/sensors.py), or a published one's."""
    return keys.input(kind) if role == "input" else getattr(keys, kind)


class Recorder:
    """Writes a recording as MCAP. ``write`` takes an input record, ``write_output`` an output
    message's payload; both in the order they happened, each on its kind's key of ``keys``."""

    def __init__(self, path: str | Path, keys, config: dict | None, source: str, meta: dict | None = None):
        _, mcap_writer = _mcap()
        try:
            import zstandard  # noqa: F401  (mcap's optional chunk compression)

            compression = mcap_writer.CompressionType.ZSTD
        except ImportError:
            compression = mcap_writer.CompressionType.NONE
        self._f: BinaryIO = open(path, "wb")
        self._w = mcap_writer.Writer(self._f, compression=compression)
        self._w.start(profile="", library=f"bearing-slam {package_version()}")
        info = {"format": FORMAT, "version": str(VERSION), "package_version": package_version(),
                "git_revision": git_revision(), "source": source, "created_unix": f"{time.time():.3f}"}
        self._w.add_metadata("bslam", {**info, **{k: str(v) for k, v in (meta or {}).items()}})
        if config is not None:
            self._w.add_metadata("config", {section: json.dumps(value, sort_keys=True, default=str)
                                            for section, value in config.items()})
        self._keys = keys
        self._channels: dict[tuple[str, str], tuple[int, str]] = {}  # (kind, role) -> (id, topic)
        self._last_ns = 0
        self._last_flush = time.monotonic()
        self.count = 0  # input records
        self.counts: Counter[str] = Counter()  # messages per topic
        self._closed = False
        self.failed: str | None = None

    def _channel(self, kind: str, role: str) -> tuple[int, str]:
        found = self._channels.get((kind, role))
        if found is None:
            schema = schema_for(kind)
            sid = self._w.register_schema(schema["title"], SCHEMA_ENCODING, json.dumps(schema).encode())
            topic = topic_of(self._keys, kind, role)
            found = self._w.register_channel(topic, MESSAGE_ENCODING, sid, {"kind": kind, "role": role}), topic
            self._channels[(kind, role)] = found
        return found

    def _add(self, kind: str, payload: bytes, role: str) -> bool:
        if self.failed:
            return False
        try:
            self._add_message(kind, payload, role)
            return True
        except (OSError, ValueError) as e:  # a full disk stops the recording, never the caller
            self._fail(e)
            return False

    def _fail(self, e: Exception) -> None:
        self.failed = f"{type(e).__name__}: {e}"
        log.error("recording stopped after %d messages: %s", sum(self.counts.values()), self.failed)

    def _add_message(self, kind: str, payload: bytes, role: str) -> None:
        now = time.time_ns()
        self._last_ns = ns = max(now, self._last_ns + 1)  # strictly increasing: log order = arrival order
        seq = sum(self.counts.values())
        cid, topic = self._channel(kind, role)
        self._w.add_message(cid, log_time=ns, data=bytes(payload), publish_time=ns, sequence=seq & 0xFFFFFFFF)
        self.counts[topic] += 1
        if time.monotonic() - self._last_flush >= FLUSH_INTERVAL:
            self._last_flush = time.monotonic()
            self._w.flush()  # closes the chunk: a crash loses at most this interval

    def write(self, kind: str, payload: bytes) -> None:
        self.count += self._add(kind, payload, "input")

    def write_output(self, kind: str, payload: bytes) -> None:
        self._add(kind, payload, "output")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if not self.failed:
                self._w.finish()
        except (OSError, ValueError) as e:
            self._fail(e)
        finally:
            try:
                self._f.close()
            except OSError as e:  # the last buffered bytes could not be written
                if not self.failed:
                    self._fail(e)


# --- reading ---------------------------------------------------------------------------------
@dataclass
class Recording:
    """An opened recording: what wrote it (``meta``), the configuration it ran with (``config``,
    None in an old-format file), and its input records in arrival order (``inputs()``, once)."""

    path: str
    format: str  # "mcap" or "bslam-record/1"
    meta: dict
    config: dict | None
    total_inputs: int | None  # when the file says (an MCAP summary); None otherwise
    channels: list = field(default_factory=list)  # MCAP: (topic, kind, role, message count or None)
    _inputs: Callable[[], Iterator[tuple[str, bytes]]] | None = None
    truncated: bool = False

    def last_output(self, kind: str) -> bytes | None:
        """The last recorded output of ``kind`` (e.g. the run's final map), None if there is none
        or the file has no index to find it by (old format, a recorder that did not close)."""
        topics = [t for t, k, role, _ in self.channels if k == kind and role == "output"]
        if self.format != "mcap" or not topics:
            return None
        mcap_reader, _ = _mcap()
        try:
            with open(self.path, "rb") as f:
                for _, _, message in mcap_reader.make_reader(f).iter_messages(topics=topics, reverse=True):
                    return bytes(message.data)
        except Exception as e:
            raise _mcap_failure(self.path, e) from None
        return None

    def inputs(self) -> Iterator[tuple[str, bytes]]:
        if self._inputs is None:
            raise ValueError(f"{self.path}: inputs already read")
        gen, self._inputs = self._inputs, None
        return gen()


def open_recording(path: str | Path) -> Recording:
    """Either format, told apart by the first bytes. Raises ValueError (naming the file) for
    anything that is not a readable recording; RuntimeError if MCAP support is not installed."""
    path = str(path)
    with open(path, "rb") as f:
        magic = f.read(len(MCAP_MAGIC))
    if magic == MCAP_MAGIC:
        return _open_mcap(path)
    return _open_legacy(path)


def read(path: str | Path) -> tuple[dict, Iterator[tuple[str, bytes]]]:
    """``(meta, input records)`` of a recording of either format."""
    rec = open_recording(path)
    return rec.meta, rec.inputs()


def _open_legacy(path: str) -> Recording:
    f = open(path, "rb")
    unpacker = msgpack.Unpacker(f, raw=False, max_buffer_size=64 * 1024 * 1024)
    try:
        header = next(unpacker)
    except StopIteration:
        f.close()
        raise ValueError(f"{path}: empty file") from None
    except Exception as e:  # msgpack raises several unrelated types
        f.close()
        raise ValueError(f"{path}: not a bslam recording ({type(e).__name__})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        f.close()
        raise ValueError(f"{path}: not a bslam recording")

    def records():
        try:
            for item in unpacker:
                if not (isinstance(item, list) and len(item) == 2 and isinstance(item[0], str)
                        and isinstance(item[1], bytes)):
                    raise ValueError(f"{path}: malformed record")
                yield item[0], item[1]
        finally:
            f.close()

    return Recording(path, "bslam-record/1", header, None, None, [], records)


def _mcap_failure(path: str, e: Exception) -> ValueError:
    return ValueError(f"{path}: not a readable MCAP recording ({type(e).__name__}: {e})")


def _open_mcap(path: str) -> Recording:
    mcap_reader, _ = _mcap()
    meta: dict = {}
    config_text: dict | None = None
    channels: list = []
    total = None
    # The summary (at the end) when the file was closed; a scan of the file when it was not
    # (the recorder was killed): the metadata come first, and every closed chunk is readable.
    try:
        with open(path, "rb") as f:
            reader = mcap_reader.make_reader(f)
            summary = reader.get_summary()
            metadata = list(reader.iter_metadata()) if summary is not None else None
    except Exception:
        summary = metadata = None
    if metadata is None:
        metadata = []
        try:
            with open(path, "rb") as f:
                for m in mcap_reader.NonSeekingReader(f).iter_metadata():
                    metadata.append(m)
        except Exception as e:
            if not metadata:
                raise _mcap_failure(path, e) from None
    for m in metadata:
        if m.name == "bslam":
            meta = dict(m.metadata)
        elif m.name == "config":
            config_text = dict(m.metadata)
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: an MCAP file but not a bslam recording (no 'bslam' metadata)")
    config = None
    if config_text is not None:
        try:
            config = {section: json.loads(v) for section, v in config_text.items()}
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: configuration metadata is not JSON: {e}") from None
    if summary is not None:
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        for cid, ch in sorted(summary.channels.items()):
            channels.append((ch.topic, ch.metadata.get("kind"), ch.metadata.get("role"), counts.get(cid)))
        if summary.statistics:
            total = sum(n for _, _, role, n in channels if role == "input" and n is not None)
    rec = Recording(path, "mcap", meta, config, total, channels)

    def records():
        # File order: the recorder wrote log_time strictly increasing, so it is also log-time order.
        f = open(path, "rb")
        n = 0
        try:
            for _, channel, message in mcap_reader.NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
                if channel.metadata.get("role") != "input":
                    continue
                kind = channel.metadata.get("kind")
                if not kind:
                    raise ValueError(f"{path}: channel {channel.topic!r} has no kind")
                n += 1
                yield kind, bytes(message.data)
        except ValueError as e:
            if "has no kind" in str(e):
                raise
            raise _mcap_failure(path, e) from None
        except Exception as e:
            if summary is None and n > 0:  # not closed: what was written before the end is good
                rec.truncated = True
                log.warning("%s: the recording ends without its summary (the recorder did not close it): "
                            "%d inputs read, then %s", path, n, type(e).__name__)
                return
            raise _mcap_failure(path, e) from None
        finally:
            f.close()
        if summary is None:
            rec.truncated = True
            log.warning("%s: the recording ends without its summary (the recorder did not close it): "
                        "%d inputs read", path, n)

    rec._inputs = records
    return rec


def convert(src: str | Path, dst: str | Path, config: dict | None = None) -> int:
    """An old-format recording as MCAP, records unchanged and in the same order. The old
    format holds no configuration: ``config`` (the one it was recorded with, if known) goes in."""
    old = open_recording(src)
    if old.format == "mcap":
        raise ValueError(f"{src}: already an MCAP recording")
    from .protocol import Keys

    head = old.meta
    try:
        prefix, vehicle = head.get("keys") or ("bslam", "v1")
        keys = Keys(str(prefix), str(vehicle))
    except (TypeError, ValueError):
        keys = Keys()
    extra = {"converted_from": Path(src).name,
             "original_header": json.dumps(head, sort_keys=True, default=repr)}
    rec = Recorder(dst, keys, config, source=str(head.get("source", "service")), meta=extra)
    try:
        for kind, payload in old.inputs():
            rec.write(kind, payload)
    finally:
        rec.close()
    return rec.count
