"""Bounded re-solves (``filter.relinearize_window``, ``relinearize.solve_window``)."""
import dataclasses

import numpy as np
import pytest

from service.estimator import relinearize
from service.estimator.filter import EkfSlam
from service.estimator.initializers import make_initializer
from service.estimator.sequencer import Sequencer
from service.estimator.sequencer import run as drive
from service.estimator.smoother import smooth
from service.samples import BearingFrame

from .test_relinearize import CONFIG, DENSITY, SIGMA, assert_matches_smoother, filter_on, solve
from .test_smoother import simulate


def to_frame(d, k, **config):
    """A constrained FEJ filter fed the run ``d`` up to its ``k``-th frame (1-based) and no
    further: the filter is at that frame's time, right after its update (and re-solve)."""
    filt = EkfSlam(dataclasses.replace(CONFIG, x0=tuple(d["x0"]), **config), make_initializer("constrained", unpaired="marginalize"), t0=0.0)
    frame = d["frames"][k - 1]
    events = sorted([s for s in d["imu"] if s.t < frame.t] + d["frames"][: k - 1],
                    key=lambda s: (s.t, isinstance(s, BearingFrame)))
    drive(filt, events)
    covering = next(s for s in d["imu"] if s.t >= frame.t)
    filt.predict(covering, t_end=frame.t)
    filt.update(frame)
    return filt


def solve_window(filt):
    st = filt.state
    return relinearize.solve_window(filt.history, filt.t, st.x.copy(), {k: st.block(k) for k in st.keys()},
                                    filt.landmarks, filt._clone_times(), imu_density=DENSITY, sigma_bearing=SIGMA,
                                    bearings=filt.config.relinearize_bearings)


def test_a_window_over_the_whole_run_is_the_unbounded_resolve():
    # The window starts at the filter's start (its prior on the vehicle, nothing mapped): the
    # unbounded re-solve's problem, built another way, so the same solution and covariance.
    d = simulate(2, duration=30.0)
    filt = filter_on(d, 30.0, relinearize_every=10**6, relinearize_window=10**6)
    assert len(filt.landmarks) >= 4 and filt.history.start == 0.0
    ref, sol = solve(filt), solve_window(filt)
    assert sol.iterations == ref.iterations and np.isclose(sol.cost, ref.cost, rtol=1e-12)
    assert np.allclose(sol.x, ref.x, rtol=0, atol=1e-10)
    # The prior's share of the Hessian is formed apart (WindowProblem.normal): equal to rounding.
    assert np.all(np.abs(sol.P - ref.P) <= 1e-8 * np.sqrt(np.outer(np.diag(ref.P), np.diag(ref.P))))


def test_the_prior_alone_leaves_the_state_unchanged():
    # Right after a re-solve the window starts at the state itself: with no factor in it, the
    # solution is the prior, the vehicle, landmarks and clones as they are (the clones of the
    # start's own frame are the vehicle there, the older ones the anchor's poses).
    d = simulate(3, duration=30.0)
    filt = to_frame(d, 90, relinearize_every=45, relinearize_window=45)
    assert filt.counters["relinearized"] == 2 and filt.history.start == filt.t and not filt.history.frames
    times = set(filt._clone_times().values())
    assert len(filt.landmarks) >= 3 and filt.t in times and len(times) > 1
    sol = solve_window(filt)
    assert sol.dof == 0 and sol.cost < 1e-20
    assert np.allclose(sol.x, filt.state.x, rtol=0, atol=1e-12)
    # Inverted twice (the prior's whitener, the Hessian), to rounding relative to each entry's scale.
    P = filt.state.P
    assert np.all(np.abs(sol.P - P) <= 1e-8 * np.sqrt(np.outer(np.diag(P), np.diag(P))))


def test_a_window_without_bearings_is_the_ekf_prediction():
    # The prior (vehicle, landmarks and clones, correlated) and IMU only: the batch optimum is the
    # prediction from the anchor, its covariance the EKF's (linearized at the same trajectory).
    d = simulate(3, duration=30.0)
    filt = to_frame(d, 90, relinearize_every=90, relinearize_window=90)
    t_anchor = filt.t
    drive(filt, [s for s in d["imu"] if t_anchor < s.t <= t_anchor + 1.5])
    assert filt.t > t_anchor and not filt.history.frames
    sol = solve_window(filt)
    assert np.allclose(sol.x, filt.state.x, rtol=0, atol=1e-9)
    # The smoother adds 1 ppm to each preintegrated variance (smoother.COV_JITTER).
    assert np.allclose(sol.P, filt.state.P, rtol=1e-4, atol=1e-12)


