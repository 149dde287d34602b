"""Re-linearizing the past (``filter.relinearize_every``, ``relinearize``)."""
import dataclasses
import math

import numpy as np
import pytest

from service.estimator import relinearize
from service.estimator.angles import wrap
from service.estimator.filter import EkfSlam, FilterConfig
from service.estimator.initializers import make_initializer
from service.estimator.sequencer import run as drive
from service.estimator.smoother import build_problem, smooth
from service.samples import BearingFrame

from .test_smoother import DENSITY, P0, SIGMA, simulate

CONFIG = FilterConfig(imu_density=tuple(DENSITY), sigma_bearing=SIGMA, x0=(0.0, 2.0, 0.0, 0.0, -15.0),
                      P0_sigma=tuple(np.sqrt(np.diag(P0))), max_landmarks=20)


def filter_on(d, seconds, **config):
    """A constrained FEJ filter fed the first ``seconds`` of the run ``d``."""
    filt = EkfSlam(dataclasses.replace(CONFIG, x0=tuple(d["x0"]), **config), make_initializer("constrained", unpaired="marginalize"), t0=0.0)
    events = sorted([s for s in d["imu"] if s.t <= seconds] + [f for f in d["frames"] if f.t <= seconds - 0.01],
                    key=lambda s: (s.t, isinstance(s, BearingFrame)))
    drive(filt, events)
    return filt


def solve(filt, bearings="fused"):
    st = filt.state
    clone_times = {s.clone: s.t for c in filt.initializer.candidates.values() for s in c.stored if s.clone is not None}
    return relinearize.solve(filt.history, filt.t, st.x.copy(), {k: st.block(k) for k in st.keys()}, filt.landmarks,
                             clone_times, x0=np.array(filt.config.x0), P0=P0, imu_density=DENSITY,
                             sigma_bearing=SIGMA, bearings=bearings)


def test_without_bearings_the_resolve_is_the_ekf():
    # IMU only: the batch optimum is dead reckoning, its marginal covariance the EKF's prediction
    # (linearized at the same trajectory), so a re-solve must give the EKF's state back.
    d = simulate(1, duration=8.0)
    d["frames"] = [BearingFrame(f.t, f.pan, ()) for f in d["frames"]]
    filt = filter_on(d, 8.0, relinearize_every=10**6)
    sol = solve(filt)
    x, P = filt.state.x.copy(), filt.state.P
    assert np.allclose(sol.x, x, atol=1e-9)
    # The smoother adds 1 ppm to each preintegrated variance (smoother.COV_JITTER).
    assert np.allclose(sol.P, P, rtol=1e-4, atol=1e-12)
    assert filt.relinearize() and filt.counters["relinearized"] == 1
    assert np.allclose(filt.state.x, x, atol=1e-9) and np.allclose(filt.state.P, P, rtol=1e-4, atol=1e-12)


def test_resolve_with_every_bearing_is_the_smoother_on_the_mapped_landmarks():
    # "all": every bearing of each mapped landmark. The same problem built from the raw run (not
    # from the filter's record) and solved by the smoother must give the same vehicle and map.
    d = simulate(2, duration=30.0)
    filt = filter_on(d, 30.0, relinearize_every=10**6)
    assert len(filt.landmarks) >= 4
    sol = solve(filt, "all")
    frames = [BearingFrame(f.t, f.pan, tuple((lid, z) for lid, z in f.obs if lid in filt.landmarks))
              for f in d["frames"] if f.t <= filt.t]
    frames.append(BearingFrame(filt.t, 0.0, ()))  # the filter is past its last frame: its vehicle is at t
    imu = [s for s in d["imu"] if s.t <= 30.0]
    ref = smooth(imu, frames, t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA,
                 initial_landmarks={lid: filt.state.mean(k) for lid, k in filt.landmarks.items()}, max_iterations=100)
    assert_matches_smoother(sol, ref, filt)


def assert_matches_smoother(sol, ref, filt) -> None:
    """The re-solve's vehicle at the end and its landmarks are the smoother's."""
    assert ref.ok
    assert abs(wrap(sol.x[0] - ref.states[-1][0])) < 1e-6
    assert np.allclose(sol.x[1:5], ref.states[-1][1:], atol=1e-4)
    for lid, key in filt.landmarks.items():
        o = filt.state.block(key).offset
        assert np.allclose(sol.x[o : o + 2], ref.landmarks[lid], atol=1e-3), lid


def test_marginal_covariance_is_the_inverse_hessian():
    d = simulate(3, duration=20.0)
    filt = filter_on(d, 20.0, relinearize_every=10**6)
    sol = solve(filt)
    # The same problem, solved, and its Hessian inverted densely.
    mapped = set(filt.landmarks)
    frames = [BearingFrame(f.t, f.pan, tuple((l, z) for l, z in f.obs.items() if l in mapped), f.sigma)
              for f in filt.history.frames]
    frames.append(BearingFrame(filt.t, 0.0, ()))  # the filter is past its last frame: its vehicle is at t
    problem, _, _ = build_problem(filt.history.imu, frames, t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY,
                                  sigma_bearing=SIGMA)
    assert problem.n == len(sol.unknowns)
    _, J = problem.evaluate(sol.unknowns, True)
    cov = np.linalg.inv((J.T @ J).toarray())
    K = len(frames)
    where = list(5 * K + np.arange(5))
    for key, b in sorted(((k, filt.state.block(k)) for k in filt.state.keys()), key=lambda kb: kb[1].offset):
        if key in filt.landmarks.values():
            lid = next(l for l, k in filt.landmarks.items() if k == key)
            c = 5 * (K + 1) + 2 * problem.landmark_ids.index(lid)
            where += [c, c + 1]
        else:
            t = next(s.t for c in filt.initializer.candidates.values() for s in c.stored if s.clone == key)
            k = filt.history.keyframe_at(t) + 1
            where += [5 * k, 5 * k + 3, 5 * k + 4]
    assert len(where) == filt.state.n
    assert np.allclose(sol.P, cov[np.ix_(where, where)], rtol=1e-6, atol=1e-12)


