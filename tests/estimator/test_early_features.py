"""The constrained initializer with early inverse-depth features (``initializer.early``): the
candidate's bearings update the vehicle at once, the pair constraint still decides when the
landmark is committed, and the state stays whole (blocks, P, rollback)."""
import dataclasses
import math

import numpy as np
import pytest

from service import config
from service.estimator.filter import EkfSlam, StateError
from service.estimator.initializers import make_initializer
from service.estimator.sequencer import Sequencer
from service.samples import BearingFrame
from sim.evaluation.runner import filter_config_for
from sim.scenario import load_scenario
from sim.simulate import simulate

EARLY = {"early": "inverse-depth", "unpaired": "inverse-depth"}


@pytest.fixture(scope="module")
def short_run():
    return simulate(dataclasses.replace(load_scenario("webmap"), duration_max=90.0), 21)


def assert_whole(filt, early=True):
    """Every block belongs to what the initializer and the map say it does, and P is a
    covariance."""
    init = filt.initializer
    keys = list(filt.state.keys())
    sizes = {"lm": 2, "clone": 3, "idp": 4}
    assert filt.state.n == 5 + sum(sizes[k[0]] for k in keys)
    assert {k[1] for k in keys if k[0] == "lm"} == set(filt.landmarks)
    assert {k[1] for k in keys if k[0] == "idp"} == set(init.features)
    if early:
        assert set(init.candidates) <= set(init.features)  # every candidate has its feature
    else:
        assert not set(init.candidates) & set(init.features)  # a feature only once the candidate is decided
    assert not set(init.features) & set(filt.landmarks)
    assert sum(k[0] == "clone" for k in keys) == sum(len(c.stored) for c in init.candidates.values())
    # What is pending says which are features in the state (the evaluation scores those only).
    pending = {p.source_id: p.feature for p in filt.pending()}
    assert pending == {lid: lid in init.features for lid in {*init.candidates, *init.features}}
    P = filt.state.P
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    d = 1.0 / np.sqrt(np.diag(P))
    assert np.all(np.linalg.eigvalsh(P * np.outer(d, d)) > -1e-9)


def test_the_key_reaches_the_initializer_and_a_bad_value_names_it():
    ini = config.load(env={}, overrides={"initializer": {"early": "inverse-depth", "rho0": "0.2"}}).make_initializer()
    assert ini.params.early == "inverse-depth" and ini.feature_params.rho0 == 0.2
    # The default keeps the unpaired candidates as ray features; marginalizing them, none.
    assert config.load(env={}, overrides={"initializer": {"unpaired": "marginalize"}}).make_initializer().feature_params is None
    with pytest.raises(config.ConfigError, match="early"):
        config.load(env={}, overrides={"initializer": {"early": "sometimes"}})
    with pytest.raises(ValueError, match="rho0"):  # a feature key without features is a mistake
        make_initializer("constrained", unpaired="marginalize", rho0=0.2)


def test_bearings_update_the_vehicle_before_the_pair_and_the_pair_commits_the_feature(short_run):
    """Frame by frame: a candidate's bearings are fused at once, and each commit turns the
    feature into the landmark, leaving no feature, no clone and a whole state."""
    filt = EkfSlam(filter_config_for(short_run), make_initializer("constrained", **EARLY), t0=0.0)
    seq = Sequencer(filt)
    fused_early = 0
    committed = []
    for e in short_run.events():
        before = set(filt.landmarks)
        for res in seq.add(e):
            if isinstance(res.sample, BearingFrame):
                fused_early += sum(s.kind == "inverse-depth" and s.fused for s in res.statuses)
        for lid in set(filt.landmarks) - before:
            committed.append(lid)
            assert ("idp", lid) not in filt.state.keys() and lid not in filt.initializer.features
            assert not filt.initializer.owns(lid)
        if committed and len(committed) % 5 == 0 and set(filt.landmarks) != before:
            assert_whole(filt)
    assert_whole(filt)
    assert fused_early > 100
    by_pair = [r for r in filt.init_log if r.trigger != "linearity"]
    assert len(by_pair) >= 10
    p = filt.initializer.params
    truth = short_run.landmarks
    for r in by_pair:
        assert p.alpha_min <= abs(r.parallax) <= math.pi - p.alpha_min  # the constraint chose it
        # The landmark is the feature (all its bearings), not the pair's two: they differ.
        assert not np.allclose(r.point, r.point_from_pair)
    err = [np.linalg.norm(r.point - truth[r.source_id]) for r in by_pair]
    assert np.median(err) < 5.0, err


def test_a_failure_after_the_commit_rolls_the_frame_back_whole(short_run):
    """A failure injected after a commit changed the state (feature converted, clones gone)
    leaves the filter exactly as before the frame, and the same frame then goes through."""
    filt = EkfSlam(filter_config_for(short_run), make_initializer("constrained", **EARLY), t0=0.0)
    seq = Sequencer(filt)
    real_update, real_add = filt.update, filt.add_landmark
    before = {}

    def capture():
        ini = filt.initializer
        return (filt.state.x.copy(), filt.state.P.copy(), list(filt.state.keys()), dict(filt.landmarks),
                len(filt.init_log), dict(ini.features), dict(ini.counters),
                {lid: [s.clone for s in c.stored] for lid, c in ini.candidates.items()})

    def update(sample):
        before["state"], before["frame"] = capture(), sample
        return real_update(sample)

    def fails(source_id, record, key):
        before["failed"] = source_id
        raise FloatingPointError("injected")

    filt.update = update
    events = list(short_run.events())
    for i, e in enumerate(events):
        if len(filt.landmarks) >= 3:
            filt.add_landmark = fails  # the next commit fails, after it changed the state
        try:
            seq.add(e)
        except StateError:
            break
    assert "failed" in before, "no commit happened to inject a failure into"
    after = capture()
    for a, b in zip(after[:2], before["state"][:2]):
        np.testing.assert_array_equal(a, b)
    assert after[2:] == before["state"][2:]
    assert filt.counters["frames_rolled_back"] == 1
    filt.add_landmark, filt.update = real_add, real_update
    filt.update(before["frame"])  # the same frame again, now whole
    assert before["failed"] in filt.landmarks
    assert_whole(filt)
    for e in events[i:]:
        seq.add(e)
    assert_whole(filt)


def test_without_early_features_an_unpaired_candidate_becomes_a_feature_from_its_sightings():
    """``unpaired = "inverse-depth"`` alone: a candidate lost without an admissible pair (common
    with a fixed forward camera) becomes a feature built from its stored sightings, its clones
    go, and later bearings of it are fused against the feature."""
    run = simulate(dataclasses.replace(load_scenario("webmap_forward"), duration_max=120.0), 3)
    filt = EkfSlam(filter_config_for(run), make_initializer("constrained", unpaired="inverse-depth"), t0=0.0)
    seq = Sequencer(filt)
    fused_features = 0
    for e in run.events():
        for res in seq.add(e):
            fused_features += sum(s.kind == "inverse-depth" and s.fused for s in res.statuses)
    init = filt.initializer
    assert init.counters["to_feature_lost"] > 0 and init.features
    assert fused_features > 0
    assert_whole(filt, early=False)
