"""The command-line tools against a secured service: `bslam health` (the container's health
check) with a viewer's credentials passes, without them it is refused; and a tool session
listens on loopback only (zenoh's default for a peer would be every interface)."""
import asyncio
import json
import subprocess
import sys

import pytest

from service import config
from service.loop import Service
from service.session import client_config, zenoh_config

from .zsec import free_port, passwords, render


def test_a_tool_session_listens_on_loopback_only():
    conf = zenoh_config(client_config(["tcp/127.0.0.1:7447"]))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    svc_conf = zenoh_config({"mode": "peer", "listen": [], "connect": ["tcp/127.0.0.1:7447"]})
    assert json.loads(svc_conf.get_json("listen/endpoints")) == []


@pytest.mark.asyncio
async def test_health_probe_with_a_viewers_credentials(pki, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zconf = render("service-acl-usrpwd.json5", pki, tmp_path)
    cfg = config.load(env={}, overrides={"zenoh": {"listen": endpoint, "config_file": str(zconf)}})
    viewer = tmp_path / "viewer.json5"
    text = render("client-usrpwd.json5", pki, tmp_path).read_text()
    viewer.write_text(text.replace("REPLACE-ME", passwords(pki)["bslam-viewer"]))
    svc = Service(cfg)
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    try:
        await asyncio.wait_for(svc.started.wait(), 10)

        def probe(*extra):
            return subprocess.run([sys.executable, "-m", "service", "health", "--connect", endpoint,
                                   "--timeout", "3", *extra], capture_output=True, text=True, timeout=60)

        ok = await asyncio.to_thread(probe, "--zenoh-config", str(viewer))
        assert ok.returncode == 0 and "ok: waiting_for_imu" in ok.stdout, ok.stderr[-2000:]
        refused = await asyncio.to_thread(probe)
        assert refused.returncode != 0
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
