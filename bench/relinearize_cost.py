"""What one re-solve of ``filter.relinearize_every`` costs, by map size and run length (issue 10).

    python bench/relinearize_cost.py --landmarks 100 1000 --frames 500 2000 [--bearings 10]
    python bench/relinearize_cost.py --landmarks 100 500 1000 --frames 70 140 --window

``--window``: the bounded re-solve (``relinearize.solve_window``) over ``--frames`` frames, every
landmark mapped before the window (in its prior, the anchor's dense covariance: 0.1 m
independent and 0.2 m common to all, as a map correlated through the poses is).

A synthetic history (no filter: the cost of ``relinearize.solve`` alone): a vehicle circling
(2 m/s, r = 15 m, IMU at 100 Hz, frames at 5 Hz), ``--landmarks`` on a disc of 40 m, each frame
seeing ``--bearings`` of those in front within 30 m, drawn at random (so that most are seen twice); the solve starts from the truth perturbed (0.2 m, 0.2
deg), as a warm start from the last re-solve would. Printed per case: the batch size, the solve's
CPU time split into Levenberg-Marquardt and the marginal covariance, and the per-frame amortized
cost at a period of 70 frames.
"""
from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from service.estimator import bearing, relinearize, smoother, vehicle  # noqa: E402
from service.estimator.angles import wrap  # noqa: E402
from service.estimator.state import Block  # noqa: E402
from service.samples import ImuSample  # noqa: E402

DENSITY = np.array([0.002, 0.01, 0.01])
SIGMA = math.radians(1.0)
P0 = np.diag([1e-6] * 5)


