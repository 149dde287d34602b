"""The batch optimum on IMU + bearings: exact preintegration, analytic Jacobian, accuracy."""
import math

import numpy as np
import pytest

from service.estimator import bearing, smoother, vehicle
from service.estimator.angles import wrap
from service.estimator.smoother import (build_problem, landmark_covariances, placeable, smooth, smooth_prefixes,
                                        solved_parallax, triangulate)
from service.samples import BearingFrame, ImuSample

from .numdiff import jacobian

DENSITY = np.array([0.003, 0.03, 0.03])  # gyro rad/s/sqrt(Hz), accel m/s^2/sqrt(Hz)
SIGMA = math.radians(0.5)
P0 = np.diag([1e-4] * 5)


def simulate(seed, duration=60.0, noise=True, n_landmarks=12, imu_rate=100.0, frame_rate=5.0):
    """A vehicle circling (r = 15 m, 2 m/s) among landmarks on rings of 7 m and 24 m.

    Truth is ``vehicle.propagate`` at the IMU rate, cut at the frame times (offset from the IMU
    clock on purpose, so frames fall between samples). The pan sweeps; the camera sees +-70 deg
    out to 25 m.
    """
    rng = np.random.default_rng(seed)
    speed, radius = 2.0, 15.0
    x0 = np.array([0.0, speed, 0.0, 0.0, -radius])
    ang = np.linspace(0.0, 2 * np.pi, n_landmarks, endpoint=False)
    ring = np.where(np.arange(n_landmarks) % 2 == 0, 7.0, 24.0)
    lms = {i: ring[i] * np.array([math.cos(ang[i]), math.sin(ang[i])]) for i in range(n_landmarks)}
    dt = 1.0 / imu_rate
    imu_t = np.arange(1, int(round(duration * imu_rate)) + 1) * dt
    frame_t = np.arange(1, int(duration * frame_rate)) / frame_rate + 0.0037
    u = np.array([speed / radius, 0.0, speed**2 / radius])
    imu, frames, truth = [], [], [x0]
    x, t, fi = x0.copy(), 0.0, 0
    for tk in imu_t:
        while fi < len(frame_t) and frame_t[fi] <= tk:
            x = vehicle.propagate(x, u, frame_t[fi] - t, jacobians=False)
            t = frame_t[fi]
            truth.append(x)
            pan = 0.4 * math.sin(0.2 * t)
            obs = []
            for lid, lm in lms.items():
                z = bearing.predict(x[list(vehicle.POSE)], lm, pan, jacobians=False)
                if np.hypot(*(lm - x[3:5])) < 25.0 and abs(z) < math.radians(70):
                    obs.append((lid, wrap(z + SIGMA * rng.standard_normal()) if noise else z))
            frames.append(BearingFrame(t=t, pan=pan, obs=tuple(obs)))
            fi += 1
        if tk > t:
            x = vehicle.propagate(x, u, tk - t, jacobians=False)
            t = tk
        um = u + DENSITY / math.sqrt(dt) * rng.standard_normal(3) if noise else u
        imu.append(ImuSample(tk, *um))
    return dict(imu=imu, frames=frames, truth=np.array(truth), landmarks=lms, x0=x0)


def run(d, **kw):
    args = dict(t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA)
    args.update(kw)
    return smooth(d["imu"], d["frames"], **args)


def pos_rms(states, truth):
    return float(np.sqrt(np.mean(np.sum((states[:, 3:5] - truth[:, 3:5]) ** 2, axis=1))))


