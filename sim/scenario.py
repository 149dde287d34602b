"""A simulation scenario: which world, how the vehicle drives, and what its sensors are like.

Loaded from TOML (``sim/scenarios/<name>.toml``), one table per sensor::

    name = "webmap"
    world = "webmap"
    [vehicle]
    speed = 3.0
    [imu]
    rate_hz = 100
    [camera]
    pan_policy = "sweep"

Every field has a default, so a file states only what it changes. Validation happens on
construction (also through ``dataclasses.replace``): a bad value or an unknown key raises
``ScenarioError`` whose message starts with the key, e.g. ``camera.rate_hz: must be in [5, 20],
got 0``. All angles are in radians; TOML has no expressions, so files note degrees in comments.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from .world import list_worlds, load_world

_SCENARIOS = resources.files(__package__).joinpath("scenarios")

PAN_POLICIES = ("fixed", "sweep", "track")
# The keys that only mean something under one pan policy: setting one under another policy is a
# mistake in the file (it would be silently ignored), so it is rejected.
_POLICY_KEYS = {
    "fixed": ("pan",),
    "sweep": ("pan_center", "pan_amplitude", "pan_period"),
    "track": ("track_id", "pan_rate_max"),
}


class ScenarioError(ValueError):
    """A scenario is invalid; the message names the offending key."""


@dataclass(frozen=True)
class VehicleSpec:
    speed: float = 3.0  # m/s, cruise speed
    accel: float = 1.0  # m/s^2, longitudinal acceleration limit (from rest to speed)
    max_turn_rate: float = math.radians(20.0)  # rad/s
    heading_gain: float = 2.0  # 1/s, turn rate per radian of heading error to the waypoint
    waypoint_radius: float = 2.0  # m, a waypoint counts as reached within this distance

    def __post_init__(self) -> None:
        _number(self, "vehicle", "speed", 0.0, 30.0, lo_open=True)
        _number(self, "vehicle", "accel", 0.0, 10.0, lo_open=True)
        _number(self, "vehicle", "max_turn_rate", 0.0, math.pi, lo_open=True)
        _number(self, "vehicle", "heading_gain", 0.0, 20.0, lo_open=True)
        _number(self, "vehicle", "waypoint_radius", 0.0, 50.0, lo_open=True)


@dataclass(frozen=True)
class ImuSpec:
    rate_hz: float = 100.0  # Hz
    gyro_density: float = 0.002  # rad/s/sqrt(Hz), white noise density of the yaw rate
    accel_density: float = 0.01  # m/s^2/sqrt(Hz), white noise density of each specific force
    gyro_bias: float = 0.0  # rad/s, constant
    accel_bias: tuple[float, float] = (0.0, 0.0)  # m/s^2, constant [fx, fy]

    def __post_init__(self) -> None:
        _number(self, "imu", "rate_hz", 100.0, 200.0)
        _number(self, "imu", "gyro_density", 0.0, 1.0)
        _number(self, "imu", "accel_density", 0.0, 10.0)
        _number(self, "imu", "gyro_bias", -1.0, 1.0)
        bias = self.accel_bias
        if isinstance(bias, (str, bytes)) or not hasattr(bias, "__len__") or len(bias) != 2:
            raise ScenarioError(f"imu.accel_bias: expected [fx, fy], got {bias!r}")
        object.__setattr__(
            self, "accel_bias", tuple(_check_number(f"imu.accel_bias[{i}]", b, -10.0, 10.0)
                                      for i, b in enumerate(bias))
        )


@dataclass(frozen=True)
class CameraSpec:
    rate_hz: float = 5.0  # Hz
    time_offset: float = 0.0037  # s, frame phase: frame j is at time_offset + j / rate_hz
    fov: float = math.radians(120.0)  # rad, full horizontal field of view
    max_range: float = 30.0  # m
    min_range: float = 1.0  # m
    sigma: float = math.radians(1.0)  # rad, bearing noise standard deviation
    pan_policy: str = "fixed"  # one of PAN_POLICIES
    pan: float = 0.0  # rad, "fixed": pan angle from body x, counter-clockwise
    pan_center: float = 0.0  # rad, "sweep": pan = center + amplitude sin(2 pi t / period)
    pan_amplitude: float = 0.0  # rad, "sweep"
    pan_period: float = 8.0  # s, "sweep"
    track_id: int = 0  # landmark id, "track": keep the optical axis on this landmark
    pan_rate_max: float = 1.0  # rad/s, "track": pan slew rate limit
    range_sigma: float = 0.0  # m, range noise; > 0: each bearing comes with its range

    def __post_init__(self) -> None:
        _number(self, "camera", "rate_hz", 5.0, 20.0)
        _number(self, "camera", "time_offset", 0.0, 1.0 / self.rate_hz, hi_open=True)
        _number(self, "camera", "fov", 0.0, 2.0 * math.pi, lo_open=True)
        _number(self, "camera", "max_range", 0.0, 1000.0, lo_open=True)
        _number(self, "camera", "min_range", 0.0, self.max_range, hi_open=True)
        _number(self, "camera", "sigma", 0.0, 0.5, lo_open=True)
        if self.pan_policy not in PAN_POLICIES:
            raise ScenarioError(
                f"camera.pan_policy: must be one of {', '.join(PAN_POLICIES)}, "
                f"got {self.pan_policy!r}"
            )
        # The pan axis turns within [-pi, pi] (a cable stop), whatever the policy.
        _number(self, "camera", "pan", -math.pi, math.pi)
        _number(self, "camera", "pan_center", -math.pi, math.pi)
        _number(self, "camera", "pan_amplitude", 0.0, math.pi - abs(self.pan_center))
        _number(self, "camera", "pan_period", 0.0, 3600.0, lo_open=True)
        _integer(self, "camera", "track_id", 0, 2**31)
        _number(self, "camera", "pan_rate_max", 0.0, 10.0, lo_open=True)
        _number(self, "camera", "range_sigma", 0.0, 10.0)


@dataclass(frozen=True)
class OdometrySpec:
    """Wheel odometry: forward speed and yaw rate over each interval, with white noise."""

    rate_hz: float = 0.0  # Hz; 0: no odometry
    speed_density: float = 0.02  # m/s/sqrt(Hz)
    yaw_rate_density: float = 0.005  # rad/s/sqrt(Hz)

    def __post_init__(self) -> None:
        _number(self, "odometry", "rate_hz", 0.0, 200.0)
        _number(self, "odometry", "speed_density", 0.0, 1.0, lo_open=True)
        _number(self, "odometry", "yaw_rate_density", 0.0, 1.0, lo_open=True)


#: What drives the filter in a scenario's evaluation: the IMU, or wheel odometry (no IMU).
MOTION_INPUTS = ("imu", "odometry")


@dataclass(frozen=True)
class Scenario:
    name: str = "scenario"
    description: str = ""
    world: str = "webmap"  # map name: sim/data/example_<world>_lm.csv and _wp.csv
    waypoints_limit: int | None = None  # use only the first k waypoints (None: all)
    laps: int = 1  # times round the waypoint list
    duration_max: float = 1800.0  # s, the run stops here if the route is not finished
    vehicle: VehicleSpec = field(default_factory=VehicleSpec)
    imu: ImuSpec = field(default_factory=ImuSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
    odometry: OdometrySpec = field(default_factory=OdometrySpec)
    motion: str = "imu"  # one of MOTION_INPUTS: the filter's propagation input

    def __post_init__(self) -> None:
        for key in ("name", "description", "world"):
            if not isinstance(getattr(self, key), str):
                raise ScenarioError(f"{key}: expected a string, got {getattr(self, key)!r}")
        worlds = list_worlds()
        if self.world not in worlds:
            raise ScenarioError(
                f"world: unknown map {self.world!r} (available: {', '.join(worlds)})"
            )
        world = load_world(self.world)
        if self.waypoints_limit is not None:
            _integer(self, "", "waypoints_limit", 1, len(world.waypoints))
        _integer(self, "", "laps", 1, 100)
        _number(self, "", "duration_max", 0.0, 36000.0, lo_open=True)
        if self.motion not in MOTION_INPUTS:
            raise ScenarioError(f"motion: must be one of {', '.join(MOTION_INPUTS)}, got {self.motion!r}")
        if self.motion == "odometry" and not self.odometry.rate_hz > 0:
            raise ScenarioError("motion: odometry needs odometry.rate_hz > 0")
        for key, cls in (("vehicle", VehicleSpec), ("imu", ImuSpec), ("camera", CameraSpec),
                         ("odometry", OdometrySpec)):
            if not isinstance(getattr(self, key), cls):
                raise ScenarioError(f"{key}: expected a {cls.__name__}")
        if self.camera.pan_policy == "track" and self.camera.track_id >= len(world.landmarks):
            last = len(world.landmarks) - 1
            raise ScenarioError(
                f"camera.track_id: world {self.world!r} has landmarks 0..{last}, "
                f"got {self.camera.track_id}"
            )


def scenario_from_dict(data: Mapping[str, Any], default_name: str = "scenario") -> Scenario:
    """Build a scenario from a parsed TOML document, rejecting keys it does not know."""
    top = dict(data)
    sections = {"vehicle": VehicleSpec, "imu": ImuSpec, "camera": CameraSpec, "odometry": OdometrySpec}
    scalar_keys = {f.name for f in dataclasses.fields(Scenario)} - sections.keys()
    _reject_unknown("", top, scalar_keys | sections.keys())
    specs = {}
    for key, cls in sections.items():
        table = top.pop(key, {})
        if not isinstance(table, Mapping):
            raise ScenarioError(f"{key}: expected a table, got {table!r}")
        _reject_unknown(key, table, {f.name for f in dataclasses.fields(cls)})
        if key == "camera":
            _reject_other_policy_keys(table)
        specs[key] = cls(**table)
    top.setdefault("name", default_name)
    return Scenario(**top, **specs)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load ``sim/scenarios/<name>.toml`` for a bare name, or a TOML file at a path.

    The scenario's name defaults to the file's stem.
    """
    text, label, stem = _read_source(name_or_path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{label}: invalid TOML: {e}") from None
    try:
        return scenario_from_dict(data, default_name=stem)
    except ScenarioError as e:
        raise ScenarioError(f"{label}: {e}") from None


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``sim/scenarios/``."""
    names = (e.name for e in _SCENARIOS.iterdir())
    return sorted(n.removesuffix(".toml") for n in names if n.endswith(".toml"))


def _read_source(name_or_path: str | Path) -> tuple[str, str, str]:
    s = str(name_or_path)
    if isinstance(name_or_path, Path) or "/" in s or s.endswith(".toml"):
        path = Path(name_or_path)
        try:
            return path.read_text(encoding="utf-8"), str(path), path.stem
        except OSError as e:
            raise ScenarioError(f"{path}: cannot read: {e.strerror}") from None
    entry = _SCENARIOS.joinpath(s + ".toml")
    if not entry.is_file():
        raise ScenarioError(f"unknown scenario {s!r} (available: {', '.join(list_scenarios())})")
    return entry.read_text(encoding="utf-8"), s + ".toml", s


def _reject_unknown(section: str, table: Mapping, known: set[str]) -> None:
    for key in table:
        if key not in known:
            raise ScenarioError(
                f"{_key(section, key)}: unknown key (known: {', '.join(sorted(known))})"
            )


def _reject_other_policy_keys(camera: Mapping) -> None:
    policy = camera.get("pan_policy", CameraSpec.pan_policy)
    for owner, keys in _POLICY_KEYS.items():
        for key in keys:
            if key in camera and owner != policy:
                raise ScenarioError(
                    f"camera.{key}: only used with pan_policy = {owner!r}, "
                    f"but pan_policy is {policy!r}"
                )


def _key(section: str, name: str) -> str:
    return f"{section}.{name}" if section else name


def _interval(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    return f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


def _check_number(key, value, lo, hi, lo_open=False, hi_open=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{key}: expected a number, got {value!r}")
    v = float(value)
    inside = (lo < v if lo_open else lo <= v) and (v < hi if hi_open else v <= hi)
    if not (math.isfinite(v) and inside):
        raise ScenarioError(
            f"{key}: must be in {_interval(lo, hi, lo_open, hi_open)}, got {value!r}"
        )
    return v


def _number(spec, section, name, lo, hi, lo_open=False, hi_open=False) -> None:
    """Check a float field of a frozen spec, and store it as a float (TOML gives ints too)."""
    v = _check_number(_key(section, name), getattr(spec, name), lo, hi, lo_open, hi_open)
    object.__setattr__(spec, name, v)


def _integer(spec, section, name, lo, hi) -> None:
    value = getattr(spec, name)
    key = _key(section, name)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(f"{key}: expected an integer, got {value!r}")
    if not lo <= value <= hi:
        raise ScenarioError(f"{key}: must be in [{lo}, {hi}], got {value}")
