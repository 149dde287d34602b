"""The wire format: keys and msgpack payloads, shared by drivers, publisher and tools.

Every decoder validates fully and raises ``ProtocolError`` with a short ``reason`` (used as the
rejection counter's name) and a message naming the field. See docs/protocol.md.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import msgpack

from .estimator.angles import wrap
from .samples import MAX_BEARINGS_PER_FRAME, BearingFrame, ImuSample, OdometrySample, SampleError

VERSION = 1
#: An input payload larger than this is refused before it is parsed.
MAX_PAYLOAD_BYTES = 256 * 1024
#: IMU samples in one batch message, at most.
MAX_IMU_BATCH = 1000

_KEY_PART = re.compile(r"^[A-Za-z0-9_\-.]+$")


class ProtocolError(ValueError):
    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def check_key_part(name: str, value: str) -> str:
    """A prefix or vehicle id: one or more key chunks of safe characters (no wildcards, no @)."""
    chunks = value.split("/")
    if not value or any(not _KEY_PART.match(c) for c in chunks):
        raise ValueError(f"{name}: {value!r} is not a valid key part (letters, digits, _ - . and /)")
    return value


@dataclass(frozen=True)
class Keys:
    prefix: str = "bslam"
    vehicle: str = "v1"

    def __post_init__(self) -> None:
        check_key_part("prefix", self.prefix)
        check_key_part("vehicle", self.vehicle)

    def _k(self, leaf: str) -> str:
        return f"{self.prefix}/{self.vehicle}/{leaf}"

    def input(self, kind: str) -> str:
        """The key of a registered input kind (service/sensors.py): ``<prefix>/<vehicle>/<kind>``."""
        return self._k(kind)

    @property
    def imu(self) -> str:
        return self._k("imu")

    @property
    def bearings(self) -> str:
        return self._k("bearings")

    @property
    def state(self) -> str:
        return self._k("state")

    @property
    def map(self) -> str:
        return self._k("map")

    @property
    def diagnostics(self) -> str:
        return self._k("diagnostics")

    @property
    def status(self) -> str:
        return self._k("status")

    @property
    def alive(self) -> str:
        return self._k("alive")

    @property
    def truth(self) -> str:
        return self._k("truth")

    @property
    def truth_map(self) -> str:
        return self._k("truth/map")


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack(payload: bytes):
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("too_large", f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True, max_array_len=100_000)
    except Exception as e:  # msgpack raises several unrelated types
        raise ProtocolError("not_msgpack", f"not a msgpack payload: {type(e).__name__}") from None


def _map(obj, what: str) -> dict:
    if not isinstance(obj, dict):
        raise ProtocolError("bad_type", f"{what}: expected a map, got {type(obj).__name__}")
    return obj


def _field(d: dict, name: str, what: str, optional: bool = False):
    if name not in d:
        if optional:
            return None
        raise ProtocolError("missing_field", f"{what}: missing field {name!r}")
    return d[name]


def _number(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError("bad_type", f"{name}: expected a number, got {type(value).__name__}")
    try:
        v = float(value)
    except OverflowError:
        raise ProtocolError("non_finite", f"{name}: {value} is beyond the range of a float") from None
    if not math.isfinite(v):
        raise ProtocolError("non_finite", f"{name}: must be finite, got {v}")
    return v


def decode_imu(payload: bytes) -> list[ImuSample]:
    """``{"t", "wz", "fx", "fy"}`` or ``{"batch": [[t, wz, fx, fy], ...]}`` -> samples."""
    d = _map(unpack(payload), "imu")
    try:
        if "batch" in d:
            rows = d["batch"]
            if not isinstance(rows, list):
                raise ProtocolError("bad_type", "imu.batch: expected a list")
            if not rows:
                raise ProtocolError("bad_value", "imu.batch: empty")
            if len(rows) > MAX_IMU_BATCH:
                raise ProtocolError("too_large", f"imu.batch: {len(rows)} samples exceed {MAX_IMU_BATCH}")
            out = []
            for i, row in enumerate(rows):
                if not isinstance(row, list) or len(row) != 4:
                    raise ProtocolError("bad_type", f"imu.batch[{i}]: expected [t, wz, fx, fy]")
                out.append(ImuSample(*(_number(v, f"imu.batch[{i}][{j}]") for j, v in enumerate(row))))
            return out
        return [ImuSample(*(_number(_field(d, k, "imu"), f"imu.{k}") for k in ("t", "wz", "fx", "fy")))]
    except SampleError as e:
        raise ProtocolError("bad_value", str(e)) from None


def encode_imu(samples: list[ImuSample]) -> bytes:
    if len(samples) == 1:
        s = samples[0]
        return pack({"t": s.t, "wz": s.wz, "fx": s.fx, "fy": s.fy})
    return pack({"batch": [[s.t, s.wz, s.fx, s.fy] for s in samples]})


def decode_odometry(payload: bytes) -> list[OdometrySample]:
    """``{"t", "v", "wz"}`` (forward speed m/s, yaw rate rad/s, over the interval ending at
    ``t``) -> a sample."""
    d = _map(unpack(payload), "odometry")
    try:
        t, v, wz = (_number(_field(d, k, "odometry"), f"odometry.{k}") for k in ("t", "v", "wz"))
        return [OdometrySample(t, v, wz)]
    except SampleError as e:
        raise ProtocolError("bad_value", str(e)) from None


def encode_odometry(samples: list[OdometrySample]) -> bytes:
    (s,) = samples
    return pack({"t": s.t, "v": s.v, "wz": s.w})


def decode_bearings(payload: bytes) -> BearingFrame:
    """``{"t", "pan", "sigma"?, "obs": [[id, bearing] or [id, bearing, range], ...]}`` -> a
    frame (a range, when a camera or radio gives one, in m)."""
    d = _map(unpack(payload), "bearings")
    t = _number(_field(d, "t", "bearings"), "bearings.t")
    pan = _number(_field(d, "pan", "bearings"), "bearings.pan")
    sigma = _field(d, "sigma", "bearings", optional=True)
    sigma = None if sigma is None else _number(sigma, "bearings.sigma")
    obs = _field(d, "obs", "bearings")
    if not isinstance(obs, list):
        raise ProtocolError("bad_type", "bearings.obs: expected a list of [id, bearing]")
    if len(obs) > MAX_BEARINGS_PER_FRAME:
        raise ProtocolError("too_large", f"bearings.obs: {len(obs)} exceed {MAX_BEARINGS_PER_FRAME}")
    ranges = []
    for i, pair in enumerate(obs):
        if not isinstance(pair, list) or len(pair) not in (2, 3):
            raise ProtocolError("bad_type", f"bearings.obs[{i}]: expected [id, bearing] or [id, bearing, range]")
        for j, what in ((1, "bearing"), (2, "range"))[: len(pair) - 1]:
            if not isinstance(pair[j], (int, float)) or isinstance(pair[j], bool):
                raise ProtocolError("bad_type", f"bearings.obs[{i}]: {what} must be a number")
            if isinstance(pair[j], float) and not math.isfinite(pair[j]):
                raise ProtocolError("non_finite", f"bearings.obs[{i}]: {what} must be finite")
        if len(pair) == 3:
            ranges.append((pair[0], _number(pair[2], f"bearings.obs[{i}].range")))
    try:
        return BearingFrame(t, pan, tuple((p[0], _number(p[1], f"bearings.obs[{i}]")) for i, p in enumerate(obs)),
                            sigma, tuple(ranges))
    except SampleError as e:
        raise ProtocolError("bad_value", str(e)) from None


def decode_fields(payload: bytes, kind: str, cls, fields: tuple[str, ...], optional: tuple[str, ...] = ()) -> list:
    """A flat map of numbers ``{"t", field, ...}`` -> ``[cls(t=..., field=...)]``, validated: the
    decoder of a simple registered kind (service/sensors.py). Unknown keys are ignored (room
    for later versions); ``optional`` fields may be absent (the sample's default)."""
    d = _map(unpack(payload), kind)
    values = {}
    for name in ("t", *fields, *optional):
        v = _field(d, name, kind, optional=name in optional)
        if v is not None:
            values[name] = _number(v, f"{kind}.{name}")
    try:
        return [cls(**values)]
    except SampleError as e:
        raise ProtocolError("bad_value", str(e)) from None


def encode_fields(samples: list, fields: tuple[str, ...]) -> bytes:
    """The inverse of ``decode_fields`` for one sample (``None`` fields left out)."""
    (s,) = samples
    return pack({name: getattr(s, name) for name in ("t", *fields) if getattr(s, name) is not None})


def fill_pan(payload: bytes, pan_at) -> bytes:
    """A frame that carries no ``pan`` gets ``pan_at(t)`` (the gimbal's, interpolated); any other
    payload passes unchanged, to be validated by ``decode_bearings``."""
    try:
        d = unpack(payload)
    except ProtocolError:
        return payload
    if not isinstance(d, dict) or "pan" in d:
        return payload
    t = d.get("t")
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        return payload
    pan = pan_at(float(t))
    if pan is None:
        return payload
    d["pan"] = pan
    return pack(d)


def encode_bearings(frame: BearingFrame, with_pan: bool = True) -> bytes:
    ranges = dict(frame.ranges)
    d = {"t": frame.t, "obs": [[i, z, ranges[i]] if i in ranges else [i, z] for i, z in frame.obs]}
    if with_pan:
        d["pan"] = frame.pan
    if frame.sigma is not None:
        d["sigma"] = frame.sigma
    return pack(d)


# --- outputs -----------------------------------------------------------------------------------


def state_message(t, seq: int, xv, P, status: str, health: int = 0, age: float | None = None) -> dict:
    """Vehicle state; ``cov`` is the 5x5 covariance row-major in the order [psi, vx, vy, x, y];
    ``health`` the fault-flag word (service/health.py, docs/reliability.md), ``flags`` its
    names, ``age`` the seconds since the last IMU sample was accepted (null in a replay)."""
    from .health import names

    return {
        "v": VERSION,
        "t": t,
        "seq": seq,
        "psi": wrap(float(xv[0])),  # heading wrapped to (-pi, pi]
        "vx": float(xv[1]),
        "vy": float(xv[2]),
        "x": float(xv[3]),
        "y": float(xv[4]),
        "cov": [float(c) for c in P.reshape(-1)],
        "status": status,
        "health": int(health),
        "flags": names(health),
        "age": None if age is None else round(float(age), 4),
    }


def map_message(t, seq: int, landmarks: dict, pending: list) -> dict:
    """Mapped landmarks ``[id, x, y, sxx, sxy, syy]`` and those still being initialized
    ``[id, sightings, x, y]`` (x, y null while no pair is admissible yet)."""
    lms = [
        [int(i), float(m[0]), float(m[1]), float(C[0, 0]), float(C[0, 1]), float(C[1, 1])]
        for i, (m, C) in sorted(landmarks.items())
    ]
    cands = [
        [int(p.source_id), int(p.sightings)]
        + ([None, None] if p.point is None else [float(p.point[0]), float(p.point[1])])
        for p in pending
    ]
    return {"v": VERSION, "t": t, "seq": seq, "landmarks": lms, "initializing": cands}


def status_message(t, statuses, sample=None) -> dict:
    """One record per bearing of a fused frame: [id, kind, innovation, variance, nis,
    test_ratio, fused, reason, bearing] (NaN where not applicable), and the frame's ``pan``;
    ``bearing`` is the measured one (``sample``: the measurement fused; a camera frame gives
    its ``pan`` and ``obs``, other kinds neither)."""
    pan = getattr(sample, "pan", None)
    measured = dict(getattr(sample, "obs", ()))
    return {
        "v": VERSION,
        "t": t,
        "pan": None if pan is None else float(pan),
        "fields": ["id", "kind", "innovation", "variance", "nis", "test_ratio", "fused", "reason", "bearing"],
        "records": [
            [s.source_id, s.kind, s.innovation, s.innovation_variance, s.nis, s.test_ratio, s.fused, s.reason,
             float(measured.get(s.source_id, math.nan))]
            for s in statuses
        ],
    }


def truth_message(t, xv) -> dict:
    return {"v": VERSION, "t": t, "psi": float(xv[0]), "vx": float(xv[1]), "vy": float(xv[2]),
            "x": float(xv[3]), "y": float(xv[4])}


def truth_map_message(landmarks: dict, camera=None) -> dict:
    """The simulator's true landmarks, and (``camera``: its CameraSpec) the camera's full
    field of view ``fov`` (rad) and ``max_range`` (m), which a viewer draws."""
    msg = {"v": VERSION, "landmarks": [[int(i), float(p[0]), float(p[1])] for i, p in sorted(landmarks.items())]}
    if camera is not None:
        msg["camera"] = {"fov": float(camera.fov), "max_range": float(camera.max_range)}
    return msg
