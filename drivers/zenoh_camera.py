"""Pan-tilt camera frames published on ``<prefix>/<vehicle>/bearings``."""
from __future__ import annotations

from .zenoh_input import ZenohInput


class ZenohCameraDriver(ZenohInput):
    def __init__(self, session, keys, inbox):
        super().__init__(session, keys.bearings, "bearings", "camera:zenoh", inbox)
