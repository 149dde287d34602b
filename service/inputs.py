"""The service's input side: every driver feeding one bounded inbox, in arrival order.

The IMU comes from the configured source (``drivers.IMU_SOURCES``); every other registered
kind (service/sensors.py) is read from its zenoh key. What a driver can do beyond giving
records (a gimbal's pan, taking the estimate back, a link's health) it declares in
``capabilities``; nothing here probes for attributes.
"""
from __future__ import annotations

from drivers import IMU_SOURCES
from drivers.base import ESTIMATE_SINK, LINK_HEALTH, PAN_SOURCE, Inbox
from drivers.zenoh_input import ZenohInput

from . import protocol
from .config import ServiceConfig
from .sensors import SENSORS, Registry


class Inputs:
    def __init__(self, cfg: ServiceConfig, session, sensors: Registry = SENSORS):
        lp = cfg.section("loop")
        self.inbox = Inbox(lp["inbox_max_records"], lp["inbox_max_bytes"], protocol.MAX_PAYLOAD_BYTES)
        factory, _ = IMU_SOURCES[cfg.section("imu")["source"]]
        self.imu = factory(session, cfg.keys, self.inbox, cfg.section)
        self.drivers = [self.imu] + [
            ZenohInput(session, cfg.keys.input(s.kind), s.kind, f"{s.kind}:zenoh", self.inbox)
            for s in sensors if s.kind != "imu"]
        pans = [d for d in self.drivers if PAN_SOURCE in d.capabilities]
        self._pan_at = pans[0].pan.at if pans else None
        self.estimate_sinks = [d for d in self.drivers if ESTIMATE_SINK in d.capabilities]
        self.links = [d for d in self.drivers if LINK_HEALTH in d.capabilities]

    def pump(self) -> None:
        for d in self.drivers:
            d.pump()

    def pop(self) -> tuple[str, bytes] | None:
        """The oldest record; a frame without a pan gets the gimbal's here, before it is
        recorded, so a replay is exact."""
        item = self.inbox.pop()
        if item is not None and item[0] == "bearings" and self._pan_at is not None:
            item = (item[0], protocol.fill_pan(item[1], self._pan_at))
        return item

    def __len__(self) -> int:
        return len(self.inbox)

    def stats(self) -> dict:
        return {**{d.name: d.stats() for d in self.drivers}, "inbox": self.inbox.stats()}

    def close(self) -> None:
        for d in self.drivers:
            d.close()
