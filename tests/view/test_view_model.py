"""The view's translation (service/view_model.py), without a browser or zenoh: the messages of
a real estimator run on simulated data in, Rerun entities out, checked against the messages."""
import math

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="the view extra (rerun-sdk) is not installed")

from hypothesis import example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from service import config, protocol  # noqa: E402
from service.engine import Engine  # noqa: E402
from service.view_model import FATE_COLOURS, ViewModel, ellipse, fate  # noqa: E402
from sim.simulate import simulate  # noqa: E402


def values(batch):
    return [] if batch is None else batch.as_arrow_array().to_pylist()


def latest(logs):
    """The last item logged per entity path."""
    out = {}
    for it in logs:
        out[it.path] = it
    return out


@pytest.fixture(scope="module")
def run():
    """40 s of the webmap scenario through the real engine: every message it would publish."""
    sim = simulate("webmap", 0)
    engine = Engine(config.load(env={}), log_interval=math.inf)
    msgs = [("truth_map", protocol.truth_map_message(sim.landmarks, sim.scenario.camera))]
    next_truth = 0.0
    for i, ev in enumerate(sim.events()):
        if ev.t > 40.0:
            break
        if hasattr(ev, "obs"):
            engine.ingest("bearings", protocol.encode_bearings(ev))
        else:
            engine.ingest("imu", protocol.encode_imu([ev]))
        while next_truth <= ev.t:
            msgs.append(("truth", protocol.truth_message(next_truth, sim.truth_at(next_truth))))
            next_truth += 0.1
        for r in engine.take_results():
            msgs.append(("status", protocol.status_message(r.t, r.statuses, r.sample)))
        if i % 5 == 0:
            msgs.append(("state", engine.state_message()))
        if i % 50 == 0:
            msgs.append(("map", engine.map_message()))
    engine.finish()
    msgs.append(("state", engine.state_message()))
    msgs.append(("map", engine.map_message()))
    return sim, msgs


def test_a_run_becomes_the_entities_it_shows(run):
    sim, msgs = run
    vm = ViewModel()
    logs = vm.static()
    for leaf, m in msgs:
        logs += vm.on(leaf, m)
    last = latest(logs)
    final_map = [m for leaf, m in msgs if leaf == "map"][-1]
    final_state = [m for leaf, m in msgs if leaf == "state"][-1]
    assert final_map["landmarks"], "the run mapped nothing: the test would check nothing"

    # Mapped landmarks: one point and one ellipse each, labelled with their ids.
    pts = last["map/landmarks/points"].item
    assert values(pts.labels) == [str(r[0]) for r in final_map["landmarks"]]
    assert np.allclose(values(pts.positions), [r[1:3] for r in final_map["landmarks"]], atol=1e-4)
    assert len(values(last["map/landmarks/ellipses"].item.strips)) == len(final_map["landmarks"])
    # Candidates: those with a best pair, at its estimate.
    placed = [r for r in final_map["initializing"] if r[2] is not None]
    cand = last["map/initializing"].item
    assert len(values(cand.positions)) == len(placed)
    # The current pose and its ellipse around it; the time is the message's.
    veh = last["map/estimate/vehicle"]
    assert veh.t == final_state["t"]
    assert np.allclose(values(veh.item.positions), [[final_state["x"], final_state["y"]]], atol=1e-4)
    strip = np.array(values(last["map/estimate/ellipse"].item.strips)[0])
    assert np.allclose(strip.mean(axis=0), [final_state["x"], final_state["y"]], atol=0.05)
    # The trajectory holds the path so far; truth is shown (35 landmarks in webmap).
    assert len(values(last["map/estimate/trajectory"].item.strips)[0]) > 100
    assert len(values(last["map/truth/landmarks"].item.positions)) == len(sim.landmarks) == 35
    assert len(values(last["map/truth/trajectory"].item.strips)[0]) > 100
    # The camera's field of view is the simulator's (from the truth map), not the default.
    assert vm.fov == pytest.approx(sim.scenario.camera.fov)
    # Series: NIS, sigma, error against truth (small: the filter tracks).
    for path in ("plots/nis/frame_mean", "plots/sigma/position_m", "plots/sigma/error_m", "plots/map/landmarks"):
        assert path in last, path
    errors = [values(it.item.scalars)[0] for it in logs if it.path == "plots/sigma/error_m" and it.t is not None]
    assert np.median(errors) < 2.0


def test_the_bearings_of_a_frame_are_rays_coloured_by_fate(run):
    _, msgs = run
    vm = ViewModel()
    checked = {k: 0 for k in FATE_COLOURS}
    for leaf, m in msgs:
        logs = vm.on(leaf, m)
        if leaf != "status" or vm.pose is None:
            continue
        last = latest(logs)
        x, y, psi = vm.pose
        col = {n: i for i, n in enumerate(m["fields"])}
        expect = {k: [] for k in FATE_COLOURS}
        seen = set()
        for r in m["records"]:
            if r[col["kind"]] in ("landmark", "inverse-depth", "initializer") and r[col["id"]] not in seen:
                seen.add(r[col["id"]])
                expect[fate(r[col["kind"]], r[col["fused"]])].append(psi + m["pan"] + r[col["bearing"]])
        for name, angles in expect.items():
            rays = values(last[f"map/camera/{name}"].item.strips)
            assert len(rays) == len(angles)
            for ray, a in zip(rays, angles):
                (x0, y0), (x1, y1) = ray
                assert (x0, y0) == pytest.approx((x, y), abs=1e-3)
                assert math.remainder(math.atan2(y1 - y0, x1 - x0) - a, 2 * math.pi) == pytest.approx(0, abs=1e-5)
            checked[name] += len(angles)
        assert values(last["map/camera/fov"].item.strips)[0][0] == pytest.approx([x, y], abs=1e-3)
    # Fused bearings and bearings feeding the initializer both occur in this run (one outside
    # the gate is rarer; its entity was checked above, empty or not).
    assert checked["fused"] > 20 and checked["initializer"] > 20, checked


