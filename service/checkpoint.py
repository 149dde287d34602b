"""Checkpoints of the filter: restart the service without losing the map. Pure: no zenoh.

A checkpoint is a file of one msgpack map (never pickle: it is input from disk)::

    {"format": "bslam-checkpoint", "version": 1, "sha256": <32 bytes>, "body": <msgpack bytes>}

The body holds everything the filter needs to go on as if it had never stopped: the state
(mean, the full live ``n x n`` covariance as raw little-endian float64, the block layout with
first estimates, the pending ``Phi``), the filter time, the landmarks, the init log, the FEJ
prior, the filter's counters, the initializer's state (delayed: candidates, their sightings and
clone keys, the clone id counter, ``n_clones``; inverse depth: the features), the full service
configuration (``cfg.raw``) and the package version. ``read`` checks all of it and builds a
fresh filter from it, or raises ``CheckpointError``; it never returns a half-restored filter.

Writes are atomic: a temporary file in the same directory, flushed and fsynced, then
``os.replace`` onto the checkpoint and an fsync of the directory. See docs/checkpoint.md.
"""
from __future__ import annotations

import hashlib
import itertools
import math
import os
import re
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import msgpack
import numpy as np

from .buildinfo import package_version

FORMAT = "bslam-checkpoint"
VERSION = 1
#: Block kinds and their sizes, as the state and the initializers name them:
#: ("lm", source id) landmark, ("clone", clone id) pose clone, ("idp", source id) inverse depth.
BLOCK_SIZES = {"lm": 2, "clone": 3, "idp": 4}
_COUNT_REPR = re.compile(r"^count\((-?\d+)\)$")


class CheckpointError(ValueError):
    """A checkpoint cannot be written or is not a valid, compatible checkpoint (says why)."""


# --- encoding --------------------------------------------------------------------------------
def _arr(a) -> dict:
    a = np.ascontiguousarray(np.asarray(a, dtype="<f8"))
    return {"shape": list(a.shape), "data": a.tobytes()}


def _opt_arr(a):
    return None if a is None else _arr(a)


class _Raw:
    """The full covariance's bytes, packed as msgpack bin without building them whole: made
    a block of rows at a time from a snapshot of the state (its lower triangle, half a copy,
    the checkpoint's own while a thread writes), each time they are read."""

    def __init__(self, snap):
        self.snap = snap

    def __len__(self) -> int:
        return 8 * self.snap.n * self.snap.n

    def parts(self):
        for _, _, rows in self.snap.row_blocks():
            yield memoryview(np.ascontiguousarray(rows, dtype="<f8")).cast("B")


def _parts(piece):
    """A piece's bytes in parts; a ``_Raw`` part is valid only until the next is made."""
    return piece.parts() if isinstance(piece, _Raw) else (piece,)


def _join(pieces) -> bytes:
    return b"".join(bytes(p) for c in pieces for p in _parts(c))


def _covariance_arr(st) -> dict:
    n = st.n
    if sys.byteorder != "little":  # pragma: no cover - the format is little-endian
        return _arr(st.covariance())
    return {"shape": [n, n], "data": _Raw(st.snapshot())}


def _bin_header(size: int) -> bytes:
    if size < 1 << 8:
        return b"\xc4" + size.to_bytes(1, "big")
    if size < 1 << 16:
        return b"\xc5" + size.to_bytes(2, "big")
    return b"\xc6" + size.to_bytes(4, "big")


def _has_raw(v) -> bool:
    return isinstance(v, _Raw) or (isinstance(v, dict) and any(_has_raw(x) for x in v.values()))


def _chunks(obj, packer, out: list) -> list:
    """``obj`` as msgpack, in pieces: exactly ``packb(obj)`` with each ``_Raw`` as bin."""
    if isinstance(obj, _Raw):
        out += [_bin_header(len(obj)), obj]
    elif isinstance(obj, dict) and _has_raw(obj):
        out.append(packer.pack_map_header(len(obj)))
        for k, v in obj.items():
            out.append(packer.pack(k))
            _chunks(v, packer, out)
    else:
        out.append(packer.pack(obj))
    return out


