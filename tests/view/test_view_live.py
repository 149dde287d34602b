"""``bslam view`` for real: a service, the simulator and the view as separate processes on a
loopback zenoh network, the view opened in headless chromium while the run plays (a
screenshot, checked for what the viewer drew), its ``--save`` recording read back with
rerun's own reader, and ``--open`` serving that recording again.

The browser is Debian's chromium, installed by this test's setup when missing (root and
apt-get, as the container test installs its engine); only where it cannot be installed is the
browser test skipped, with the reason. The screenshot is kept at out/view/view.png (the
README's figure, docs/figures/view.png, is a copy of it).
"""
import collections
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun", reason="the view extra (rerun-sdk) is not installed")

from service import protocol  # noqa: E402
from service.session import client_config, open_session  # noqa: E402
from service.view_model import CANDIDATE, ESTIMATE, FATE_COLOURS, LANDMARK, TRUTH  # noqa: E402
from tests.service.conftest import free_port  # noqa: E402
from tests.view.browser import Browser, ensure_chromium  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SPEED = 4.0  # faster starves a service that shares two busy cores with the browser
MIN_LANDMARKS = 8  # the run plays until the service has mapped this many (~15 s on an idle machine)
PLAY_MAX_S = 150.0  # or this many wall seconds have passed (a starved service lags far behind)
RENDER_WAIT_S = 120.0  # then at most this long for the browser to draw the map
PY = [sys.executable, "-m", "service"]


def start(args, log: Path, **kw):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    return subprocess.Popen(PY + args, env=env, stdout=kw.pop("stdout", open(log, "w")),
                            stderr=subprocess.STDOUT if "stdout" not in kw else open(log, "w"), text=True, **kw)


def stop(proc, timeout=15):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return proc.returncode


def wait_for_address(proc, timeout=60.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if "open http" in line:
            return line.split("open ", 1)[1].strip()
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"bslam view printed no address (exit {proc.poll()})")


def colour_pixels(img: np.ndarray, rgb, tol=40) -> int:
    return int(np.sum(np.all(np.abs(img[..., :3].astype(int) - rgb) <= tol, axis=-1)))


def screenshot_stats(path: Path) -> dict:
    from PIL import Image

    img = np.asarray(Image.open(path).convert("RGB"))
    h, w, _ = img.shape
    grey = img.mean(axis=2)
    # The map view: the blueprint's left 3/5, above the status table (which starts at 0.8 h).
    map_area = img[int(0.06 * h):int(0.79 * h), : int(0.58 * w)]
    return {
        "size": (w, h),
        "grey_std": float(grey.std()),
        "colours": int(len(np.unique(img.reshape(-1, 3), axis=0))),
        "map": {name: colour_pixels(map_area, rgb) for name, rgb in
                [("landmark", LANDMARK), ("estimate", ESTIMATE), ("truth", TRUTH), ("candidate", CANDIDATE),
                 *[(f"ray_{k}", v) for k, v in FATE_COLOURS.items()]]},
    }