def test_a_window_from_a_vehicle_prior_is_the_smoother_from_there():
    # Nothing seen before the window: its prior is the vehicle's Gaussian at its start, so with
    # every bearing of the mapped landmarks ("all") the re-solve is smoother.smooth started
    # there, on the raw run's frames after the start.
    d = simulate(4, duration=40.0)
    n_blind = 40
    d["frames"][:n_blind] = [BearingFrame(f.t, f.pan, ()) for f in d["frames"][:n_blind]]
    filt = to_frame(d, 2 * n_blind - 1, relinearize_every=n_blind, relinearize_window=n_blind,
                    relinearize_bearings="all")
    a = filt.history.anchors[0]
    assert filt.counters["relinearized"] == 1 and a.t == d["frames"][n_blind - 1].t and len(a.x) == 5
    assert len(filt.landmarks) >= 3
    sol = solve_window(filt)
    frames = [BearingFrame(f.t, f.pan, tuple((lid, z) for lid, z in f.obs if lid in filt.landmarks))
              for f in d["frames"] if a.t < f.t <= filt.t]
    imu = [s for s in d["imu"] if s.t > a.t]
    ref = smooth(imu, frames, t0=a.t, x0=a.x, P0=a.P, imu_density=DENSITY, sigma_bearing=SIGMA,
                 initial_landmarks={lid: filt.state.mean(k) for lid, k in filt.landmarks.items()}, max_iterations=100)
    assert_matches_smoother(sol, ref, filt)


def test_bounded_resolves_keep_the_history_bounded_and_the_state_healthy():
    d = simulate(5, duration=40.0)
    filt = filter_on(d, 40.0, relinearize_every=25, relinearize_window=50)
    h = filt.history
    assert filt.counters["relinearized"] == 199 // 25 and filt.counters["relinearize_failed"] == 0
    assert len(h.anchors) == 2 and len(h.frames) <= 50 + 25
    assert all(f.t > h.start for f in h.frames) and all(s.t > h.start for s in h.imu)
    assert all(te <= h.start < entered for _, te, _, _, _, entered in h.early)
    assert filt.state.is_healthy()
    P = filt.state.P
    assert np.linalg.eigvalsh(0.5 * (P + P.T)).min() > 0


def test_marginalized_candidates_before_the_window_are_in_it():
    # A forward camera marginalizes most candidates, from rays that began before the window:
    # those rays are early bearings, seen from the anchor's clones.
    from sim.evaluation.runner import filter_config_for, models_for
    from sim.scenario import load_scenario
    from sim.simulate import simulate as simulate_run

    run = simulate_run(dataclasses.replace(load_scenario("webmap_forward"), duration_max=100.0), 7)
    filt = EkfSlam(filter_config_for(run, relinearize_every=35, relinearize_window=70),
                   make_initializer("constrained", unpaired="marginalize"), t0=0.0, **models_for(run))
    seq, early = Sequencer(filt), 0
    for e in run.events():
        seq.add(e)
        early = max(early, len(filt.history.early))
    assert filt.counters["relinearized"] >= 10 and filt.counters["relinearize_failed"] == 0
    assert filt.initializer.counters["marginalized_rows"] > 0 and filt.state.is_healthy()
    assert early > 0 and filt.history.marginalized


def test_configuration_is_validated():
    for bad in (dict(relinearize_window=-1), dict(relinearize_window=1.5), dict(relinearize_window=True),
                dict(relinearize_window=70), dict(relinearize_every=30, relinearize_window=70)):
        with pytest.raises(ValueError, match="relinearize_window"):
            dataclasses.replace(CONFIG, **bad).validate()
    dataclasses.replace(CONFIG, relinearize_every=35, relinearize_window=70).validate()
    with pytest.raises(ValueError, match="relinearize_every"):
        EkfSlam(dataclasses.replace(CONFIG, relinearize_every=5, relinearize_window=10),
                make_initializer("inverse-depth"), t0=0.0)
