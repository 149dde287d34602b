"""A checkpoint restores the filter exactly, and the restored filter goes on exactly as the original."""
import dataclasses
import math
import os

import numpy as np
import pytest

from service import checkpoint, protocol
from service.engine import Engine
from service.health import Flag, names
from service.samples import ImuSample
from sim.scenario import load_scenario
from sim.simulate import simulate

from .conftest import feed, filter_after, make_cfg

INITIALIZERS = ["constrained", "parallax-threshold", "first-pair", "inverse-depth", "constrained+early"]


def assert_same_filter(a, b):
    sa, sb = a.state, b.state
    assert sa.n == sb.n and a.t == b.t
    assert sa._x[: sa.n].tobytes() == sb._x[: sb.n].tobytes()
    assert sa.covariance().tobytes() == sb.covariance().tobytes()  # bit-identical, unflushed
    assert (sa._phi is None) == (sb._phi is None)
    if sa._phi is not None:
        assert sa._phi.tobytes() == sb._phi.tobytes()
    assert list(sa._blocks.items()) == list(sb._blocks.items())  # same keys, offsets and order
    assert all(sa._first[k].tobytes() == sb._first[k].tobytes() for k in sa._blocks)
    assert list(a.landmarks.items()) == list(b.landmarks.items())
    assert a.counters == b.counters and a.initializer.counters == b.initializer.counters
    assert (a._prior_xv is None) == (b._prior_xv is None)
    assert len(a.init_log) == len(b.init_log)
    for ra, rb in zip(a.init_log, b.init_log):
        assert (ra.source_id, ra.t, ra.method, ra.trigger) == (rb.source_id, rb.t, rb.method, rb.trigger)
        assert ra.point.tobytes() == rb.point.tobytes() and ra.cov.tobytes() == rb.cov.tobytes()
    ia, ib = a.initializer, b.initializer
    if hasattr(ia, "candidates"):
        assert list(ia.candidates) == list(ib.candidates)
        for ca, cb in zip(ia.candidates.values(), ib.candidates.values()):
            assert (ca.first_t, ca.last_t, ca.seen) == (cb.first_t, cb.last_t, cb.seen)
            assert [(s.t, s.z, s.pan, s.sigma, s.clone) for s in ca.stored] == [
                (s.t, s.z, s.pan, s.sigma, s.clone) for s in cb.stored]
        assert ia._n_clones == ib._n_clones and ia.max_clones == ib.max_clones
        assert repr(ia._clone_ids) == repr(ib._clone_ids)
        assert ia.features == ib.features
    else:
        assert ia.features == ib.features


@pytest.mark.parametrize("initializer", INITIALIZERS)
def test_round_trip_is_bit_identical_and_continues_identically(run, tmp_path, initializer):
    cfg, filt, seq = filter_after(run, 25.0, initializer)
    if initializer.endswith("+early"):
        assert filt.initializer.features
    assert filt.landmarks and filt.state._phi is not None
    if initializer != "first-pair":  # it decides at the second sighting: rarely anything pending
        assert filt.initializer.candidate_count()
    path = tmp_path / "f.ckpt"
    size = checkpoint.write(str(path), filt, cfg.raw, {"note": "test"})
    assert size == path.stat().st_size and not (tmp_path / ".f.ckpt.tmp").exists()
    ck = checkpoint.read(str(path))
    assert ck.version == 1 and ck.meta["note"] == "test" and ck.config_raw == cfg.raw
    assert ck.landmark_ids == list(filt.landmarks) + [p.source_id for p in filt.pending() if p.final] and ck.t == filt.t
    restored = ck.make_filter()
    assert_same_filter(filt, restored)
    # Writing the restored filter gives the same body (the checkpoint is a fixed point).
    assert checkpoint.encode_body(restored, cfg.raw, {"wall": 0}) == checkpoint.encode_body(filt, cfg.raw, {"wall": 0})
    # Writing changed nothing in the original (no pending Phi applied): both go on alike.
    from service.estimator.sequencer import Sequencer

    seq2 = Sequencer(restored)
    seq2._waiting = list(seq._waiting)  # frames waiting for their IMU sample, as the original has
    rest = [e for e in run.events() if e.t > filt.t]
    feed(filt, seq, rest)
    feed(restored, seq2, rest)
    assert len(filt.landmarks) > len(ck.landmark_ids)  # it mapped more on the way
    assert_same_filter(filt, restored)


