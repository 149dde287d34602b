"""The one typed, timestamped sample stream that every driver yields and the estimator consumes.

Pure data and validation: no I/O. Every field is checked on construction, so a sample that
exists is a sample the filter can use.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

#: A camera frame with more bearings than this is treated as malformed (absurd size).
MAX_BEARINGS_PER_FRAME = 1024


class SampleError(ValueError):
    """A sample failed validation; the message names the field and the reason."""


def _finite(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SampleError(f"{name}: expected a number, got {type(value).__name__}") from None
    if not math.isfinite(v):
        raise SampleError(f"{name}: must be finite, got {v}")
    return v


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU sample in the paper's body frame (x forward, y left, z up).

    The values hold over the interval that ends at ``t`` (since the previous sample).
    """

    t: float  # s, estimator clock
    wz: float  # rad/s, yaw rate, counter-clockwise positive
    fx: float  # m/s^2, specific force along body x
    fy: float  # m/s^2, specific force along body y

    def __post_init__(self) -> None:
        for name in ("t", "wz", "fx", "fy"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))

    def out_of_range(self, limits: "Limits") -> str | None:
        if abs(self.wz) > limits.gyro_max:
            return "wz"
        if abs(self.fx) > limits.accel_max:
            return "fx"
        if abs(self.fy) > limits.accel_max:
            return "fy"
        return None


@dataclass(frozen=True, slots=True)
class BearingFrame:
    """One pan-tilt camera frame: bearings to tracked landmarks, all taken at ``t``.

    ``pan`` is the camera azimuth from body x, counter-clockwise; each bearing is measured in the
    camera frame, counter-clockwise from the optical axis. ``sigma`` (rad) overrides the
    configured bearing noise for this frame when given.
    """

    t: float
    pan: float
    obs: tuple[tuple[int, float], ...]
    sigma: float | None = None
    #: Optional ranges beside some of the bearings: ``(id, range m)`` pairs, ids among ``obs``.
    ranges: tuple[tuple[int, float], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "t", _finite("t", self.t))
        object.__setattr__(self, "pan", _finite("pan", self.pan))
        if self.sigma is not None:
            s = _finite("sigma", self.sigma)
            if not s > 0.0:
                raise SampleError(f"sigma: must be > 0, got {s}")
            object.__setattr__(self, "sigma", s)
        try:
            raw = list(self.obs)
        except TypeError:
            raise SampleError("obs: expected a list of [id, bearing] pairs") from None
        if len(raw) > MAX_BEARINGS_PER_FRAME:
            raise SampleError(f"obs: {len(raw)} bearings exceed the limit {MAX_BEARINGS_PER_FRAME}")
        seen: set[int] = set()
        obs = []
        for i, pair in enumerate(raw):
            try:
                lid, z = pair
            except (TypeError, ValueError):
                raise SampleError(f"obs[{i}]: expected [id, bearing]") from None
            if isinstance(lid, bool) or not isinstance(lid, int):
                raise SampleError(f"obs[{i}]: id must be an integer, got {type(lid).__name__}")
            if lid < 0 or lid >= 2**63:
                raise SampleError(f"obs[{i}]: id {lid} out of range")
            if lid in seen:
                raise SampleError(f"obs[{i}]: id {lid} appears twice in one frame")
            seen.add(lid)
            zf = _finite(f"obs[{i}].bearing", z)
            if abs(zf) > math.pi + 1e-9:
                raise SampleError(f"obs[{i}].bearing: {zf} rad is outside [-pi, pi]")
            obs.append((int(lid), zf))
        object.__setattr__(self, "obs", tuple(obs))
        object.__setattr__(self, "ranges", _ranges(self.ranges, seen))

    def out_of_range(self, limits: "Limits") -> str | None:
        if abs(self.pan) > limits.pan_max:
            return "pan"
        if self.sigma is not None and not (limits.sigma_min <= self.sigma <= limits.sigma_max):
            return "sigma"
        # A range no camera or radio gives would place a landmark anywhere (or overflow).
        if any(not (limits.range_min <= r <= limits.range_max) for _, r in self.ranges):
            return "ranges"
        return None


def _ranges(raw_ranges, ids: set[int]) -> tuple[tuple[int, float], ...]:
    try:
        raw = list(raw_ranges)
    except TypeError:
        raise SampleError("ranges: expected a list of [id, range] pairs") from None
    out, seen = [], set()
    for i, pair in enumerate(raw):
        try:
            lid, r = pair
        except (TypeError, ValueError):
            raise SampleError(f"ranges[{i}]: expected [id, range]") from None
        if isinstance(lid, bool) or not isinstance(lid, int) or lid not in ids:
            raise SampleError(f"ranges[{i}]: id {lid!r} has no bearing in this frame")
        if lid in seen:
            raise SampleError(f"ranges[{i}]: id {lid} appears twice in one frame")
        seen.add(lid)
        rf = _finite(f"ranges[{i}].range", r)
        if not rf > 0.0:
            raise SampleError(f"ranges[{i}].range: must be > 0, got {rf}")
        out.append((int(lid), rf))
    return tuple(out)


@dataclass(frozen=True, slots=True)
class OdometrySample:
    """Wheel odometry (or a velocity command): forward speed and yaw rate in the body frame.

    As an IMU sample, the values hold over the interval that ends at ``t``.
    """

    t: float  # s, estimator clock
    v: float  # m/s, forward speed
    w: float  # rad/s, yaw rate, counter-clockwise positive

    def __post_init__(self) -> None:
        for name in ("t", "v", "w"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))

    def out_of_range(self, limits: "Limits") -> str | None:
        if abs(self.v) > limits.speed_max:
            return "v"
        if abs(self.w) > limits.gyro_max:
            return "w"
        return None


@dataclass(frozen=True)
class Limits:
    """Physical ranges of the inputs: a value outside them is a fault or an attack, never a
    measurement, and is rejected before it can reach ``math`` or numpy (where 1e308 overflows).
    Defaults: a 2000 deg/s gyro, a 16 g accelerometer, any pan within one turn either way, a
    bearing sigma from 0.001 deg to 30 deg, clocks within about 300 years of zero."""

    gyro_max: float = 35.0  # rad/s
    accel_max: float = 160.0  # m/s^2
    pan_max: float = 2.0 * math.pi  # rad, |pan|
    sigma_min: float = 1.7e-5  # rad
    sigma_max: float = 0.52  # rad
    time_max: float = 1e10  # s, |t|
    speed_max: float = 100.0  # m/s, |wheel speed|
    range_min: float = 0.01  # m, a range beside a bearing
    range_max: float = 5000.0  # m

    def __post_init__(self) -> None:
        for name in ("gyro_max", "accel_max", "pan_max", "sigma_min", "sigma_max", "time_max", "speed_max",
                     "range_min", "range_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"limits.{name}: must be finite and > 0, got {v!r}")
        if self.sigma_min >= self.sigma_max:
            raise ValueError("limits.sigma_min: must be below sigma_max")
        if self.range_min >= self.range_max:
            raise ValueError("limits.range_min: must be below range_max")

    def check(self, s) -> str | None:
        """The name of the first value out of range, or None. Each sample type checks its own
        values (``out_of_range``); the clock is common to all."""
        if abs(s.t) > self.time_max:
            return "t"
        own = getattr(s, "out_of_range", None)
        return None if own is None else own(self)
