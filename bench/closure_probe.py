"""Where the landmark outliers and the gap to the causal optimum come from (issue 10, lap 2).

    python bench/closure_probe.py webmap_range60 --runs 3 --seed0 7200 [--causal] [--set k=v ...]

Per run, the default filter (constrained, FEJ) is traced at every frame: the NEES of every mapped
landmark against the truth, the pose NEES, and the frame's linearization error (how far the
bearings predicted at the corrected state are from the first-order prediction the update used,
in bearing sigmas). Printed: for each landmark that ends above 11.83, when it was committed,
when its NEES first crossed 11.83 and the frame's linearization error there; the largest
linearization errors of the run and when; and with ``--causal`` the filter's and the causal
optimum's position error at each prefix end (20 s apart). ``--set filter.key=value`` overrides a
filter configuration key (``iterations=3`` etc.).
"""
from __future__ import annotations

import argparse
import ast
import math
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from service.estimator import bearing  # noqa: E402
from service.estimator.angles import wrap  # noqa: E402
from service.estimator.filter import EkfSlam  # noqa: E402
from service.estimator.initializers import make_initializer  # noqa: E402
from service.estimator.sequencer import Sequencer  # noqa: E402
from service.samples import BearingFrame  # noqa: E402
from service.estimator.smoother import smooth_prefixes  # noqa: E402
from sim.evaluation.runner import (OUTLIER_NEES, _smoother_args, filter_config_for, models_for,  # noqa: E402
                                   prefix_ends, run_filter, run_phases, vehicle_errors)
from sim.simulate import simulate  # noqa: E402