def _key(k) -> list:
    return [k[0], int(k[1])]


def _next_count(counter) -> int:
    """The next value of an ``itertools.count`` without consuming it."""
    m = _COUNT_REPR.match(repr(counter))
    if not m:
        raise CheckpointError(f"cannot read the clone id counter {counter!r}")
    return int(m.group(1))


def _initializer_body(ini) -> dict:
    from .estimator.initializers.delayed import DelayedInitializer
    from .estimator.initializers.inverse_depth import InverseDepthInitializer

    out = {"name": ini.name, "counters": [[k, int(v)] for k, v in ini.counters.items()]}
    if isinstance(ini, DelayedInitializer):
        out["kind"] = "delayed"
        out["next_clone"] = _next_count(ini._clone_ids)
        out["n_clones"] = int(ini._n_clones)
        out["max_clones"] = None if ini.max_clones is None else int(ini.max_clones)
        out["candidates"] = [
            {"id": int(c.source_id), "first_t": float(c.first_t), "last_t": float(c.last_t), "seen": int(c.seen),
             "stored": [[float(s.t), float(s.z), float(s.pan), float(s.sigma), None if s.clone is None else _key(s.clone)]
                        for s in c.stored]}
            for c in ini.candidates.values()
        ]
        if ini.features:  # early inverse-depth features (initializer.early)
            out["features"] = [[int(lid), float(t), int(n)] for lid, (t, n) in ini.features.items()]
    elif isinstance(ini, InverseDepthInitializer):
        out["kind"] = "inverse-depth"
        out["features"] = [[int(lid), float(t), int(n)] for lid, (t, n) in ini.features.items()]
    else:
        raise CheckpointError(f"initializer {type(ini).__name__}: no checkpoint support")
    return out


def _record_body(r) -> dict:
    return {"source_id": int(r.source_id), "t": float(r.t), "first_t": float(r.first_t), "sightings": int(r.sightings),
            "parallax": float(r.parallax), "point_from_pair": _arr(r.point_from_pair), "point": _arr(r.point),
            "cov": _arr(r.cov), "method": str(r.method), "trigger": str(r.trigger)}


def _filter_of(source):
    from .estimator.filter import EkfSlam

    if isinstance(source, EkfSlam):
        return source
    filt = getattr(source, "filt", None)
    if isinstance(filt, EkfSlam):
        return filt
    raise CheckpointError(f"expected an Engine or an EkfSlam, got {type(source).__name__}")


def encode_body(source, config_raw: dict, meta: dict | None = None) -> bytes:
    """The body of a checkpoint of ``source`` (an Engine or an EkfSlam), as msgpack bytes.
    Reads the filter only: its arithmetic afterwards is unchanged (no pending Phi is applied)."""
    return _join(encode_chunks(source, config_raw, meta))


def encode_chunks(source, config_raw: dict, meta: dict | None = None) -> list:
    """``encode_body`` in pieces that hold half a copy of the covariance (packing it whole
    would make four at once)."""
    filt = _filter_of(source)
    st = filt.state
    n = st.n
    meta = dict(meta or {})
    meta.setdefault("wall", time.time())
    fusion = getattr(source, "fusion", None)
    if fusion is not None:
        meta.setdefault("latest_imu_t", fusion.latest_imu_t)
    body = {
        "package": package_version(),
        "meta": meta,
        "config": config_raw,
        "filter": {
            "t": filt.t,
            "counters": [[k, int(v)] for k, v in filt.counters.items()],
            "prior_xv": _opt_arr(filt._prior_xv),
            "landmarks": [[int(lid), _key(k)] for lid, k in filt.landmarks.items()],
            "init_log": [_record_body(r) for r in filt.init_log],
        },
        "state": {
            "n": int(n),
            "x": _arr(st._x[:n]),
            "P": _covariance_arr(st),
            "phi": _opt_arr(st._phi),
            "blocks": [[_key(k), int(b.offset), int(b.size), _arr(st._first[k])] for k, b in st._blocks.items()],
        },
        "initializer": _initializer_body(filt.initializer),
    }
    try:
        return _chunks(body, msgpack.Packer(use_bin_type=True), [])
    except (TypeError, ValueError, OverflowError) as e:
        raise CheckpointError(f"cannot encode the checkpoint: {e}") from None