def test_preintegration_reproduces_propagate():
    # Irregular IMU, random inputs; frames between samples, on a sample, and two frames inside one
    # sample's interval (a keyframe interval of a single split piece).
    rng = np.random.default_rng(3)
    imu_t = np.cumsum(rng.uniform(0.005, 0.02, 300))
    U = rng.normal(size=(300, 3)) * [0.5, 1.0, 1.0]
    imu = [ImuSample(t, *u) for t, u in zip(imu_t, U)]
    frame_t = np.sort(np.concatenate([rng.uniform(imu_t[0], imu_t[-1], 12), [imu_t[100]]]))
    inside = imu_t[200] + np.array([0.3, 0.6]) * (imu_t[201] - imu_t[200])
    frame_t = np.sort(np.concatenate([frame_t, inside]))
    frames = [BearingFrame(t=t, pan=0.0, obs=()) for t in frame_t]
    x0 = np.array([0.3, 1.0, -0.5, 2.0, 3.0])
    t0 = 0.5 * imu_t[0]  # the first sample holds from t0
    # Sample by sample, splitting a sample at a frame with its own inputs on both parts.
    x, t, states = x0.copy(), t0, [x0]
    for s in imu:
        for tf in frame_t[(frame_t > t) & (frame_t <= s.t)]:
            x = vehicle.propagate(x, (s.wz, s.fx, s.fy), tf - t, jacobians=False)
            t = tf
            states.append(x)
        if s.t > t:
            x = vehicle.propagate(x, (s.wz, s.fx, s.fy), s.t - t, jacobians=False)
            t = s.t
    states = np.array(states)
    args = dict(t0=t0, x0=x0, P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA)
    problem, x_dr, _ = build_problem(imu, frames, **args)
    np.testing.assert_allclose(problem.split(x_dr)[0], states, atol=1e-9)  # dead reckoning
    problem, x_init, _ = build_problem(imu, frames, initial_states=states, **args)
    r = problem.evaluate(x_init)
    assert np.abs(r[problem.rows_imu]).max() < 1e-6


def test_jacobian_matches_finite_differences():
    d = simulate(5, duration=6.0, n_landmarks=6)
    problem, x_init, dropped = build_problem(
        d["imu"], d["frames"], t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA
    )
    assert len(problem.landmark_ids) >= 2 and problem.rows_bearing.stop > problem.rows_bearing.start
    x = x_init + np.random.default_rng(0).normal(scale=0.05, size=x_init.size)
    _, J = problem.evaluate(x, True)
    J_num = jacobian(problem.evaluate, x)
    scale = np.abs(J_num).max(axis=0, keepdims=True) + 1.0
    np.testing.assert_allclose(J.toarray() / scale, J_num / scale, atol=1e-6)


def test_smoother_beats_dead_reckoning():
    d = simulate(1)
    problem, x_dr, _ = build_problem(
        d["imu"], d["frames"], t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA
    )
    res = run(d)
    assert res.converged
    assert res.times.shape == (len(d["frames"]) + 1,) and res.states.shape == d["truth"].shape
    dr, sm = pos_rms(problem.split(x_dr)[0], d["truth"]), pos_rms(res.states, d["truth"])
    assert sm < 0.3 * dr, (sm, dr)
    # Heading is pinned mostly by the prior (0.57 deg) and the loop closure: a sanity bound only.
    heading = np.sqrt(np.mean(wrap(res.states[:, 0] - d["truth"][:, 0]) ** 2))
    assert heading < math.radians(1.5)
    lm_err = [np.linalg.norm(res.landmarks[i] - d["landmarks"][i]) for i in res.landmarks]
    assert len(lm_err) == len(d["landmarks"]) and np.median(lm_err) < 1.0 and max(lm_err) < 3.0
    # The data follows the model, so the minimum chi-square is chi-square(dof) distributed.
    assert abs(res.cost - res.dof) < 5 * math.sqrt(2 * res.dof), (res.cost, res.dof)


def test_noiseless_data_recovers_the_truth_from_a_perturbed_start():
    d = simulate(2, noise=False)
    rng = np.random.default_rng(4)
    start = d["truth"] + rng.normal(scale=[0.05, 0.2, 0.2, 1.0, 1.0], size=d["truth"].shape)
    lms = {i: lm + rng.normal(scale=1.0, size=2) for i, lm in d["landmarks"].items()}
    res = run(d, initial_states=start, initial_landmarks=lms)
    assert res.converged and res.cost < 1e-12
    err = res.states - d["truth"]
    err[:, 0] = wrap(err[:, 0])
    assert np.abs(err).max() < 1e-6
    for i, lm in res.landmarks.items():
        np.testing.assert_allclose(lm, d["landmarks"][i], atol=1e-6)


def test_landmarks_seen_once_or_untriangulable_are_dropped():
    d = simulate(1, duration=10.0)
    frames = list(d["frames"])
    x = d["truth"][3]
    z = bearing.predict(x[list(vehicle.POSE)], [x[3] + 5.0, x[4]], frames[2].pan, jacobians=False)
    frames[2] = BearingFrame(frames[2].t, frames[2].pan, frames[2].obs + ((99, z),))
    res = smooth(d["imu"], frames, t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA)
    assert 99 not in res.landmarks and "fewer than 2" in res.dropped[99]


