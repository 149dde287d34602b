"""The measurement registry: one entry per input kind, from its name to everything it needs.

An entry names the record kind (also the key leaf: ``<prefix>/<vehicle>/<kind>``), the sample
type, the wire decoder (which validates) and encoder, and the estimator models it offers: a
motion model (a propagation input) and/or an update model. The fusion buffer, the sequencer,
the engine, the recorder and replay, the status records and the evaluation handle every
registered kind alike, in time order. Adding a sensor: a model module (its sample type and
Jacobians, in ``service/estimator``) and one ``SENSORS.register(...)`` (see docs/extending.md).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterator

from . import protocol
from .estimator.bearing_update import BearingUpdate
from .estimator.body_velocity import BodyVelocityUpdate
from .estimator.measurement import MotionModel, UpdateModel
from .estimator.odometry import OdometryMotion
from .estimator.propagator import ImuMotion
from .samples import BearingFrame, ImuSample, OdometrySample


@dataclass(frozen=True)
class Sensor:
    """``motion`` and ``update`` are model factories: they take the service configuration
    (``ServiceConfig``: ``.filter``, ``.section``) and return the model."""

    kind: str  # record kind and key leaf
    sample_type: type
    decode: Callable[[bytes], list]  # payload -> samples; raises protocol.ProtocolError
    encode: Callable[[list], bytes]  # samples -> payload
    #: Counter prefix of its rejections and acceptances (``frame_late``, ``imu_time_jump``).
    label: str = ""
    motion: Callable[[Any], MotionModel] | None = None
    update: Callable[[Any], UpdateModel] | None = None
    #: One sample per exposure: another within ``health.min_frame_interval`` is a duplicate.
    dedupe: bool = False
    #: Its silence raises ``camera_stale`` (once it has been heard from).
    camera: bool = False

    def __post_init__(self) -> None:
        protocol.check_key_part("sensor kind", self.kind)
        if "/" in self.kind:
            raise ValueError(f"sensor kind {self.kind!r}: one key chunk")
        if self.motion is None and self.update is None:
            raise ValueError(f"sensor {self.kind!r}: needs a motion model, an update model, or both")
        if not self.label:
            object.__setattr__(self, "label", self.kind)


class Registry:
    def __init__(self) -> None:
        self._by_kind: dict[str, Sensor] = {}
        self._by_type: dict[type, Sensor] = {}

    def register(self, sensor: Sensor) -> Sensor:
        if sensor.kind in self._by_kind:
            raise ValueError(f"sensor kind {sensor.kind!r} is already registered")
        if sensor.sample_type in self._by_type:
            raise ValueError(f"sample type {sensor.sample_type.__name__} is already registered")
        self._by_kind[sensor.kind] = sensor
        self._by_type[sensor.sample_type] = sensor
        return sensor

    def copy(self) -> "Registry":
        r = Registry()
        for s in self:
            r.register(s)
        return r

    def __getitem__(self, kind: str) -> Sensor:
        return self._by_kind[kind]

    def get(self, kind: Any) -> Sensor | None:
        return self._by_kind.get(kind) if isinstance(kind, str) else None

    def of(self, sample: Any) -> Sensor:
        """The entry of a sample (KeyError for an unregistered type)."""
        return self._by_type[type(sample)]

    def __iter__(self) -> Iterator[Sensor]:
        return iter(self._by_kind.values())

    def __contains__(self, kind: object) -> bool:
        return kind in self._by_kind

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(self._by_kind)

    def models(self, cfg: Any) -> tuple[MotionModel, list[UpdateModel]]:
        """The filter's models for a ``ServiceConfig``: ``filter.motion`` drives the prediction;
        every other kind with an update model is fused (so wheel odometry is the motion input of
        a robot without an IMU, and a velocity measurement beside one)."""
        motion = cfg.motion_input
        m = self.get(motion)
        if m is None or m.motion is None:
            choices = ", ".join(s.kind for s in self if s.motion is not None)
            raise ValueError(f"motion input {motion!r}: not a registered motion source ({choices})")
        updates = [s.update(cfg) for s in self if s.update is not None and s.kind != motion]
        return m.motion(cfg), updates


def _odometry_motion(cfg) -> OdometryMotion:
    o = cfg.section("odometry")
    return OdometryMotion((o["speed_density"], o["yaw_rate_density"], o["lateral_density"]),
                          (o["speed_scale"], o["yaw_rate_scale"]))


def _body_velocity(cfg) -> BodyVelocityUpdate:
    o = cfg.section("odometry")
    return BodyVelocityUpdate(o["sigma_forward"], o["sigma_lateral"])


SENSORS = Registry()
SENSORS.register(Sensor(
    "imu", ImuSample, protocol.decode_imu, protocol.encode_imu,
    motion=lambda cfg: ImuMotion(cfg.filter.imu_density)))
SENSORS.register(Sensor(
    "bearings", BearingFrame, lambda p: [protocol.decode_bearings(p)],
    lambda frames: protocol.encode_bearings(frames[0]), label="frame",
    update=lambda cfg: BearingUpdate(cfg.section("filter")["sigma_range"]), dedupe=True, camera=True))
# Wheel odometry: the motion input of a robot without an IMU (filter.motion = "odometry"), and
# a body-velocity measurement beside one.
SENSORS.register(Sensor(
    "odometry", OdometrySample, protocol.decode_odometry, protocol.encode_odometry,
    motion=_odometry_motion, update=_body_velocity))
