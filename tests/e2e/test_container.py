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
    volume = f"bslam-test-state-{port}"
    env = {e.partition("=")[0]: e.partition("=")[2] for e in
           docker("image", "inspect", "-f", "{{range .Config.Env}}{{println .}}{{end}}", image).stdout.split()}
    assert env["BSLAM_LISTEN"] == "tcp/127.0.0.1:7447", "by default the service listens on loopback only"
    # Read-only root filesystem: the checkpoint volume is the only place it writes.
    docker("run", "-d", "--rm", "--name", name, "--network", "host", "--read-only",
           "-v", f"{volume}:/var/lib/bslam", "-e", "BSLAM_CHECKPOINT_INTERVAL=1.0",
           "-e", f"BSLAM_LISTEN={endpoint}", "-e", "BSLAM_LOOP_LATENCY=1.0",
           "--health-interval", "2s", image)
    try:
        user = docker("exec", name, "id", "-u").stdout.strip()
        assert user != "0", "the service must not run as root"
        # The image has no git, yet knows the revision it was built from (service/REVISION).
        rev = docker("exec", name, "python3", "-c", "from service.buildinfo import git_revision; print(git_revision())").stdout.strip()
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
        assert head and rev.startswith(head), (rev, head)
        assert docker("exec", name, "touch", "/home/bslam/x", check=False).returncode != 0  # read-only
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
        # SIGTERM from `docker stop`: the service shuts down cleanly as PID 1, and its last
        # checkpoint (the map) is on the volume for the next start (`--resume` is the default).
        docker("stop", "-t", "10", name)
        n_map = len(maps[-1]["landmarks"])
        name = f"{name}-resumed"  # the first one's --rm removal may still be under way
        docker("run", "-d", "--rm", "--name", name, "--network", "host", "--read-only",
               "-v", f"{volume}:/var/lib/bslam", "-e", f"BSLAM_LISTEN={endpoint}", image)
        session = open_session(client_config([endpoint]))
        try:
            restored = []
            deadline = time.monotonic() + 60
            while not restored and time.monotonic() < deadline:
                restored = [protocol.unpack(r.ok.payload.to_bytes()) for r in session.get(keys.map, timeout=2.0) if r.ok is not None]
                time.sleep(0.5)
            assert restored and len(restored[0]["landmarks"]) >= n_map - 1, "the map was not restored"
        finally:
            session.close()
        docker("stop", "-t", "10", name)
    finally:
        docker("rm", "-f", name, check=False)
        docker("volume", "rm", "-f", volume, check=False)
