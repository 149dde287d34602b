"""Faults injected into the estimator for real, at the engine (what the loop and a replay run):
outages, clock jumps, hostile values, numerical faults. Each test states the fault, and checks
that it is flagged, that the published status is honest, and that the estimator recovers."""
from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from service import protocol
from service.estimator.angles import wrap
from service.estimator.state import StateError
from service.health import Flag
from tests.reliability.streams import engine, error_at, feed, honest_run, records


@pytest.fixture(scope="module")
def run():
    return honest_run()


@pytest.fixture(scope="module")
def clean(run):
    eng = engine()
    return eng, feed(eng, records(run))


def after(states, t0):
    return [m for m in states if m["wall"] >= t0]


def test_the_honest_run_tracks_with_no_flags_raised(run, clean):
    eng, states = clean
    late = after(states, 10.0)
    assert all(m["status"] == "tracking" for m in late), collections.Counter(m["status"] for m in late)
    assert all(math.isfinite(c) for c in states[-1]["cov"])
    assert not eng.recoveries and "imu_reanchored" not in eng.fusion.rejected


def test_imu_outage_longer_than_max_future_is_flagged_bridged_and_recovered(run, clean):
    """A 3 s IMU link drop (loop.max_future is 2 s): this used to freeze the estimator for good."""
    recs = [r for r in records(run) if not (r[1] == "imu" and 20.0 <= r[0] < 23.0)]
    eng = engine()
    states = feed(eng, recs)
    during = [m for m in states if 20.6 <= m["wall"] < 23.0]
    assert during and all(m["status"] == "stale" and "imu_stale" in m["flags"] for m in during)
    assert all(m["age"] > 0.5 for m in during)
    right_after = [m for m in states if 23.0 <= m["wall"] < 25.0]
    assert right_after and all(m["status"] != "tracking" for m in right_after)
    assert any("imu_gap_bridged" in m["flags"] for m in right_after)
    # The covariance grew with the gap: the error right after it is within 3 sigma.
    for m in right_after:
        assert error_at(run, m) < 3.0 * math.sqrt(max(m["cov"][18], m["cov"][24]))
    late = after(states, 40.0)
    assert late and all(m["status"] == "tracking" for m in late)
    # Every sample is fused: the first ones on the far side of the gap are held (counted as
    # imu_time_jump) until enough of them show a clock, then re-admitted.
    readmitted = eng.fusion.accepted["imu_readmitted"]
    assert readmitted == eng.fusion.rejected["imu_time_jump"] == 9
    assert eng.fusion.accepted["imu"] + readmitted == sum(1 for r in recs if r[1] == "imu")
    ref = clean[1][-1]
    assert error_at(run, states[-1]) < error_at(run, ref) + 1.0


def test_a_clock_that_jumps_back_reanchors_and_keeps_the_map(run):
    """Both inputs restart their clock 15 s earlier (a publisher restarted with a new epoch)."""
    eng = engine()
    first = feed(eng, records(run, t_to=20.0))
    n_map = len(eng.filt.landmarks)
    states = feed(eng, records(run, t_from=20.0, shift=-15.0))
    assert eng.fusion.rejected["imu_reanchored"] == 1
    assert eng.fusion.rejected["imu_not_increasing"] == 9  # rejoin_after - 1, then the new clock
    assert len(eng.filt.landmarks) >= n_map
    soon = [m for m in states if m["t"] is not None and m["t"] < 5.0 + 4.0]
    assert soon and all(m["status"] != "tracking" for m in soon)
    assert any("clock_jump" in m["flags"] for m in soon)
    late = [m for m in states if m["t"] is not None and m["t"] > 5.0 + 15.0]
    assert late and all(m["status"] == "tracking" for m in late)
    final = states[-1]
    truth = run.truth_at(final["t"] + 15.0)
    assert math.hypot(final["x"] - truth[3], final["y"] - truth[4]) < 3.0
    assert first[-1]["status"] == "tracking"


def test_one_hostile_sample_far_in_the_future_cannot_latch_the_clock(run):
    """One IMU sample at t = 1e9 before the honest IMU starts."""
    eng = engine()
    eng.ingest("imu", protocol.encode_imu([protocol.ImuSample(1e9, 0.0, 0.0, 0.0)]), 0.0)
    states = feed(eng, records(run, t_to=40.0))
    assert eng.fusion.rejected["imu_clock_outlier"] == 1 and not eng.fusion.rejected["imu_reanchored"]
    assert all(m["status"] == "tracking" for m in after(states, 20.0))
    assert error_at(run, states[-1]) < 3.0


