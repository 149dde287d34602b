"""Input adapters. ``IMU_SOURCES``: every IMU source by name, the one place that lists them.

A factory takes ``(keys, inbox, section)``: the wire keys, the shared inbox, and a function
from a configuration section's name to its dict; it imports its driver lazily, so choosing one
source never loads another's libraries (pymavlink, the simulator).
"""
from __future__ import annotations

from typing import Callable


def _zenoh(session, keys, inbox, section):
    from .zenoh_input import ZenohInput

    return ZenohInput(session, keys.input("imu"), "imu", "imu:zenoh", inbox)


def _sim(session, keys, inbox, section):
    from .sim_source import SimImuDriver

    s = section("sim")
    return SimImuDriver(inbox, s["scenario"], s["seed"], s["speed"], s["epoch"])


def _mavlink(session, keys, inbox, section):
    from .mavlink_imu import MavlinkImuDriver

    m = section("mavlink")
    return MavlinkImuDriver(inbox, m["url"], rate_hz=m["rate_hz"], fallback_after=m["fallback_after"],
                            odometry_rate_hz=m["odometry_rate_hz"], system_id=m["system_id"],
                            link_timeout=m["link_timeout"], retry_preferred_every=m["retry_preferred_every"],
                            gimbal_pan=m["gimbal_pan"])


#: name -> (factory, what it is)
IMU_SOURCES: dict[str, tuple[Callable, str]] = {
    "zenoh": (_zenoh, "samples on <prefix>/<vehicle>/imu"),
    "sim": (_sim, "the in-process simulator"),
    "mavlink": (_mavlink, "an autopilot or SITL over MAVLink"),
}
