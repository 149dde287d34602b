"""A zenoh session from the configuration (explicit endpoints, scouting off by default)."""
from __future__ import annotations

import json
import logging

log = logging.getLogger("bslam")


def zenoh_config(z: dict):
    import zenoh

    if z.get("config_file"):
        conf = zenoh.Config.from_file(z["config_file"])
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(z.get("mode", "peer")))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(z.get("multicast_scouting", False))))
    if z.get("listen"):
        conf.insert_json5("listen/endpoints", json.dumps(list(z["listen"])))
    if z.get("connect"):
        conf.insert_json5("connect/endpoints", json.dumps(list(z["connect"])))
    return conf


def open_session(z: dict):
    import zenoh

    try:
        return zenoh.open(zenoh_config(z))
    except Exception as e:
        # Failed authentication and a dead client endpoint both surface as this: say which config.
        raise RuntimeError(
            f"cannot open a zenoh session (mode {z.get('mode')}, listen {z.get('listen')}, "
            f"connect {z.get('connect')}): {e}"
        ) from None


def client_config(connect: list[str]) -> dict:
    """What a tool (echo, sim, record) uses to reach a running service."""
    return {"mode": "peer", "listen": [], "connect": connect, "multicast_scouting": False}