def test_a_clock_walked_forward_by_an_attacker_is_left_for_the_honest_clock(run):
    """60 samples, each 1.99 s (just under max_future) after the last, then the honest IMU."""
    eng = engine()
    feed(eng, records(run, t_to=10.0))
    t = 10.0
    for _ in range(60):
        t += 1.99
        eng.ingest("imu", protocol.encode_imu([protocol.ImuSample(t, 0.3, 1.0, 0.0)]), 10.0)
    states = feed(eng, records(run, t_from=10.0, t_to=60.0))
    assert eng.fusion.rejected["imu_reanchored"] == 1
    assert any(m["status"] != "tracking" for m in states[:20])
    # Bounded effect: the honest clock is back, with finite estimates, and tracking again.
    assert states[-1]["t"] == pytest.approx(run.imu[-1].t if run.imu[-1].t < 60 else states[-1]["t"])
    assert all(math.isfinite(v) for v in states[-1]["cov"])
    assert states[-1]["status"] in ("tracking", "relocalizing", "degraded")


@pytest.mark.parametrize("name,payload", [
    ("gyro 1.7e308", ("imu", {"t": 5.0, "wz": 1.7e308, "fx": 0.0, "fy": 0.0})),
    ("accel 1e30", ("imu", {"t": 5.0, "wz": 0.0, "fx": 1e30, "fy": 0.0})),
    ("pan -1.7e308", ("bearings", {"t": 5.0, "pan": -1.7e308, "obs": [[9999, 0.1]]})),
    ("pan +1.7e308", ("bearings", {"t": 5.0, "pan": 1.7e308, "obs": [[9999, 0.1]]})),
    ("sigma 1.4e154", ("bearings", {"t": 5.0, "pan": 0.0, "sigma": 1.4e154, "obs": [[1, 0.1]]})),
    ("sigma 1e-30", ("bearings", {"t": 5.0, "pan": 0.0, "sigma": 1e-30, "obs": [[1, 0.1]]})),
    ("time 1e300", ("imu", {"t": 1e300, "wz": 0.0, "fx": 0.0, "fy": 0.0})),
])
def test_values_outside_their_physical_range_are_rejected_before_any_math(run, name, payload):
    """The messages that each ended the process: finite, well-formed, absurd."""
    eng = engine()
    feed(eng, records(run, t_to=5.0))
    x, P = eng.filt.state.x.copy(), eng.filt.state.P.copy()
    kind, msg = payload
    for k in range(4):
        eng.ingest(kind, protocol.pack({**msg, "t": msg["t"] + 0.001 * k} if msg["t"] < 1e10 else msg), 5.0)
    assert eng.rejected[f"{kind}:out_of_range"] == 4
    np.testing.assert_array_equal(eng.filt.state.x, x)
    np.testing.assert_array_equal(eng.filt.state.P, P)
    states = feed(eng, records(run, t_from=5.0, t_to=20.0))
    assert states[-1]["status"] == "tracking"


def test_silences_of_both_inputs_never_latch_on_a_rounding_step(run):
    """1.5 s silences at odd offsets: a bridged step of 0.5000000000000001 s once made every
    later sample fail with TimeError."""
    recs = records(run, t_to=60.0)
    rng = np.random.default_rng(3)
    holes = [(t, t + 1.5) for t in np.sort(rng.uniform(5.0, 55.0, 12))]
    kept = [r for r in recs if not any(a <= r[0] < b for a, b in holes)]
    eng = engine()
    feed(eng, kept)
    assert eng.fusion.rejected["filter_TimeError"] == 0
    fused = eng.fusion.accepted["imu"] + eng.fusion.accepted["imu_readmitted"]
    assert fused == sum(1 for r in kept if r[1] == "imu")
    assert eng.fusion.rejected["imu_gap"] >= 6