def map_drawn(m: dict) -> bool:
    """What only the data draws, in the map view: landmarks and their ellipses (orange), the
    estimate (blue), the truth (grey), rays of fused bearings (green)."""
    return m["landmark"] > 150 and m["estimate"] > 50 and m["truth"] > 50 and m["ray_fused"] > 10


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    out = tmp_path_factory.mktemp("view")
    shots = ROOT / "out" / "view"
    shots.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    web, grpc = free_port(), free_port()
    rrd = out / "run.rrd"
    service = start(["run", "--listen", endpoint, "--latency", str(0.15 * SPEED)], out / "service.log")
    time.sleep(1.5)
    view = start(["view", "--connect", endpoint, "--web-port", str(web), "--grpc-port", str(grpc), "--save", str(rrd)],
                 out / "view.log", stdout=subprocess.PIPE)
    result = {"out": out, "rrd": rrd, "browser": None, "why_no_browser": None}
    session = None
    sim = None
    try:
        result["address"] = wait_for_address(view)
        session = open_session(client_config([endpoint]))
        maps = []
        sub = session.declare_subscriber(protocol.Keys().map, lambda s: maps.append(protocol.unpack(s.payload.to_bytes())))
        with urllib.request.urlopen(result["address"], timeout=10) as r:
            result["page"] = (r.status, r.read().decode("utf-8", "replace"))
        chromium, why = ensure_chromium()
        browser = None
        if chromium is None:
            result["why_no_browser"] = why
        else:
            # The page first (its WebAssembly takes a while to start on a busy machine), then the run.
            browser = Browser(chromium, width=1200, height=760)
            t0 = time.monotonic()
            browser.open(result["address"])
            while time.monotonic() - t0 < 60 and not browser.evaluate("!!document.querySelector('canvas')"):
                browser.pump(1.0)
            # The first frame compiles the viewer's shaders in software (~50 s on two busy cores;
            # later screenshots take 2-3 s): a first screenshot waits for it.
            while True:
                browser.screenshot(str(shots / "view-empty.png"))
                ui = screenshot_stats(shots / "view-empty.png")["colours"]
                if ui > 300 or time.monotonic() - t0 > RENDER_WAIT_S + 60:
                    break  # the viewer's panels, not its loading screen
                browser.pump(2.0)
            print(f"viewer drawn after {time.monotonic() - t0:.1f} s ({ui} colours)", flush=True)
        sim = start(["sim", "--connect", endpoint, "--speed", str(SPEED), "--linger", "30"], out / "sim.log")
        t0 = time.monotonic()
        while time.monotonic() - t0 < PLAY_MAX_S and (not maps or len(maps[-1]["landmarks"]) < MIN_LANDMARKS):
            browser.pump(1.0) if browser else time.sleep(1.0)
        print(f"{len(maps[-1]['landmarks']) if maps else 0} landmarks mapped after {time.monotonic() - t0:.1f} s", flush=True)
        if browser is not None:
            try:
                t0 = time.monotonic()
                shot = shots / "view.png"
                # A loaded machine's software rasterizer falls behind the stream: look again until
                # the map is drawn, or RENDER_WAIT_S has passed (then the test says what it saw).
                while True:
                    browser.screenshot(str(shot))
                    stats = screenshot_stats(shot)
                    waited = time.monotonic() - t0
                    print(f"screenshot after {waited:.1f} s of the run: {stats['map']}", flush=True)
                    if map_drawn(stats["map"]) or waited > RENDER_WAIT_S:
                        break
                    browser.pump(3.0)
                result["browser"] = {
                    "shot": shot,
                    "stats": stats,
                    "console": list(browser.console),
                    "exceptions": list(browser.exceptions),
                    "canvas": browser.evaluate("(() => { const c = document.querySelector('canvas');"
                                               " return c ? [c.width, c.height] : null; })()"),
                    "webgl2": browser.evaluate("!!document.createElement('canvas').getContext('webgl2')"),
                }
            finally:
                browser.close()
        t1 = time.monotonic()
        stop(sim)
        stop(service)  # SIGTERM: it publishes its last state and map
        time.sleep(1.0)
        print(f"sim and service stopped in {time.monotonic() - t1:.1f} s", flush=True)
        sub.undeclare()
        result["final_map"] = maps[-1] if maps else None
    finally:
        if sim is not None:
            stop(sim)
        stop(service)
        t1 = time.monotonic()
        result["view_exit"] = stop(view)
        print(f"view stopped in {time.monotonic() - t1:.1f} s", flush=True)
        result["view_log"] = (view.stdout.read() if view.stdout else "") + (out / "view.log").read_text()
        if session is not None:
            session.close()
    yield result


def test_the_view_serves_the_viewer_page(live):
    status, html = live["page"]
    assert status == 200
    assert "Rerun" in html and "re_viewer" in html  # the web viewer's own page, not an error page
    assert live["address"].startswith("http://127.0.0.1:") and "rerun%2Bhttp" in live["address"]


def test_the_browser_renders_the_map_and_the_series(live):
    if live["browser"] is None:
        pytest.skip(f"no browser: {live['why_no_browser']}")
    b = live["browser"]
    s = b["stats"]
    print("screenshot", b["shot"], s)
    assert b["webgl2"], "no WebGL2 in headless chromium (SwiftShader flags?)"
    assert b["canvas"] and b["canvas"][0] > 500, f"the viewer drew no canvas: {b['canvas']}"
    assert not b["exceptions"], b["exceptions"][:3]
    errors = [t for lvl, t in b["console"] if lvl == "error" and "Failed to fetch" not in t
              and "ERR_NAME_NOT_RESOLVED" not in t and "ERR_INCOMPLETE_CHUNKED_ENCODING" not in t]
    # Expected errors: the page's fetches to the internet (fonts, examples) fail here, and the
    # data stream is cut when the view stops; anything else is the viewer failing.
    assert not errors, errors[:5]
    assert s["grey_std"] > 5 and s["colours"] > 500, f"a blank or uniform page: {s}"
    assert map_drawn(s["map"]), s["map"]


