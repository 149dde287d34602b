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
    if z.get("listen") or not z.get("config_file"):
        # No endpoints means none: zenoh's own default for a peer is to listen on every
        # interface (a random port), which would open a session meant for loopback to the
        # network. A configuration file keeps its own endpoints unless some are given.
        conf.insert_json5("listen/endpoints", json.dumps(list(z.get("listen") or [])))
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


def client_config(connect: list[str], config_file: str | None = None) -> dict:
    """What a tool (echo, sim, record, health) uses to reach a running service: a peer that
    listens on loopback only, on a port of its own (peers on one machine find each other's
    endpoints through the service's gossip and link directly: a tool's queries to another
    tool, such as the simulator's truth, need that); ``config_file`` (or ``BSLAM_TOOL_ZENOH_CONFIG``) is a zenoh configuration
    with the tool's own credentials, for a secured service (docs/security.md)."""
    import os

    return {"mode": "peer", "listen": ["tcp/127.0.0.1:0"], "connect": connect, "multicast_scouting": False,
            "config_file": config_file or os.environ.get("BSLAM_TOOL_ZENOH_CONFIG", "")}
