"""The container, for real: build the image, run it, feed it simulated inputs from outside.

Needs root and a container engine (.ci/container.sh installs and starts one, and builds the
image). Where that cannot work, set BSLAM_SKIP_CONTAINER=1 to skip; otherwise a failure to
start the engine fails this test loudly.
"""
import asyncio
import dataclasses
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from service import protocol
from service.session import client_config, open_session
from sim.publishers import SimPublisher
from sim.scenario import load_scenario
from sim.simulate import simulate
from tests.service.conftest import free_port
from tests.service.test_e2e import position_errors

ROOT = Path(__file__).resolve().parents[2]
IMAGE = "bearing-slam:test"

pytestmark = pytest.mark.skipif(os.environ.get("BSLAM_SKIP_CONTAINER") == "1", reason="BSLAM_SKIP_CONTAINER=1")


@pytest.fixture(scope="module")
def image():
    proc = subprocess.run(["bash", str(ROOT / ".ci" / "container.sh"), "-t", IMAGE],
                          capture_output=True, text=True, timeout=1800)
    if proc.returncode != 0:
        pytest.fail(
            "CONTAINER ENGINE OR IMAGE BUILD FAILED (set BSLAM_SKIP_CONTAINER=1 only where no engine "
            f"can run):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}",
            pytrace=False,
        )
    return IMAGE


def docker(*args, timeout=120, check=True):
    return subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout, check=check)


def wait_health(name, timeout=90):
    deadline = time.monotonic() + timeout
    status = None
    while time.monotonic() < deadline:
        status = docker("inspect", "-f", "{{.State.Health.Status}}", name, check=False).stdout.strip()
        if status == "healthy":
            return status
        time.sleep(1)
    return status


def test_the_image_serves_the_estimator(image):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    name = f"bslam-test-{port}"
    docker("run", "-d", "--rm", "--name", name, "--network", "host",
           "-e", f"BSLAM_LISTEN={endpoint}", "-e", "BSLAM_LOOP_LATENCY=1.0",
           "--health-interval", "2s", image)
    try:
        user = docker("exec", name, "id", "-u").stdout.strip()
        assert user != "0", "the service must not run as root"
        assert wait_health(name) == "healthy"
        session = open_session(client_config([endpoint]))
        keys = protocol.Keys()
        states, truths, maps = [], [], []
        subs = [
            session.declare_subscriber(keys.state, lambda s: states.append(protocol.unpack(s.payload.to_bytes()))),
            session.declare_subscriber(keys.truth, lambda s: truths.append(protocol.unpack(s.payload.to_bytes()))),
            session.declare_subscriber(keys.map, lambda s: maps.append(protocol.unpack(s.payload.to_bytes()))),
        ]
        run = simulate(dataclasses.replace(load_scenario("densemap"), duration_max=30.0), 7)
        pub = SimPublisher(session, keys, run, speed=5.0)
        asyncio.run(pub.run_realtime())
        time.sleep(1.0)
        errs = position_errors(states, truths)
        assert errs.size > 20 and np.sqrt(np.mean(errs**2)) < 3.0, errs
        assert maps and len(maps[-1]["landmarks"]) >= 10
        pub.close()
        for s in subs:
            s.undeclare()
        session.close()
        # SIGTERM from `docker stop`: the service shuts down cleanly as PID 1.
        docker("stop", "-t", "10", name)
    finally:
        docker("rm", "-f", name, check=False)
