"""IMU samples published on ``<prefix>/<vehicle>/imu`` (the protocol's IMU message)."""
from __future__ import annotations

from .zenoh_input import ZenohInput


class ZenohImuDriver(ZenohInput):
    def __init__(self, session, keys, inbox):
        super().__init__(session, keys.imu, "imu", "imu:zenoh", inbox)