def test_triangulate():
    lm = np.array([3.0, 4.0])
    origins = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 8.0]])
    angles = np.arctan2(lm[1] - origins[:, 1], lm[0] - origins[:, 0])
    point, _ = triangulate(origins, angles)
    np.testing.assert_allclose(point, lm, atol=1e-12)
    assert triangulate(origins[:2], [0.3, 0.3 + 1e-4])[0] is None  # parallel
    assert triangulate(origins[:2], angles[:2] + math.pi)[0] is None  # behind both


def bad_inputs():
    d = simulate(1, duration=3.0)
    imu, frames = d["imu"], d["frames"]
    good = dict(t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA)
    nan_x0 = d["x0"].copy()
    nan_x0[2] = np.nan
    return [
        ("x0", imu, frames, dict(good, x0=nan_x0)),
        ("x0", imu, frames, dict(good, x0=np.zeros(4))),
        ("P0", imu, frames, dict(good, P0=-P0)),
        ("P0", imu, frames, dict(good, P0=np.triu(np.ones((5, 5))))),
        ("imu_density", imu, frames, dict(good, imu_density=[0.0, 0.1, 0.1])),
        ("sigma_bearing", imu, frames, dict(good, sigma_bearing=float("nan"))),
        ("t0", imu, frames, dict(good, t0=float("inf"))),
        ("frames", imu, frames[::-1], good),
        ("imu", imu[::-1], frames, good),
        ("imu", imu[: len(imu) // 2], frames, good),
        ("after t0", imu, frames, dict(good, t0=frames[0].t)),
        ("initial_states", imu, frames, dict(good, initial_states=np.zeros((3, 5)))),
        ("initial_landmarks", imu, frames, dict(good, initial_landmarks={0: [np.nan, 1.0]})),
        ("ImuSample", [(0.1, 0.0, 0.0, 0.0)] + imu, frames, good),
        ("max_iterations", imu, frames, dict(good, max_iterations=0)),
    ]


@pytest.mark.parametrize("what, imu, frames, kw", bad_inputs(), ids=lambda v: v if isinstance(v, str) else "")
def test_bad_input_raises(what, imu, frames, kw):
    with pytest.raises(ValueError, match=what):
        smooth(imu, frames, **kw)


def test_an_implausible_chi_square_is_a_failed_solve():
    d = simulate(1, duration=20.0)
    good = run(d)
    assert good.ok and good.failure == "" and good.chi2_bounds[0] < good.dof < good.chi2_bounds[1]
    # Claiming bearings 3x better than they are: the optimizer still stops ("converged"), but
    # the chi-square is ~9 dof, so the solve does not count.
    bad = run(d, sigma_bearing=SIGMA / 3.0)
    assert bad.converged and not bad.plausible and not bad.ok
    assert "chi2/dof" in bad.failure


def test_a_landmark_without_solved_parallax_is_not_placed():
    d = simulate(1, duration=20.0)
    far = np.array([3000.0, 500.0])  # seen from a 15 m circle: about 0.6 deg of parallax at most
    frames = []
    for f, x in zip(d["frames"], d["truth"][1:]):
        z = bearing.predict(x[list(vehicle.POSE)], far, f.pan, jacobians=False)
        frames.append(BearingFrame(f.t, f.pan, f.obs + ((77, z),)))
    res = smooth(d["imu"], frames, t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA)
    assert 77 not in res.landmarks and "solved parallax" in res.unplaced[77]
    assert res.landmarks.keys() == run(d).landmarks.keys()  # the others are placed as before


def _solution_vector(problem, res):
    solved = {**res.landmarks, **res.unplaced_points}
    return np.concatenate([res.states.ravel(), np.concatenate([solved[i] for i in problem.landmark_ids])])


def test_landmark_covariances_are_the_blocks_of_the_inverse_curvature(monkeypatch):
    d = simulate(4, duration=20.0)
    args = dict(t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA)
    problem, _, _ = build_problem(d["imu"], d["frames"], **args)
    monkeypatch.setattr(smoother, "_MARGINAL_COLUMNS", 4)  # several blocks of right-hand sides
    res = smooth(d["imu"], d["frames"], **args, covariances=True)
    assert res.ok and sorted(res.landmark_covariances) == problem.landmark_ids
    _, J = problem.evaluate(_solution_vector(problem, res), True)
    dense = np.linalg.inv((J.T @ J).toarray())
    ns = 5 * problem.n_states
    for n, lid in enumerate(problem.landmark_ids):
        block = dense[ns + 2 * n:ns + 2 * n + 2, ns + 2 * n:ns + 2 * n + 2]
        np.testing.assert_allclose(res.landmark_covariances[lid], block, rtol=1e-8, atol=1e-12)
    assert not smooth(d["imu"], d["frames"], **args).landmark_covariances  # only when asked


class _FakeFactor:
    def __init__(self, value):
        self.value = value

    def solve(self, E):
        return np.full(E.shape, self.value)


@pytest.mark.parametrize("fault", ["singular", "not finite", "not positive definite"])
def test_landmark_covariances_of_a_broken_curvature_are_left_out(monkeypatch, fault):
    d = simulate(4, duration=10.0)
    problem, x, _ = build_problem(d["imu"], d["frames"], t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY,
                                  sigma_bearing=SIGMA)
    assert landmark_covariances(problem, x)  # the real factor gives them all

    def broken(*_, **__):
        if fault == "singular":
            raise RuntimeError("Factor is exactly singular")
        return _FakeFactor(math.nan if fault == "not finite" else -1.0)

    monkeypatch.setattr(smoother, "splu", broken)
    assert landmark_covariances(problem, x) == {}  # no covariance rather than a wrong one


def test_landmark_covariances_are_consistent_over_noisy_runs():
    # The solution's landmark NEES under its own covariances averages the 2 dof of a consistent
    # Gaussian; a covariance off by a factor of 2 either way would put the mean near 1 or 4. The
    # prior's mean is drawn from the prior (the truth is the simulation's start): a prior centred on
    # the truth would make every covariance conservative (measured: mean 1.3 over 64 runs).
    nees = []
    for seed in range(32):
        d = simulate(100 + seed, duration=20.0)
        rng = np.random.default_rng(seed)
        res = run(d, covariances=True, x0=d["x0"] + np.sqrt(np.diag(P0)) * rng.standard_normal(5))
        assert res.ok
        for lid, p in res.landmarks.items():
            e = p - d["landmarks"][lid]
            nees.append(float(e @ np.linalg.solve(res.landmark_covariances[lid], e)))
    assert len(nees) >= 200
    # Over other seeds the mean of 32 runs ranged 1.63-2.38 (five sets): runs share their errors.
    assert 1.4 < np.mean(nees) < 2.9, np.mean(nees)


def test_solved_parallax_and_placeable():
    cams = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 0.0]])
    point = np.array([5.0, 5.0])
    assert solved_parallax(cams, point) == pytest.approx(math.pi / 2)
    assert placeable(math.radians(3.1), math.radians(1.0))
    assert not placeable(math.radians(2.9), math.radians(1.0))
    assert not placeable(math.radians(0.4), math.radians(0.01))  # MIN_PARALLAX floors it


