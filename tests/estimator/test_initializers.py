"""The initializers on short simulated runs: bookkeeping, the constraint, and the paper's claim."""
import dataclasses
import math

import numpy as np
import pytest

from service.estimator.initializers import NAMES, make_initializer
from service.estimator.initializers.delayed import DelayedInitializer
from sim.evaluation.runner import metrics, run_filter
from sim.scenario import load_scenario
from sim.simulate import simulate


@pytest.fixture(scope="module")
def short_run():
    sc = dataclasses.replace(load_scenario("densemap"), duration_max=90.0)
    return simulate(sc, 11)


@pytest.mark.parametrize("name", NAMES)
def test_state_holds_exactly_the_landmarks_clones_and_features(short_run, name):
    from service.estimator.filter import EkfSlam
    from service.estimator.sequencer import Sequencer
    from service.samples import ImuSample
    from sim.evaluation.runner import filter_config_for

    filt = EkfSlam(filter_config_for(short_run), make_initializer(name), t0=0.0)
    seq = Sequencer(filt)
    max_clones = 0
    for e in short_run.events():
        if isinstance(e, ImuSample):
            seq.add_motion(e)
        else:
            seq.add_measurement(e)
        keys = list(filt.state.keys())
        max_clones = max(max_clones, sum(k[0] == "clone" for k in keys))
    sizes = {"lm": 2, "clone": 3, "idp": 4}
    keys = list(filt.state.keys())
    assert filt.state.n == 5 + sum(sizes[k[0]] for k in keys)
    assert {k[1] for k in keys if k[0] == "lm"} == set(filt.landmarks)
    assert len(filt.landmarks) >= 20
    assert max_clones <= filt.config.max_clones
    init = filt.initializer
    if isinstance(init, DelayedInitializer):
        # Clones belong to live candidates only: none leaks after initialization or a drop.
        live = sum(len(c.stored) for c in init.candidates.values())
        assert sum(k[0] == "clone" for k in keys) == live
    P = filt.state.P
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    # Positive semi-definite, judged on the correlation matrix: first-pair's landmarks reach
    # variances of 1e13, where eigvalsh of P itself resolves nothing below eps * 1e13 ~ 1e-3.
    d = 1.0 / np.sqrt(np.diag(P))
    assert np.all(np.linalg.eigvalsh(P * np.outer(d, d)) > -1e-9)


def test_constrained_pairs_obey_the_constraint(short_run):
    tr = run_filter(short_run, "constrained")
    params = make_initializer("constrained").params
    assert tr.init_log
    for rec in tr.init_log:
        assert params.alpha_min <= abs(rec.parallax) <= math.pi - params.alpha_min
        assert rec.trigger in ("quality", "buffer_full", "lost", "max_wait")


def test_constrained_beats_the_naive_delayed_baselines(short_run):
    # The paper's claim, on a few fixed seeds: a better landmark at initialization, and a better
    # vehicle estimate. The Monte Carlo figures are in docs/results.md (bslam eval).
    sc = short_run.scenario
    init_err, pos = {}, {}
    for name in ("constrained", "parallax-threshold", "first-pair"):
        errs, rmse = [], []
        for seed in (1, 2, 3):
            run = simulate(sc, seed)
            m = metrics(run, run_filter(run, name))
            errs.append(np.median(m.init_err))
            rmse.append(m.pos_rmse)
        init_err[name], pos[name] = np.mean(errs), np.mean(rmse)
    for baseline in ("parallax-threshold", "first-pair"):
        assert init_err["constrained"] < init_err[baseline], init_err
        assert pos["constrained"] < pos[baseline], pos


@pytest.fixture(scope="module")
def slow_sweep_run():
    sc = dataclasses.replace(load_scenario("webmap_slow_sweep"), duration_max=70.0)
    return simulate(sc, 7205)


def test_a_full_buffer_only_thins_when_told_to(slow_sweep_run):
    # On a slowly panning camera the buffer fills with nearly consecutive frames and the
    # default decides there with the looser bound; "thin" waits for the quality bound instead.
    decide = run_filter(slow_sweep_run, "constrained")
    thin = run_filter(slow_sweep_run, "constrained", {"full_buffer": "thin"})
    assert any(rec.trigger == "buffer_full" for rec in decide.init_log)
    assert thin.init_log
    assert {rec.trigger for rec in thin.init_log} <= {"quality", "lost", "max_wait"}
    assert thin.init_counters["thinned"] > decide.init_counters.get("thinned", 0)


def test_full_buffer_rejects_an_unknown_choice():
    with pytest.raises(ValueError, match="full_buffer"):
        make_initializer("constrained", full_buffer="wait")