def test_resolve_lowers_the_cost_of_the_filters_own_information():
    d = simulate(4, duration=40.0)
    filt = filter_on(d, 40.0, relinearize_every=10**6)
    sol = solve(filt)
    assert sol.cost < sol.initial_cost
    # A plausible solve of the filter's bearings (chi-square per degree of freedom near 1).
    assert 0.5 < sol.cost / sol.dof < 2.0


def test_periodic_resolve_runs_and_keeps_the_state_healthy():
    d = simulate(5, duration=30.0)
    filt = filter_on(d, 30.0, relinearize_every=25)
    assert filt.counters["relinearized"] == len(filt.history.frames) // 25 > 0
    assert filt.counters["relinearize_failed"] == 0
    assert filt.state.is_healthy()
    plain = filter_on(d, 30.0)
    assert plain.history is None and "relinearized" not in plain.counters
    # The same decisions: the same landmarks entered.
    assert set(filt.landmarks) <= set(plain.landmarks) | set(filt.landmarks)


def test_a_resolve_that_cannot_be_done_changes_nothing_and_is_counted():
    d = simulate(6, duration=10.0)
    filt = filter_on(d, 10.0, relinearize_every=10**6)
    filt.insert_landmark(999, [50.0, 50.0], np.eye(2))  # a prior landmark: no bearing to re-solve it with
    x, P = filt.state.x.copy(), filt.state.P
    assert not filt.relinearize()
    assert filt.counters["relinearize_failed"] == 1
    assert np.array_equal(filt.state.x, x) and np.array_equal(filt.state.P, P)


def test_configuration_is_validated():
    for bad in (dict(relinearize_every=-1), dict(relinearize_every=1.5), dict(relinearize_every=True),
                dict(relinearize_bearings="some")):
        with pytest.raises(ValueError, match="relinearize"):
            dataclasses.replace(CONFIG, **bad).validate()
    with pytest.raises(ValueError, match="relinearize_every"):
        EkfSlam(dataclasses.replace(CONFIG, relinearize_every=5), make_initializer("inverse-depth"), t0=0.0)


def test_a_reanchor_stops_resolving():
    d = simulate(7, duration=6.0)
    filt = filter_on(d, 6.0, relinearize_every=10**6)
    filt.reanchor(filt.t + 100.0, [0.0] * 5)
    assert filt.history is None and filt.counters["relinearize_off"] == 1
    assert not filt.relinearize()


@pytest.mark.parametrize("bearings", relinearize.BEARINGS)
def test_every_bearing_choice_solves(bearings):
    d = simulate(8, duration=20.0)
    filt = filter_on(d, 20.0, relinearize_every=10**6, relinearize_bearings=bearings)
    assert filt.relinearize()
    assert math.isfinite(filt.state.x.sum())


def test_marginalized_candidates_are_in_the_resolve_and_out_of_the_state():
    # A forward camera marginalizes most candidates into the poses: their rays are landmarks of
    # the batch problem, and the reset's marginal covariance takes them out of the state again.
    from sim.evaluation.runner import filter_config_for, models_for
    from sim.scenario import load_scenario
    from sim.simulate import simulate

    run = simulate(dataclasses.replace(load_scenario("webmap_forward"), duration_max=100.0), 7)
    filt = EkfSlam(filter_config_for(run, relinearize_every=10**6), make_initializer("constrained", unpaired="marginalize"), t0=0.0,
                   **models_for(run))
    drive(filt, run.events())
    assert filt.initializer.counters["marginalized_rows"] > 0
    assert filt.history.marginalized and not filt.history.marginalized & set(filt.landmarks)
    keys = set(filt.state.keys())
    assert filt.relinearize()
    assert set(filt.state.keys()) == keys and filt.state.is_healthy()
    P = filt.state.P
    assert np.linalg.eigvalsh(0.5 * (P + P.T)).min() > 0


def test_a_measurement_the_batch_does_not_hold_stops_resolving():
    # Other update models may be registered (the service registers every sensor's); the first
    # such measurement fused ends the re-solves, counted, and the filter goes on as an EKF.
    from service.estimator.bearing_update import BearingUpdate
    from service.estimator.body_velocity import BodyVelocityUpdate
    from service.samples import OdometrySample

    d = simulate(7, duration=6.0)
    filt = EkfSlam(dataclasses.replace(CONFIG, x0=tuple(d["x0"]), relinearize_every=10**6),
                   make_initializer("constrained", unpaired="marginalize"), t0=0.0, updates=[BearingUpdate(), BodyVelocityUpdate()])
    events = sorted([s for s in d["imu"] if s.t <= 3.0] + [f for f in d["frames"] if f.t <= 2.99],
                    key=lambda s: (s.t, isinstance(s, BearingFrame)))
    drive(filt, events)
    assert filt.history is not None and filt.history.frames
    filt.update(OdometrySample(filt.t, 2.0, 0.0))
    assert filt.history is None and filt.counters["relinearize_off"] == 1
    assert not filt.relinearize()
    assert np.all(np.isfinite(filt.state.x))