def frame(body: bytes) -> bytes:
    """The file's bytes for a body: the versioned header, the checksum and the body."""
    return _join(frame_chunks([body]))


def frame_chunks(body: list) -> list:
    """``frame`` of a body given in pieces, in pieces (the body's are not copied)."""
    digest = hashlib.sha256()
    for c in body:
        for p in _parts(c):
            digest.update(p)
    size = sum(len(c) for c in body)
    pk = msgpack.Packer(use_bin_type=True)
    head = [pk.pack_map_header(4), pk.pack("format"), pk.pack(FORMAT), pk.pack("version"), pk.pack(VERSION),
            pk.pack("sha256"), pk.pack(digest.digest()), pk.pack("body"), _bin_header(size)]
    return head + list(body)


def dumps(source, config_raw: dict, meta: dict | None = None) -> bytes:
    return _join(frame_chunks(encode_chunks(source, config_raw, meta)))


def write_bytes(path: str, data) -> int:
    """Atomically replace ``path`` with ``data`` (bytes, or a list of bytes-like pieces): a
    reader sees the old file or the new one, whole, whatever happens (a crash, kill -9, a
    power cut after the directory fsync)."""
    path = os.path.abspath(path)
    directory = os.path.dirname(path)
    tmp = os.path.join(directory, f".{os.path.basename(path)}.tmp")
    pieces = [data] if isinstance(data, (bytes, bytearray, memoryview)) else data
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        for piece in pieces:
            for part in _parts(piece):
                view = memoryview(part)
                while view:
                    view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    dfd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
    return sum(len(p) for p in pieces)


def write(path: str, source, config_raw: dict, meta: dict | None = None) -> int:
    """Write a checkpoint of ``source`` (an Engine or an EkfSlam); returns its size in bytes."""
    return write_bytes(path, frame_chunks(encode_chunks(source, config_raw, meta)))


# --- decoding and validation ---------------------------------------------------------------
def _fail(msg: str):
    raise CheckpointError(msg)


def _no_ext(code, data):
    raise CheckpointError(f"unexpected msgpack extension type {code}")


def _unpack(data: bytes, what: str):
    try:
        return msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True, ext_hook=_no_ext)
    except CheckpointError:
        raise
    except Exception as e:  # truncated, extra data, bad bytes: msgpack raises several types
        raise CheckpointError(f"{what}: not valid msgpack ({type(e).__name__}: {e})") from None


def _features(items, blocks, landmarks) -> dict:
    """Inverse-depth features ``[id, first_t, sightings]``, each with its own block in the state."""
    features = {}
    for i, item in enumerate(_list(items, "initializer.features")):
        item = _list(item, f"initializer.features[{i}]")
        if len(item) != 3:
            _fail(f"initializer.features[{i}]: expected [id, first_t, sightings]")
        lid = _int(item[0], f"initializer.features[{i}]")
        if ("idp", lid) not in blocks or lid in features or lid in landmarks:
            _fail(f"initializer.features[{i}]: feature {lid} has no block of its own in the state")
        features[lid] = (_float(item[1], f"initializer.features[{i}]"), _int(item[2], f"initializer.features[{i}]", 0))
    if {k for k in blocks if k[0] == "idp"} != {("idp", lid) for lid in features}:
        _fail("state.blocks: inverse-depth blocks without a feature")
    return features