def test_the_saved_recording_holds_the_run(live):
    import rerun as rr

    assert live["view_exit"] == 0, live["view_log"][-2000:]
    reader = rr.chunk.RrdReader(str(live["rrd"]))
    rows = collections.Counter()
    last = {}
    for chunk in reader.stream():
        path = str(chunk.entity_path)
        rows[path] += chunk.num_rows
        last[path] = chunk
    print({k: v for k, v in sorted(rows.items())})
    for path, least in [("/map/estimate/vehicle", 100), ("/map/estimate/ellipse", 100), ("/map/estimate/trajectory", 10),
                        ("/map/landmarks/points", 20), ("/map/landmarks/ellipses", 20), ("/map/initializing", 20),
                        ("/map/camera/fov", 50), ("/map/camera/fused", 50), ("/map/camera/initializer", 50),
                        ("/map/truth/trajectory", 10), ("/map/truth/landmarks", 1), ("/plots/nis/frame_mean", 20),
                        ("/plots/sigma/position_m", 100), ("/plots/sigma/error_m", 100), ("/plots/loop/rate_hz", 5),
                        ("/plots/misses/deadline_misses", 5), ("/log/status", 1)]:
        assert rows[path] >= least, (path, rows[path])
    # The last map drawn is the service's last map (published at its shutdown).
    final = live["final_map"]
    assert final and final["landmarks"]
    rb = last["/map/landmarks/points"].to_record_batch()
    labels = rb.column("Points2D:labels").to_pylist()[-1]
    assert labels == [str(r[0]) for r in final["landmarks"]]
    truth = last["/map/truth/landmarks"].to_record_batch().column("Points2D:positions").to_pylist()[-1]
    assert len(truth) == 35  # webmap's landmarks


def test_a_saved_recording_is_served_again(live, tmp_path):
    web, grpc = free_port(), free_port()
    proc = start(["view", "--open", str(live["rrd"]), "--web-port", str(web), "--grpc-port", str(grpc), "--duration", "600"],
                 tmp_path / "open.log", stdout=subprocess.PIPE)
    try:
        address = wait_for_address(proc)
        with urllib.request.urlopen(address, timeout=10) as r:
            assert r.status == 200 and "re_viewer" in r.read().decode("utf-8", "replace")
        chromium, why = ensure_chromium()
        if chromium is None:
            pytest.skip(f"served; no browser to look at it: {why}")
        browser = Browser(chromium, width=1200, height=760)
        shot = ROOT / "out" / "view" / "view-open.png"
        try:
            browser.open(address)
            t0 = time.monotonic()
            while True:  # the first screenshot waits for the viewer's first frame (see above)
                browser.screenshot(str(shot))
                m = screenshot_stats(shot)["map"]
                print(f"screenshot after {time.monotonic() - t0:.1f} s: {m}", flush=True)
                # The recording's data, drawn: the true landmarks (static, so shown at any
                # time) and the estimate (played from the start).
                if (m["truth"] > 50 and m["estimate"] > 20) or time.monotonic() - t0 > RENDER_WAIT_S + 60:
                    break
                browser.pump(3.0)
        finally:
            browser.close()
        assert m["truth"] > 50 and m["estimate"] > 20, m
    finally:
        assert stop(proc) == 0


def test_a_missing_recording_is_a_clear_error(tmp_path):
    proc = subprocess.run(PY + ["view", "--open", str(tmp_path / "nope.rrd"), "--web-port", str(free_port()),
                                "--grpc-port", str(free_port())], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "cannot read" in proc.stderr and "nope.rrd" in proc.stderr


@pytest.mark.parametrize("flag", ["--grpc-port", "--web-port"])
def test_a_port_in_use_is_a_clear_error(flag):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        ports = {"--grpc-port": str(free_port()), "--web-port": str(free_port()), flag: str(port)}
        proc = subprocess.run(PY + ["view", "--connect", f"tcp/127.0.0.1:{free_port()}", "--duration", "1",
                                    *[x for kv in ports.items() for x in kv]],
                              capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert f"{port} ({flag})" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