def test_the_file_written_in_pieces_is_the_plain_msgpack_encoding(run, tmp_path):
    """The writer streams the covariance's bytes (one copy of P, not four): the file must be
    byte for byte what packing the whole body at once gives."""
    import msgpack

    cfg, filt, _ = filter_after(run, 10.0)
    st = filt.state
    path = tmp_path / "f.ckpt"
    checkpoint.write(str(path), filt, cfg.raw, {"wall": 0})
    data = path.read_bytes()
    head = msgpack.unpackb(data, raw=False)
    body = msgpack.unpackb(head["body"], raw=False)
    assert body["state"]["P"]["data"] == st.covariance().astype("<f8").tobytes()
    assert msgpack.packb(body, use_bin_type=True) == head["body"]
    whole = {"format": checkpoint.FORMAT, "version": checkpoint.VERSION, "sha256": head["sha256"], "body": head["body"]}
    assert msgpack.packb(whole, use_bin_type=True) == data == checkpoint.dumps(filt, cfg.raw, {"wall": 0})
    assert checkpoint.frame(head["body"]) == data


def test_engine_restore_reanchors_on_the_first_sample_and_relocalizes(run, tmp_path):
    cfg = make_cfg()
    eng = Engine(cfg, log_interval=1e9)
    events = list(run.events())
    t_stop = 30.0
    ingest = _ingest
    for e in events:
        if e.t > t_stop:
            break
        ingest(e, eng)
    path = str(tmp_path / "e.ckpt")
    checkpoint.write(path, eng, cfg.raw)
    ck = checkpoint.read(path)
    assert ck.meta["latest_imu_t"] == eng.fusion.latest_imu_t and ck.t == eng.filt.t
    t_ck, n_lm = ck.t, len(ck.landmark_ids)
    P_before = eng.filt.state.P_vehicle.copy()

    fresh = Engine(cfg, log_interval=1e9)
    fresh.restore(ck)
    assert_same_filter(ck.make_filter(), fresh.filt)
    assert fresh.fusion.filt is fresh.filt and fresh.fusion.sequencer.filt is fresh.filt
    outage = 4.0  # s: the service was down, the vehicle drove on
    later = [e for e in events if e.t > t_ck + outage]
    ingest(later[0] if isinstance(later[0], ImuSample) else next(e for e in later if isinstance(e, ImuSample)), fresh)
    filt = fresh.filt
    # Re-anchored at the new sample, not bridged on held inputs; the map is kept.
    assert filt.counters["reanchored"] == 1 and fresh.fusion.rejected["imu_gap"] == 0
    assert fresh.fusion.rejected["imu_resumed"] == 1 and len(filt.landmarks) + sum(p.final for p in filt.pending()) == n_lm
    assert filt.t > t_ck + outage
    speed = float(np.hypot(*eng.filt.state.x[1:3]))
    P = filt.state.P_vehicle
    assert P[3, 3] >= P_before[3, 3] + (speed * outage) ** 2 * 0.99  # the mean did not follow it
    assert P[0, 0] > P_before[0, 0]
    word = fresh.health_word()
    assert word & Flag.FILTER_RESET and word & Flag.RELOCALIZING, names(word)
    assert fresh.status() == "relocalizing"
    # Fed on, it relocalizes against the restored map and maps more.
    for e in later[1:]:
        if e.t > t_ck + outage + 40.0:
            break
        ingest(e, fresh)
    assert not fresh.health_word() & Flag.RELOCALIZING
    assert filt.counters["fused"] > ck.make_filter().counters["fused"] + 100
    assert len(filt.landmarks) > n_lm and fresh.filt.state.is_healthy()