def test_prefix_solutions_are_causal_and_match_a_solve_on_the_prefix():
    d = simulate(3, duration=30.0)
    args = dict(t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA)
    ends = [25, 75, len(d["frames"])]
    sols = smooth_prefixes(d["imu"], d["frames"], ends, **args, fallback_states=d["truth"])
    assert [s.frames for s in sols] == ends and all(s.ok for s in sols)
    for s, k in zip(sols, ends):
        # The same prefix solved from scratch, with no data after its last frame at all.
        t_end = d["frames"][k - 1].t
        imu = [u for u in d["imu"] if u.t <= t_end + 0.011]
        ref = smooth(imu, d["frames"][:k], **args, max_iterations=100)
        assert s.t == pytest.approx(t_end)
        assert s.cost == pytest.approx(ref.cost, rel=1e-4)
        assert np.abs(s.state[3:5] - ref.states[-1][3:5]).max() < 1e-3
        assert s.start in ("warm", "fallback")


def test_prefix_ends_must_increase_within_the_run():
    d = simulate(3, duration=5.0)
    args = dict(t0=0.0, x0=d["x0"], P0=P0, imu_density=DENSITY, sigma_bearing=SIGMA)
    for ends in ([5, 5], [0, 3], [3, len(d["frames"]) + 1]):
        with pytest.raises(ValueError, match="ends"):
            smooth_prefixes(d["imu"], d["frames"], ends, **args)