def history(n_landmarks: int, n_frames: int, per_frame: int, rng, window: bool = False):
    speed, radius = 2.0, 15.0
    x = np.array([0.0, speed, 0.0, 0.0, -radius])
    r = 40.0 * np.sqrt(rng.uniform(size=n_landmarks))
    a = rng.uniform(0.0, 2 * np.pi, n_landmarks)
    lms = np.column_stack([r * np.cos(a), r * np.sin(a)])
    u = np.array([speed / radius, 0.0, speed**2 / radius])
    h = relinearize.History(1 if window else 0)
    h.t0 = 0.0
    if window:  # every landmark mapped before the window: the anchor's prior holds them all
        n = 5 + 2 * n_landmarks
        C = np.kron(np.ones((n_landmarks, n_landmarks)), np.eye(2)) * 0.2**2 + np.eye(2 * n_landmarks) * 0.1**2
        P = np.zeros((n, n))
        P[:5, :5] = P0
        P[5:, 5:] = C
        mean = np.concatenate([x, (lms + 0.1 * rng.standard_normal(lms.shape)).ravel()])
        blocks = {("lm", i): Block(5 + 2 * i, 2) for i in range(n_landmarks)}
        h.advance(relinearize.Anchor(0.0, mean, P, blocks, {i: ("lm", i) for i in range(n_landmarks)}, {}))
    t, k = 0.0, 0
    truth = []
    for i in range(1, n_frames * 20 + 1):
        ti = i / 100.0
        if k < n_frames and (k + 1) / 5.0 + 0.0037 <= ti:
            tf = (k + 1) / 5.0 + 0.0037
            x = vehicle.propagate(x, u, tf - t, jacobians=False)
            t = tf
            d = lms - x[3:5]
            z = wrap(np.arctan2(d[:, 1], d[:, 0]) - x[0])
            front = np.flatnonzero((np.abs(z) < math.radians(70)) & (np.hypot(*d.T) < 30.0))
            near = rng.choice(front, size=min(per_frame, len(front)), replace=False)
            obs = {int(j): float(z[j] + SIGMA * rng.standard_normal()) for j in near}
            h.frame(t, 0.0, SIGMA, obs, {}, x, obs, {}, {})
            truth.append(x.copy())
            k += 1
        x = vehicle.propagate(x, u, ti - t, jacobians=False)
        t = ti
        h.motion(ti - 0.01, ImuSample(ti, *(u + DENSITY * 10.0 * rng.standard_normal(3))))
    for f, s in zip(h.frames, truth):
        f.x = s + np.array([math.radians(0.2), 0.0, 0.0, 0.2, 0.2]) * rng.standard_normal(5)
    seen = sorted({lid for f in h.frames for lid in f.obs})
    seen = [lid for lid in seen if sum(lid in f.obs for f in h.frames) >= 2]
    return h, lms, seen, t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--landmarks", type=int, nargs="+", default=[100, 1000])
    p.add_argument("--frames", type=int, nargs="+", default=[500, 2000])
    p.add_argument("--bearings", type=int, default=10)
    p.add_argument("--period", type=int, default=70)
    p.add_argument("--window", action="store_true", help="the bounded re-solve over --frames frames")
    args = p.parse_args()
    rng = np.random.default_rng(1)
    if args.window:
        window_cost(args, rng)
        return
    print("| landmarks mapped | frames | bearings | LM s (iterations) | covariance s | total s | per frame at period "
          f"{args.period}, ms |")
    print("|---|---|---|---|---|---|---|")
    for n_lm in args.landmarks:
        for n_frames in args.frames:
            h, lms, seen, t = history(n_lm, n_frames, args.bearings, rng)
            x = np.concatenate([h.frames[-1].x, (lms[seen] + 0.2 * rng.standard_normal((len(seen), 2))).ravel()])
            blocks = {("lm", lid): Block(5 + 2 * i, 2) for i, lid in enumerate(seen)}
            landmarks = {lid: ("lm", lid) for lid in seen}
            # Split the time: the solve with a zero-iteration covariance step is not separable, so
            # time the LM alone on the same problem, then the whole solve.
            c0 = time.process_time()
            sol = relinearize.solve(h, t, x, blocks, landmarks, {}, x0=h.frames[0].x, P0=P0, imu_density=DENSITY,
                                    sigma_bearing=SIGMA)
            total = time.process_time() - c0
            frames = [f for f in h.frames]
            c0 = time.process_time()
            from service.samples import BearingFrame
            bf = [BearingFrame(f.t, f.pan, tuple(f.obs.items()), f.sigma) for f in frames]
            problem, x_init, _ = smoother.build_problem(h.imu, bf, t0=0.0, x0=h.frames[0].x, P0=P0, imu_density=DENSITY,
                                                        sigma_bearing=SIGMA,
                                                        initial_states=np.vstack([h.frames[0].x, [f.x for f in frames]]),
                                                        initial_landmarks={lid: x[5 + 2 * i: 7 + 2 * i] for i, lid in enumerate(seen)})
            smoother.levenberg_marquardt(problem.evaluate, x_init, max_iterations=relinearize.MAX_ITERATIONS,
                                         ftol=smoother.PREFIX_FTOL)
            lm = time.process_time() - c0
            nb = sum(len(f.obs) for f in frames)
            print(f"| {len(seen)} | {n_frames} | {nb} | {lm:.2f} ({sol.iterations}) | {max(total - lm, 0.0):.2f} | "
                  f"{total:.2f} | {1000 * total / args.period:.0f} |", flush=True)


def window_cost(args, rng) -> None:
    print("| landmarks mapped | window frames | bearings | one re-solve s (iterations) | per frame at period "
          f"{args.period}, ms |")
    print("|---|---|---|---|---|")
    for n_lm in args.landmarks:
        for n_frames in args.frames:
            h, lms, _, t = history(n_lm, n_frames, args.bearings, rng, window=True)
            a = h.anchors[0]
            x = np.concatenate([h.frames[-1].x, a.x[5:]])
            c0 = time.process_time()
            sol = relinearize.solve_window(h, t, x, dict(a.blocks), dict(a.landmarks), {}, imu_density=DENSITY,
                                           sigma_bearing=SIGMA)
            total = time.process_time() - c0
            nb = sum(len(f.obs) for f in h.frames)
            print(f"| {n_lm} | {n_frames} | {nb} | {total:.2f} ({sol.iterations}) | {1000 * total / args.period:.0f} |",
                  flush=True)


if __name__ == "__main__":
    main()