def test_fates():
    assert fate("landmark", True) == "fused"
    assert fate("inverse-depth", True) == "fused"
    assert fate("landmark", False) == "gated"
    assert fate("inverse-depth", False) == "gated"
    assert fate("initializer", False) == "initializer"


def test_a_status_from_a_service_without_pan_draws_no_rays():
    vm = ViewModel()
    vm.on("state", protocol.state_message(1.0, 1, np.zeros(5), np.eye(5), "tracking"))
    old = {"v": 1, "t": 1.0, "fields": ["id", "kind", "innovation", "variance", "nis", "test_ratio", "fused", "reason"],
           "records": [[3, "landmark", 0.01, 0.001, 0.1, 0.01, True, "fused"]]}
    paths = {it.path for it in vm.on("status", old)}
    assert paths == {"plots/nis/frame_mean"}


@pytest.mark.parametrize("seed", range(5))
def test_the_ellipse_is_three_sigma(seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(2, 2))
    C = A @ A.T + 0.01 * np.eye(2)
    pts = ellipse(3.0, -2.0, C[0, 0], C[0, 1], C[1, 1])
    d = pts - (3.0, -2.0)
    mahalanobis = np.sqrt(np.einsum("ij,jk,ik->i", d, np.linalg.inv(C), d))
    assert np.allclose(mahalanobis, 3.0)


def test_status_changes_are_logged_once_each():
    vm = ViewModel()
    texts = []
    for status, flags in [("dead_reckoning", []), ("dead_reckoning", []), ("tracking", []),
                          ("degraded", ["imu_gap_bridged"]), ("degraded", ["imu_gap_bridged"])]:
        m = protocol.state_message(1.0, 1, np.zeros(5), np.eye(5), status)
        m["flags"] = flags
        texts += [str(values(it.item.text)[0]) for it in vm.on("state", m) if it.path == "log/status"]
    assert texts == ["dead_reckoning -", "tracking -", "degraded imu_gap_bridged"]


def test_the_loop_rate_is_over_the_last_interval():
    vm = ViewModel()
    diag = {"t": 1.0, "loop": {"ticks": 100, "rate_hz": 50.0, "target_hz": 100.0, "deadline_misses": 0}, "nis": {}}
    first = latest(vm.on("diagnostics", diag, wall=10.0))
    assert values(first["plots/loop/rate_hz"].item.scalars) == [50.0]  # no interval yet: the service's average
    diag = {"t": 2.0, "loop": {"ticks": 190, "rate_hz": 60.0, "target_hz": 100.0, "deadline_misses": 3}, "nis": {}}
    second = latest(vm.on("diagnostics", diag, wall=11.0))
    assert values(second["plots/loop/rate_hz"].item.scalars) == [90.0]
    assert values(second["plots/misses/deadline_misses"].item.scalars) == [3.0]


def test_a_path_restarts_when_the_clock_goes_back():
    vm = ViewModel()
    logs = []
    for t in np.arange(0.0, 5.0, 0.05):
        logs += vm.on("truth", protocol.truth_message(t, [0, 0, 0, t, 0]))
    logs += vm.on("truth", protocol.truth_message(0.0, [0, 0, 0, 100.0, 0]))
    paths = [values(it.item.strips)[0] for it in logs if it.path == "map/truth/trajectory"]
    assert [len(p) for p in paths] == [1, 11, 21, 31, 41, 1]  # every 10 points (1 s), then the restart
    assert paths[-2][-1] == pytest.approx([4.0, 0.0])
    assert paths[-1] == [[100.0, 0.0]]


json_like = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda children: st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=6), children, max_size=6),
    max_leaves=30,
)
fields = st.sampled_from(["t", "x", "y", "psi", "cov", "status", "flags", "landmarks", "initializing", "fields",
                          "records", "pan", "loop", "nis", "camera"])


@settings(max_examples=150, deadline=None)
@given(leaf=st.sampled_from(["state", "map", "status", "diagnostics", "truth", "truth_map", "other"]),
       msg=st.dictionaries(fields, json_like, max_size=8) | json_like)
@example(leaf="truth_map", msg={"landmarks": True})  # found by a CI run: a list field that is not a list
@example(leaf="map", msg={"landmarks": 1, "initializing": True})
@example(leaf="status", msg={"t": 1.0, "fields": ["id"], "records": True})
def test_any_message_is_drawn_or_ignored_without_an_error(leaf, msg):
    vm = ViewModel()
    vm.on("state", protocol.state_message(1.0, 1, np.zeros(5), np.eye(5), "tracking"))
    for it in vm.on(leaf, msg):
        assert isinstance(it.path, str)