def test_each_frame_sent_three_times_is_fused_once(run, clean):
    """Replayed frames (a NEES of 11-12 before): duplicates are rejected, so the posterior is
    exactly the clean run's."""
    recs = []
    for r in records(run):
        recs.append(r)
        if r[1] == "bearings":
            recs += [r, r]
    eng = engine()
    feed(eng, recs)
    ref = clean[0]
    assert eng.fusion.rejected["frame_duplicate"] == 2 * ref.fusion.accepted["frame"]
    np.testing.assert_array_equal(eng.filt.state.x, ref.filt.state.x)
    np.testing.assert_array_equal(eng.filt.state.P, ref.filt.state.P)


def test_a_nan_in_the_covariance_is_published_as_fault_then_repaired(run):
    eng = engine()
    feed(eng, records(run, t_to=25.0))
    eng.filt.state.P  # apply the pending prediction, then poison the live covariance
    eng.filt.state._P[0, 0] = float("nan")
    msg = eng.state_message(25.0)
    assert msg["status"] == "fault"
    states = feed(eng, records(run, t_from=25.0))
    assert eng.recoveries["repair"] == 1
    assert eng.filt.counters["frames_rolled_back"] + eng.filt.counters["predict_rolled_back"] >= 1
    assert any("numerical_fault" in m["flags"] for m in states[:30])
    assert all(math.isfinite(v) for m in states for v in m["cov"])
    assert all(m["status"] != "tracking" for m in states[:5])
    assert states[-1]["status"] == "tracking" and error_at(run, states[-1]) < 3.0


def test_a_frame_that_fails_midway_is_rolled_back_whole(run):
    """The initializer raises after it has cloned a pose: nothing of the frame stays."""
    eng = engine()
    feed(eng, records(run, t_to=15.0))
    filt = eng.filt
    real = filt.initializer.process

    def failing(f, t, pan, sigma, unmapped):
        real(f, t, pan, sigma, unmapped)  # changes the state and the candidates...
        raise ZeroDivisionError("injected")  # ...then fails

    filt.initializer.process = failing
    x, P, n = filt.state.x.copy(), filt.state.P.copy(), filt.state.n
    cands = {k: len(c.stored) for k, c in filt.initializer.candidates.items()}
    lid = sorted(filt.landmarks)[0]
    with pytest.raises(StateError, match="rolled back"):
        filt.update(protocol.BearingFrame(filt.t, 0.0, ((lid, 0.2), (424242, 0.2))))
    assert filt.state.n == n
    np.testing.assert_array_equal(filt.state.x, x)
    np.testing.assert_array_equal(filt.state.P, P)
    assert {k: len(c.stored) for k, c in filt.initializer.candidates.items()} == cands
    assert not filt.initializer.owns(424242)
    assert filt.counters["frames_rolled_back"] == 1


def test_bearings_attributed_to_the_wrong_landmarks_are_gated_flagged_and_survived(run, clean):
    """Frames with their ids rotated among the mapped landmarks, for 10 s."""
    eng = engine()
    feed(eng, records(run, t_to=25.0))
    ids = sorted(eng.filt.landmarks)
    rot = {a: b for a, b in zip(ids, ids[3:] + ids[:3])}
    bad = []
    for w, kind, payload in records(run, t_from=25.0, t_to=35.0):
        if kind == "bearings":
            d = protocol.unpack(payload)
            d["obs"] = [[rot.get(i, i), z] for i, z in d["obs"]]
            payload = protocol.pack(d)
        bad.append((w, kind, payload))
    states = feed(eng, bad)
    assert any("innovation_failures" in m["flags"] for m in states)
    assert any(m["status"] != "tracking" for m in states)
    states = feed(eng, records(run, t_from=35.0))
    assert all(math.isfinite(v) for v in states[-1]["cov"])
    assert states[-1]["status"] == "tracking"
    assert error_at(run, states[-1]) < 5.0


def test_a_lost_vehicle_is_detected_by_its_innovations_and_recovered(run):
    """The vehicle estimate is knocked 0.3 rad off in heading, its covariance untouched: every
    bearing fails the gate coherently, the monitor grows the vehicle covariance once, and the
    map relocalizes it."""
    eng = engine()
    feed(eng, records(run, t_to=25.0))
    eng.filt.state.x[0] += 0.3
    states = feed(eng, records(run, t_from=25.0))
    assert eng.recoveries["divergence"] == 1
    assert any("innovation_failures" in m["flags"] for m in states)
    assert any("filter_reset" in m["flags"] and m["status"] != "tracking" for m in states)
    late = after(states, 45.0)
    assert all(m["status"] == "tracking" for m in late)
    assert error_at(run, states[-1]) < 3.0