def trace(run, overrides):
    filt = EkfSlam(filter_config_for(run, **overrides), make_initializer("constrained"), t0=0.0, **models_for(run))
    seq = Sequencer(filt)
    frame_lin: list[float] = []  # per frame: the largest linearization error (sigmas)
    inner = filt.fuse

    def fuse(rows):
        x0 = filt.state.x.copy()
        statuses = inner(rows)
        dx = filt.state.x - x0
        worst = 0.0
        for r, s in zip(rows, statuses):
            if r.kind != "landmark" or not s.fused:
                continue
            pose0, lm0 = x0[r.idx[:3]], x0[r.idx[3:5]]
            pose1, lm1 = pose0 + dx[r.idx[:3]], lm0 + dx[r.idx[3:5]]
            change = wrap(bearing.predict(pose1, lm1, 0.0, jacobians=False)
                          - bearing.predict(pose0, lm0, 0.0, jacobians=False))
            worst = max(worst, abs(change - float(r.H @ dx[r.idx])) / math.sqrt(r.R))
            _, Z_pose, Z_l = bearing.predict(pose0, lm0, 0.0)
            at_x0 = abs(change - float(np.concatenate([Z_pose, Z_l]) @ dx[r.idx])) / math.sqrt(r.R)
            fuse.worst_x0 = max(fuse.worst_x0, at_x0)
        fuse.worst = max(fuse.worst, worst)
        return statuses

    fuse.worst = fuse.worst_x0 = 0.0
    filt.fuse = fuse
    t, lm_nees, pose_nees, lin = [], [], [], []
    for e in run.events():
        for res in seq.add(e):
            if not isinstance(res.sample, BearingFrame):
                continue
            t.append(res.t)
            lin.append((fuse.worst, fuse.worst_x0))
            fuse.worst = fuse.worst_x0 = 0.0
            est = filt.landmark_estimates()
            lm_nees.append({lid: float((m - run.landmarks[lid]) @ np.linalg.solve(C, m - run.landmarks[lid]))
                            for lid, (m, C) in est.items()})
            err = vehicle_errors(run, np.array([res.t]), filt.state.x[None, :5])[0][[0, 3, 4]]
            P = filt.state.P_vehicle[np.ix_([0, 3, 4], [0, 3, 4])]
            pose_nees.append(float(err @ np.linalg.solve(P, err)))
    commits = {r.source_id: r for r in filt.init_log}
    lin = np.array(lin).reshape(-1, 2)
    return np.array(t), lm_nees, np.array(pose_nees), lin[:, 0], lin[:, 1], commits


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario")
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--seed0", type=int, default=7200)
    ap.add_argument("--causal", action="store_true")
    ap.add_argument("--set", action="append", default=[])
    a = ap.parse_args()
    overrides = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        try:
            overrides[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            overrides[k] = v
    for seed in range(a.seed0, a.seed0 + a.runs):
        run = simulate(a.scenario, seed)
        phases = run_phases(run)
        t, lm_nees, pose_nees, lin, lin_x0, commits = trace(run, overrides)
        print(f"\n== {a.scenario} seed {seed}: lap 2 at {phases['lap2']}, closure at {phases['closure']}")
        final = lm_nees[-1]
        out = sorted(lid for lid, v in final.items() if v > OUTLIER_NEES)
        print(f"landmarks {len(final)}, outliers {len(out)}; pose ANEES {pose_nees.mean():.2f}")
        for lid in out:
            series = np.array([d.get(lid, np.nan) for d in lm_nees])
            k = int(np.flatnonzero(series > OUTLIER_NEES)[0])
            c = commits.get(lid)
            d_truth = np.hypot(*(run.landmarks[lid] - run.frame_truth[k, 3:5]))
            print(f"  lm {lid:4d}: committed t={c.t:6.1f} parallax {math.degrees(abs(c.parallax)):5.1f} deg,"
                  f" NEES after commit {series[np.searchsorted(t, c.t)]:6.2f}; crossed 11.83 at t={t[k]:6.1f}"
                  f" (range then {d_truth:5.1f} m, frame lin err {lin[k]:.2f} sigma, max lin err within 2 s"
                  f" {lin[max(0, k - 10):k + 1].max():.2f}); final {series[-1]:6.1f}")
        top = np.argsort(lin)[::-1][:8]
        print("  largest frame linearization errors (sigma: used Jacobian / Jacobian at the prior, t): "
              + ", ".join(f"{lin[i]:.2f}/{lin_x0[i]:.2f}@{t[i]:.0f}" for i in sorted(top)))
        n_over = [sum(v > OUTLIER_NEES for v in d.values()) for d in lm_nees]
        jumps = np.flatnonzero(np.diff(n_over) > 0) + 1
        print("  frames where landmarks go over 11.83 (t: +count, lin err): "
              + ", ".join(f"{t[k]:.0f}: +{n_over[k] - n_over[k - 1]} ({lin[k]:.2f})" for k in jumps))
        for lo, hi in ((0, 0.1), (0.1, 0.3), (0.3, 1.0), (1.0, 1e9)):
            print(f"  frames with lin err in [{lo}, {hi}): {np.count_nonzero((lin >= lo) & (lin < hi))}")
        blocks = np.arange(0, t[-1] + 20, 20)
        print("  pose NEES per 20 s: " + " ".join(
            f"{pose_nees[(t >= b) & (t < b + 20)].mean():.1f}" for b in blocks[:-1] if np.any((t >= b) & (t < b + 20))))
        if a.causal:
            tr = run_filter(run, "constrained", **overrides)
            ends = prefix_ends(run, 20.0)
            sols = smooth_prefixes(run.imu, run.frames, ends, **_smoother_args(run),
                                   fallback_states=np.vstack([np.array(filter_config_for(run).x0), tr.x]),
                                   max_iterations=50)
            tc = np.array([s.t for s in sols])
            ec = vehicle_errors(run, tc, np.array([s.state for s in sols]))
            idx = np.minimum(np.searchsorted(tr.t, tc - 1e-9), len(tr.t) - 1)
            ef = vehicle_errors(run, tr.t[idx], tr.x[idx])
            print("  t:      " + " ".join(f"{x:5.0f}" for x in tc))
            print("  filter: " + " ".join(f"{np.hypot(e[3], e[4]):5.2f}" for e in ef))
            print("  causal: " + " ".join(f"{np.hypot(e[3], e[4]):5.2f}" for e in ec)
                  + f"  ({sum(not s.ok for s in sols)} implausible)")

if __name__ == "__main__":
    main()
