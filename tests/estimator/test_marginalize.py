"""A candidate decided without a good enough pair, marginalized (``initializer.unpaired =
"marginalize"``, delayed.py ``_marginalize``): its landmark is eliminated from its stored rays
and the rows left constrain the poses that saw it (docs/estimator.md#the-forward-camera)."""
import dataclasses
import math

import numpy as np
import pytest

from service.estimator.angles import wrap
from service.estimator.filter import EkfSlam
from service.estimator.initializers import make_initializer
from service.estimator.initializers.delayed import DelayedParams
from service.estimator.sequencer import Sequencer
from sim.evaluation.runner import filter_config_for, metrics, run_filter, sightings_by_landmark
from sim.scenario import load_scenario
from sim.simulate import simulate

from .test_ray_commit import KEY, SIGMA, candidate_filter, widest_pair


def assert_same_state(a, b, atol=1e-9):
    assert a.state.keys() == b.state.keys()
    np.testing.assert_allclose(a.state.x, b.state.x, atol=atol)
    scale = np.sqrt(np.outer(np.diag(b.state.P), np.diag(b.state.P)))
    np.testing.assert_allclose(a.state.P / scale, b.state.P / scale, atol=atol)


@pytest.mark.parametrize("jacobians", ["fej", "standard"])
def test_the_marginalized_rows_are_the_ray_commit_with_its_landmark_marginalized_out(jacobians):
    # The ray commit appends the landmark from two rows and fuses the other n - 2; removing
    # the landmark afterwards must leave exactly what fusing those n - 2 rows alone leaves.
    # (A seed whose rows all pass the ray commit's gate per row: the marginalized rows are
    # gated jointly, so where the two gates differ the states would too.)
    a, cand_a = candidate_filter(jacobians, noise=SIGMA, seed=4)
    b, cand_b = candidate_filter(jacobians, noise=SIGMA, seed=4)
    before = a.state.x.copy()
    statuses = a.initializer._marginalize(a.port, cand_a)
    assert len(statuses) == len(cand_a.stored) - 2 and all(s.fused for s in statuses)
    committed = b.initializer._commit_rays(b.port, cand_b, widest_pair(b, cand_b), None, KEY)
    assert committed is not None and all(s.fused for s in committed)
    b.port.remove([KEY])
    assert_same_state(a, b, atol=1e-8)
    assert np.abs(a.state.x - before).max() > 1e-6  # the poses did move
    assert a.initializer.counters["marginalized_rows"] == len(cand_a.stored) - 2


def test_rays_that_do_not_agree_are_not_fused_at_all():
    filt, cand = candidate_filter("fej", noise=SIGMA)
    untouched, _ = candidate_filter("fej", noise=SIGMA)
    cand.stored[3].z = wrap(cand.stored[3].z + math.radians(15.0))  # one bearing 15 sigmas off
    assert filt.initializer._marginalize(filt.port, cand) == []
    assert filt.initializer.counters["marginalize_gate"] == 1
    assert_same_state(filt, untouched, atol=0.0)


def test_rays_without_a_point_in_front_are_not_fused():
    filt, cand = candidate_filter("fej", noise=0.0)
    untouched, _ = candidate_filter("fej", noise=0.0)
    for s in cand.stored:
        s.z = wrap(s.z + math.pi)  # they meet behind every camera
    assert filt.initializer._marginalize(filt.port, cand) == []
    assert filt.initializer.counters["marginalize_no_point"] == 1
    assert_same_state(filt, untouched, atol=0.0)


def test_ray_features_are_the_default_and_an_unknown_choice_is_refused():
    assert DelayedParams().unpaired == "ray-feature"  # marginalized when the rays do not fix a feature
    with pytest.raises(ValueError, match="initializer.unpaired"):
        DelayedParams(unpaired="keep")


@pytest.fixture(scope="module")
def forward_run():
    return simulate(dataclasses.replace(load_scenario("webmap_forward"), duration_max=150.0), 7)


def test_on_a_forward_camera_the_lost_candidates_constrain_the_vehicle(forward_run):
    # Almost no candidate of a 60 deg forward camera reaches a pair good enough to be mapped:
    # dropped, its bearings are lost and the filter dead-reckons; marginalized, they are used.
    seen = sightings_by_landmark(forward_run)
    dropped = run_filter(forward_run, "constrained", {"unpaired": "drop"})
    used = run_filter(forward_run, "constrained", {"unpaired": "marginalize"})
    assert dropped.init_counters["dropped_lost"] > 5
    assert used.init_counters["marginalized_lost"] == dropped.init_counters["dropped_lost"]
    assert used.init_counters["marginalized_rows"] > 50
    assert metrics(forward_run, used, seen).pos_rmse < metrics(forward_run, dropped, seen).pos_rmse


def test_a_marginalized_candidate_leaves_no_block_behind(forward_run):
    filt = EkfSlam(filter_config_for(forward_run), make_initializer("constrained", unpaired="marginalize"), t0=0.0)
    seq = Sequencer(filt)
    for e in forward_run.events():
        seq.add(e)
    init = filt.initializer
    assert init.counters["marginalized_lost"] > 0
    clones = [k for k in filt.state.keys() if isinstance(k, tuple) and k[0] == "clone"]
    assert len(clones) == sum(len(c.stored) for c in init.candidates.values()) == init._n_clones
    assert set(filt.state.keys()) - set(clones) == set(filt.landmarks.values())
    P = filt.state.P
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    assert np.linalg.eigvalsh(P).min() > 0


def test_the_joint_gate_quantile_is_scipys_chi2_to_the_last_digit():
    from scipy.stats import chi2

    from service.estimator.initializers.delayed import chi2_quantile

    for p in (0.95, 0.99, 0.999):
        for dof in range(1, 101):
            assert chi2_quantile(p, dof) == float(chi2.ppf(p, dof))


def test_the_service_does_not_import_scipy_stats():
    """scipy.stats is 30 MB of resident memory the running service does not need (the
    evaluation's smoother uses it, and imports it itself)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", "import sys, service.loop, service.cli; "
                          "print(sorted(m for m in sys.modules if m.startswith('scipy.stats')))"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