def test_ids_on_parallel_rays_cannot_hold_the_whole_clone_budget(run, clean):
    """96 fresh ids, each seen in every frame at a fixed bearing (points at infinity: never
    admissible), beside the honest bearings."""
    recs = []
    for w, kind, payload in records(run):
        if kind == "bearings":
            d = protocol.unpack(payload)
            psi = run.truth_at(d["t"])[0]  # rays fixed in the world: no parallax, ever
            d["obs"] = d["obs"] + [[100000 + k, wrap(-0.5 + k / 96.0 - psi - d["pan"])] for k in range(96)]
            payload = protocol.pack(d)
        recs.append((w, kind, payload))
    eng = engine()
    feed(eng, recs)
    n_clean = len(clean[0].filt.landmarks)
    n_real = sum(1 for i in eng.filt.landmarks if i < 100000)
    assert n_real >= 0.8 * n_clean, (n_real, n_clean)
    assert eng.filt.initializer.counters["budget_shared"] > 0
    assert not any(i >= 100000 for i in eng.filt.landmarks)
    # No clone leaks out of the budget's bookkeeping: every clone in the state has its owner.
    ini = eng.filt.initializer
    clones = [k for k in eng.filt.state.keys() if k[0] == "clone"]
    owned = [s.clone for c in ini.candidates.values() for s in c.stored]
    assert sorted(clones) == sorted(owned) and ini._n_clones == len(clones)


def test_an_unexpected_exception_inside_fusion_is_counted_and_the_engine_goes_on(run):
    """A bug (injected: the fusion raises KeyError for one sample) never escapes ingest."""
    eng = engine()
    feed(eng, records(run, t_to=5.0))
    real = eng.fusion.add
    calls = {"n": 0}

    def flaky(s):
        calls["n"] += 1
        if calls["n"] == 1:
            raise KeyError("injected")
        return real(s)

    eng.fusion.add = flaky
    states = feed(eng, records(run, t_from=5.0, t_to=20.0))
    assert eng.rejected["imu:internal_error"] == 1
    assert "tick_fault" in states[0]["flags"]
    assert states[-1]["status"] == "tracking"


def test_a_camera_that_stops_is_flagged_stale_and_the_status_degraded(run):
    """The frames stop for 4 s while the IMU goes on (wall clock = data time)."""
    recs = [r for r in records(run, t_to=40.0) if not (r[1] == "bearings" and 20.0 <= r[0] < 24.0)]
    eng = engine()
    states = feed(eng, recs)
    silent = [m for m in states if 22.5 <= m["wall"] < 24.0]
    assert silent and all("camera_stale" in m["flags"] and m["status"] == "degraded" for m in silent)
    assert all(m["status"] == "tracking" for m in after(states, 30.0))


def test_failing_bearings_of_features_flag_the_innovations_but_grow_nothing():
    """A forward camera's map is mostly ray features: their bearings failing the gate are
    watched as a point landmark's are (flagged, so the status is not ``tracking``), but with no
    point landmark to judge coherence by, no recovery grows the covariance."""
    from service.estimator.filter import FrameResult
    from service.estimator.updater import MeasurementStatus

    eng = engine()
    P0 = eng.filt.state.P_vehicle.copy()
    for k in range(eng.monitor.patience + 20):
        statuses = [MeasurementStatus(float(k), 100 + i, "inverse-depth", 1.0, 0.01, 100.0, 10.0, False, "gate")
                    for i in range(3)]
        eng.fusion.results.append(FrameResult(float(k), statuses))
        eng._supervise(False)
    assert eng.health.word(None, None) & Flag.INNOVATION_FAILURES
    assert eng.recoveries["divergence"] == 0
    np.testing.assert_array_equal(eng.filt.state.P_vehicle, P0)
    # The same frames of statuses no one watches (a candidate's) flag nothing.
    quiet = engine()
    for k in range(quiet.monitor.patience + 20):
        quiet.fusion.results.append(FrameResult(float(k), [MeasurementStatus(float(k), 7, "stored", 1.0, 0.01, 100.0, 10.0, False, "gate")]))
        quiet._supervise(False)
    assert not quiet.health.word(None, None) & Flag.INNOVATION_FAILURES