def test_resume_with_a_clock_that_went_back_uses_the_unknown_gap(run, tmp_path):
    cfg, filt, _ = filter_after(run, 20.0)
    ck = checkpoint.loads(checkpoint.dumps(filt, cfg.raw))
    eng = Engine(cfg, log_interval=1e9)
    eng.restore(ck)
    P0 = eng.filt.state.P_vehicle.copy()
    eng.ingest("imu", protocol.encode_imu([ImuSample(1.0, 0.0, 0.0, 0.0)]))  # a rebooted clock
    gap = eng.gap_model.unknown_gap
    assert eng.filt.t == 1.0 and eng.filt.counters["reanchored"] == 1
    assert eng.filt.state.P_vehicle[0, 0] == pytest.approx(P0[0, 0] + (eng.gap_model.yaw_rate * gap) ** 2)


def test_a_failed_write_leaves_the_old_checkpoint(run, tmp_path, monkeypatch):
    cfg, filt, _ = filter_after(run, 10.0)
    path = str(tmp_path / "f.ckpt")
    checkpoint.write(path, filt, cfg.raw, {"n": 1})

    def broken_fsync(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", broken_fsync)
    with pytest.raises(OSError):
        checkpoint.write(path, filt, cfg.raw, {"n": 2})
    monkeypatch.undo()
    assert checkpoint.read(path).meta["n"] == 1


def test_writer_counts_and_reports_errors(run, tmp_path):
    cfg, filt, _ = filter_after(run, 10.0)
    w = checkpoint.Writer(str(tmp_path / "w.ckpt"), 1.0, cfg.raw)
    assert w.maybe_write(0.0, filt) and not w.maybe_write(0.5, filt)
    w.close(filt)
    s = w.stats()
    assert s["written"] == 2 and s["bytes"] == (tmp_path / "w.ckpt").stat().st_size and s["last_error"] is None
    assert s["last_t"] == filt.t and s["last_write_wall"] is not None
    bad = checkpoint.Writer(str(tmp_path / "no" / "such" / "dir.ckpt"), 1.0, cfg.raw)
    bad.close(filt)
    assert bad.stats()["errors"] == 1 and "write" in bad.stats()["last_error"]


def test_a_map_of_ray_features_only_relocalizes_a_restored_vehicle(tmp_path):
    """A fixed forward camera (webmap_forward) maps ray features and no landmark: after a restore
    and a 4 s outage (position sigma near 20 m) those features alone must relocalize the vehicle
    (their second-order term is bounded as a landmark's is, tests/estimator)."""
    run = simulate(dataclasses.replace(load_scenario("webmap_forward"), duration_max=300.0), 3)
    cfg = make_cfg()
    eng = Engine(cfg, log_interval=1e9)
    events = list(run.events())
    t_stop, outage = 250.0, 4.0
    for e in events:
        if e.t > t_stop:
            break
        _ingest(e, eng)
    assert not eng.filt.landmarks and len(eng.filt.initializer.features) >= 5
    fresh = Engine(cfg, log_interval=1e9)
    fresh.restore(checkpoint.loads(checkpoint.dumps(eng.filt, cfg.raw)))
    later = [e for e in events if e.t > eng.filt.t + outage]
    later = later[next(i for i, e in enumerate(later) if isinstance(e, ImuSample)):]
    _ingest(later[0], fresh)
    assert fresh.status() == "relocalizing" and np.sqrt(fresh.filt.state.P_vehicle[3, 3]) > 10.0
    for e in later[1:]:
        if e.t > later[0].t + 40.0:
            break
        _ingest(e, fresh)
    assert fresh.status() == "tracking", names(fresh.health_word())
    x, P = fresh.filt.state.x, fresh.filt.state.P_vehicle
    truth = run.truth_at(fresh.filt.t)
    assert math.hypot(x[3] - truth[3], x[4] - truth[4]) < 3.0 * math.sqrt(max(P[3, 3], P[4, 4]))


def _ingest(e, engine):
    if isinstance(e, ImuSample):
        engine.ingest("imu", protocol.encode_imu([e]))
    else:
        engine.ingest("bearings", protocol.encode_bearings(e))