def _dict(v, name, keys) -> dict:
    if not isinstance(v, dict):
        _fail(f"{name}: expected a map, got {type(v).__name__}")
    missing = [k for k in keys if k not in v]
    if missing:
        _fail(f"{name}: missing {', '.join(missing)}")
    return v


def _list(v, name) -> list:
    if not isinstance(v, list):
        _fail(f"{name}: expected a list, got {type(v).__name__}")
    return v


def _int(v, name, lo=None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        _fail(f"{name}: expected an integer, got {v!r}")
    if lo is not None and v < lo:
        _fail(f"{name}: must be >= {lo}, got {v}")
    return v


def _float(v, name, finite=True) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _fail(f"{name}: expected a number, got {v!r}")
    v = float(v)
    if finite and not math.isfinite(v):
        _fail(f"{name}: must be finite, got {v}")
    return v


def _str(v, name) -> str:
    if not isinstance(v, str):
        _fail(f"{name}: expected text, got {v!r}")
    return v


def _symmetric(P: np.ndarray, tol: float) -> bool:
    """``|P - P^T| <= tol`` everywhere, by row strips (no n x n temporaries)."""
    for r0 in range(0, P.shape[0], 128):
        strip = P[r0 : r0 + 128]
        if not np.all(np.abs(strip - P[:, r0 : r0 + 128].T) <= tol):
            return False
    return True


def _array(v, name, shape, finite=True, view=False) -> np.ndarray:
    """``view``: a read-only view of the bytes where the platform's doubles are theirs (a
    covariance: no copy of it), else a copy."""
    v = _dict(v, name, ("shape", "data"))
    got = tuple(_int(s, f"{name}.shape", 0) for s in _list(v["shape"], f"{name}.shape"))
    if got != tuple(shape):
        _fail(f"{name}: shape {got}, expected {tuple(shape)}")
    data = v["data"]
    if not isinstance(data, bytes) or len(data) != 8 * math.prod(shape):
        _fail(f"{name}: {len(data) if isinstance(data, bytes) else type(data).__name__} bytes of data for shape {got}")
    a = np.frombuffer(data, dtype="<f8").astype(float, copy=not view).reshape(shape)
    if finite and not np.all(np.isfinite(a)):
        _fail(f"{name}: non-finite values")
    return a


def _key_of(v, name) -> tuple:
    v = _list(v, name)
    if len(v) != 2 or not isinstance(v[0], str) or v[0] not in BLOCK_SIZES:
        _fail(f"{name}: {v!r} is not a block key (lm, clone or idp, with an integer)")
    return (v[0], _int(v[1], name))


def _counter(v, name) -> Counter:
    out: Counter = Counter()
    for i, item in enumerate(_list(v, name)):
        item = _list(item, f"{name}[{i}]")
        if len(item) != 2:
            _fail(f"{name}[{i}]: expected [name, count]")
        out[_str(item[0], f"{name}[{i}]")] = _int(item[1], f"{name}[{i}]")
    return out


@dataclass
class Checkpoint:
    """A read, validated checkpoint; ``make_filter`` builds a fresh filter from it."""

    version: int
    package: str
    meta: dict
    config_raw: dict
    t: float | None
    body: dict = field(repr=False)
    landmark_ids: list = field(default_factory=list)

    @property
    def config(self):
        return _config(self.config_raw)

    def make_filter(self):
        """A new EkfSlam, built from the stored configuration, in the stored state."""
        try:
            return _build(self.body, self.config)
        except CheckpointError:
            raise
        except Exception as e:  # anything the checks above missed is still a bad checkpoint
            raise CheckpointError(f"state: {type(e).__name__}: {e}") from None


#: The sections of the stored configuration a restore uses: the filter was built with them. The
#: others (zenoh, loop, health, ...) are kept for the record only; the running configuration's
#: apply, so a checkpoint survives an upgrade that changes them.
FILTER_SECTIONS = ("filter", "initializer")


def _config(raw):
    from .config import ConfigError, ServiceConfig, defaults, merge

    if not isinstance(raw, dict):
        _fail("config: expected a map")
    missing = [s for s in FILTER_SECTIONS if s not in raw]
    if missing:
        _fail(f"config: missing section {', '.join(missing)}")
    cfg = defaults()
    try:
        merge(cfg, {s: raw[s] for s in FILTER_SECTIONS}, "checkpoint")
        return ServiceConfig.from_dict(cfg)
    except ConfigError as e:
        raise CheckpointError(f"config: {e}") from None


def _build(body: dict, cfg):
    from .estimator.filter import EkfSlam
    from .estimator.initializers.base import InitRecord
    from .estimator.initializers.delayed import Candidate, DelayedInitializer, Sighting
    from .estimator.initializers.inverse_depth import InverseDepthInitializer
    from .estimator.state import Block
    from .estimator.vehicle import N_VEHICLE

    f = _dict(body["filter"], "filter", ("t", "counters", "prior_xv", "landmarks", "init_log"))
    s = _dict(body["state"], "state", ("n", "x", "P", "phi", "blocks"))
    ini_b = _dict(body["initializer"], "initializer", ("name", "kind", "counters"))

    filt = EkfSlam(cfg.filter, cfg.make_initializer())
    st = filt.state
    # --- the state: shapes, values, and a block layout that tiles [N_VEHICLE, n) exactly
    n = _int(s["n"], "state.n", N_VEHICLE)
    if n > st.max_dim:
        _fail(f"state.n: {n} exceeds the configured max_dim {st.max_dim}")
    x = _array(s["x"], "state.x", (n,))
    P = _array(s["P"], "state.P", (n, n), view=True)
    d = np.diag(P)
    if np.any(d <= 0.0):
        _fail(f"state.P: non-positive variance at index {int(np.argmin(d))}")
    scale = max(1.0, float(np.max(np.abs(d))))
    if not _symmetric(P, 1e-9 * scale):
        _fail("state.P: not symmetric")
    phi = None if s["phi"] is None else _array(s["phi"], "state.phi", (N_VEHICLE, N_VEHICLE))
    blocks: dict = {}
    first: dict = {}
    expect = N_VEHICLE
    for i, item in enumerate(_list(s["blocks"], "state.blocks")):
        item = _list(item, f"state.blocks[{i}]")
        if len(item) != 4:
            _fail(f"state.blocks[{i}]: expected [key, offset, size, first estimate]")
        key = _key_of(item[0], f"state.blocks[{i}].key")
        off, size = _int(item[1], f"state.blocks[{i}].offset"), _int(item[2], f"state.blocks[{i}].size")
        if size != BLOCK_SIZES[key[0]]:
            _fail(f"state.blocks[{i}]: {key} has size {size}, expected {BLOCK_SIZES[key[0]]}")
        if off != expect:
            _fail(f"state.blocks[{i}]: {key} at offset {off}, expected {expect} (blocks must tile the state)")
        if key in blocks:
            _fail(f"state.blocks[{i}]: duplicate key {key}")
        blocks[key] = Block(off, size)
        first[key] = _array(item[3], f"state.blocks[{i}].first", (size,))
        expect = off + size
    if expect != n:
        _fail(f"state.blocks: cover {expect} states but n is {n}")
    # --- the filter
    t = None if f["t"] is None else _float(f["t"], "filter.t")
    prior = None if f["prior_xv"] is None else _array(f["prior_xv"], "filter.prior_xv", (N_VEHICLE,))
    landmarks: dict = {}
    for i, item in enumerate(_list(f["landmarks"], "filter.landmarks")):
        item = _list(item, f"filter.landmarks[{i}]")
        if len(item) != 2:
            _fail(f"filter.landmarks[{i}]: expected [id, key]")
        lid, key = _int(item[0], f"filter.landmarks[{i}].id"), _key_of(item[1], f"filter.landmarks[{i}].key")
        if key[0] != "lm" or key not in blocks:
            _fail(f"filter.landmarks[{i}]: landmark {lid} has no landmark block {key} in the state")
        if lid in landmarks:
            _fail(f"filter.landmarks[{i}]: duplicate landmark {lid}")
        landmarks[lid] = key
    if len(set(landmarks.values())) != len(landmarks):
        _fail("filter.landmarks: two landmarks share a block")
    records = []
    for i, r in enumerate(_list(f["init_log"], "filter.init_log")):
        name = f"filter.init_log[{i}]"
        r = _dict(r, name, ("source_id", "t", "first_t", "sightings", "parallax", "point_from_pair", "point", "cov",
                            "method", "trigger"))
        records.append(InitRecord(
            source_id=_int(r["source_id"], name), t=_float(r["t"], name), first_t=_float(r["first_t"], name),
            sightings=_int(r["sightings"], name), parallax=_float(r["parallax"], name, finite=False),
            point_from_pair=_array(r["point_from_pair"], name, (2,), finite=False),
            point=_array(r["point"], name, (2,), finite=False), cov=_array(r["cov"], name, (2, 2), finite=False),
            method=_str(r["method"], name), trigger=_str(r["trigger"], name)))
    # --- the initializer
    ini = filt.initializer
    if _str(ini_b["name"], "initializer.name") != ini.name:
        _fail(f"initializer: the checkpoint's is {ini_b['name']!r} but its configuration makes {ini.name!r}")
    ini.counters = _counter(ini_b["counters"], "initializer.counters")
    if isinstance(ini, DelayedInitializer):
        if ini_b["kind"] != "delayed":
            _fail(f"initializer: kind {ini_b['kind']!r} for a delayed initializer")
        _dict(ini_b, "initializer", ("next_clone", "n_clones", "max_clones", "candidates"))
        next_clone = _int(ini_b["next_clone"], "initializer.next_clone", 0)
        n_clones = _int(ini_b["n_clones"], "initializer.n_clones", 0)
        max_clones = None if ini_b["max_clones"] is None else _int(ini_b["max_clones"], "initializer.max_clones", 0)
        clones = {k for k in blocks if k[0] == "clone"}
        if n_clones != len(clones):
            _fail(f"initializer.n_clones: {n_clones} but the state holds {len(clones)} clones")
        if clones and max(k[1] for k in clones) >= next_clone:
            _fail("initializer.next_clone: a clone in the state has an id not below it")
        used = set()
        candidates = {}
        for i, c in enumerate(_list(ini_b["candidates"], "initializer.candidates")):
            name = f"initializer.candidates[{i}]"
            c = _dict(c, name, ("id", "first_t", "last_t", "seen", "stored"))
            lid = _int(c["id"], f"{name}.id")
            if lid in candidates or lid in landmarks:
                _fail(f"{name}: id {lid} is already a candidate or a landmark")
            cand = Candidate(lid, _float(c["first_t"], name), _float(c["last_t"], name), seen=_int(c["seen"], name, 0))
            for j, sg in enumerate(_list(c["stored"], f"{name}.stored")):
                sg = _list(sg, f"{name}.stored[{j}]")
                if len(sg) != 5:
                    _fail(f"{name}.stored[{j}]: expected [t, z, pan, sigma, clone]")
                clone = None if sg[4] is None else _key_of(sg[4], f"{name}.stored[{j}].clone")
                if clone is None or clone not in clones or clone in used:
                    _fail(f"{name}.stored[{j}]: clone {clone} is not a clone block of its own in the state")
                used.add(clone)
                sigma = _float(sg[3], name)
                if not 0.0 < sigma <= math.pi:  # a bearing's sigma: beyond pi it means nothing
                    _fail(f"{name}.stored[{j}]: sigma must be in (0, pi], got {sigma}")
                cand.stored.append(Sighting(_float(sg[0], name), _float(sg[1], name), _float(sg[2], name), sigma, clone))
            if not cand.stored:
                _fail(f"{name}: a candidate without a stored sighting")
            candidates[lid] = cand
        # A clone no sighting refers to can never be read again by the initializer (a leak):
        # marginalized out below (exact: dropping states of a Gaussian), not a refusal.
        orphans = [k for k in blocks if k in clones - used]
        ini.candidates = candidates
        ini._clone_ids = itertools.count(next_clone)
        ini._n_clones = n_clones
        ini.max_clones = max_clones
        if ini.feature_params is None:
            if any(k[0] == "idp" for k in blocks) or ini_b.get("features"):
                _fail("state.blocks: inverse-depth features with a delayed initializer without early features")
        else:
            ini.features = _features(ini_b.get("features", []), blocks, landmarks)
            if ini.params.early != "none":
                if not set(candidates) <= set(ini.features):
                    _fail("initializer.candidates: a candidate without its early feature")
            elif set(candidates) & set(ini.features):  # features only from unpaired candidates
                _fail("initializer.candidates: a candidate that is also a feature, without early features")
    elif isinstance(ini, InverseDepthInitializer):
        if ini_b["kind"] != "inverse-depth":
            _fail(f"initializer: kind {ini_b['kind']!r} for an inverse-depth initializer")
        _dict(ini_b, "initializer", ("features",))
        features = _features(ini_b["features"], blocks, landmarks)
        if any(k[0] == "clone" for k in blocks):
            _fail("state.blocks: clones with an inverse-depth initializer")
        ini.features = features
    else:  # pragma: no cover - make_initializer makes only these
        _fail(f"initializer {ini.name}: no checkpoint support")
    if not isinstance(ini, DelayedInitializer):
        orphans = []
    lm_blocks = {k for k in blocks if k[0] == "lm"}
    if lm_blocks != set(landmarks.values()):
        _fail("state.blocks: landmark blocks and the landmark list disagree")
    if len(landmarks) + len({k for k in blocks if k[0] == "idp"}) > cfg.filter.max_landmarks:
        _fail("filter.landmarks: more than the configured max_landmarks")
    # --- load it all into the fresh filter (nothing above touched it but the initializer)
    st.load(x, P, blocks, first, phi)
    filt.t = t
    filt.landmarks = landmarks
    filt.init_log = records
    filt.counters = _counter(f["counters"], "filter.counters")
    filt._prior_xv = prior
    from .estimator.state import StateError

    for key in orphans:  # only a delayed initializer has clones (checked above)
        st.remove(key)
        ini._n_clones -= 1  # type: ignore[attr-defined]
    if orphans:
        filt.counters["checkpoint_orphan_clones_dropped"] += len(orphans)
    try:
        st.check_health()
    except StateError as e:
        _fail(f"state: {e}")
    return filt


def loads(data: bytes) -> Checkpoint:
    """Parse and validate the bytes of a checkpoint file (see ``read``)."""
    try:
        return _loads(data)
    except CheckpointError:
        raise
    except Exception as e:  # a check missed: still never anything but CheckpointError
        raise CheckpointError(f"invalid checkpoint: {type(e).__name__}: {e}") from None


def _loads(data: bytes) -> Checkpoint:
    if not data:
        _fail("empty file")
    head = _unpack(data, "header")
    if not isinstance(head, dict) or head.get("format") != FORMAT:
        _fail(f"not a {FORMAT} file")
    if head.get("version") != VERSION:
        _fail(f"format version {head.get('version')!r} is not supported (this build reads version {VERSION})")
    body_bytes, digest = head.get("body"), head.get("sha256")
    if not isinstance(body_bytes, bytes) or not isinstance(digest, bytes):
        _fail("header: body and sha256 must be bytes")
    if hashlib.sha256(body_bytes).digest() != digest:
        _fail("checksum mismatch: the body is corrupt")
    body = _dict(_unpack(body_bytes, "body"), "body", ("package", "meta", "config", "filter", "state", "initializer"))
    package = _str(body["package"], "package")
    meta = _dict(body["meta"], "meta", ())
    cfg_raw = _dict(body["config"], "config", ())
    ck = Checkpoint(VERSION, package, meta, cfg_raw, None, body)
    filt = ck.make_filter()  # builds and checks everything once
    ck.t = filt.t
    # The map's landmarks: points, and features held as such for life (as the map lists them).
    ck.landmark_ids = list(filt.map_estimates()[0])
    return ck


def read(path: str) -> Checkpoint:
    """Read and validate a checkpoint file; raises CheckpointError (never anything else)."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read: {e.strerror or e}") from None
    try:
        return loads(data)
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None


# --- the periodic writer of the service ------------------------------------------------------
class Writer:
    """Checkpoints every ``interval`` seconds of the clock passed in, and a last one at close.

    The body is encoded on the caller's thread (a consistent copy of the filter, a few ms at a
    few hundred states); framing, checksum, write and fsyncs run in a thread, one at a time. A
    checkpoint due while the previous one is still being written is skipped and counted."""

    def __init__(self, path: str, interval: float, config_raw: dict, meta: dict | None = None):
        self.path = path
        self.interval = float(interval)
        self.config_raw = config_raw
        self.meta = dict(meta or {})
        self._next = -math.inf
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.written = 0
        self.skipped_busy = 0
        self.errors = 0
        self.last_error: str | None = None
        self.last_write_wall: float | None = None
        self.last_bytes = 0
        self.last_t: float | None = None
        self.encode_ms = 0.0
        self.write_ms = 0.0
        self.max_encode_ms = 0.0

    @property
    def next_due(self) -> float:
        return self._next

    def maybe_write(self, now: float, source) -> bool:
        if now < self._next:
            return False
        self._next = now + self.interval
        if self._thread is not None and self._thread.is_alive():
            self.skipped_busy += 1
            return False
        body = self._encode(source)
        if body is None:
            return False
        self._thread = threading.Thread(target=self._write, args=(body, _filter_of(source).t),
                                        name="bslam-checkpoint", daemon=True)
        self._thread.start()
        return True

    def close(self, source) -> None:
        """The last checkpoint (clean shutdown), written before returning."""
        if self._thread is not None:
            self._thread.join()
        body = self._encode(source)
        if body is not None:
            self._write(body, _filter_of(source).t)

    def _encode(self, source) -> list | None:
        t0 = time.perf_counter()
        try:
            body = encode_chunks(source, self.config_raw, {**self.meta, "seq": self.written + 1})
        except Exception as e:
            self._error(f"encode: {type(e).__name__}: {e}")
            return None
        self.encode_ms = 1000 * (time.perf_counter() - t0)
        self.max_encode_ms = max(self.max_encode_ms, self.encode_ms)
        return body

    def _write(self, body: list, t) -> None:
        t0 = time.perf_counter()
        try:
            size = write_bytes(self.path, frame_chunks(body))
        except Exception as e:
            self._error(f"write: {type(e).__name__}: {e}")
            return
        with self._lock:
            self.written += 1
            self.last_bytes = size
            self.last_write_wall = time.time()
            self.last_t = t
            self.write_ms = 1000 * (time.perf_counter() - t0)

    def _error(self, msg: str) -> None:
        import logging

        with self._lock:
            self.errors += 1
            self.last_error = msg
        logging.getLogger("bslam").error("checkpoint %s: %s", self.path, msg)

    def stats(self) -> dict:
        with self._lock:
            return {"path": self.path, "interval_s": self.interval, "written": self.written,
                    "last_write_wall": self.last_write_wall, "last_t": self.last_t, "bytes": self.last_bytes,
                    "encode_ms": round(self.encode_ms, 3), "max_encode_ms": round(self.max_encode_ms, 3),
                    "write_ms": round(self.write_ms, 3), "skipped_busy": self.skipped_busy,
                    "errors": self.errors, "last_error": self.last_error}
