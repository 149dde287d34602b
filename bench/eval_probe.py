"""Probe an initializer's parameters against another initializer on the same runs (filters only).

    python bench/eval_probe.py corridor --runs 30 --param rel_sigma_max=0.03 --param rel_sigma_max_forced=0.05

Runs ``constrained`` (default FEJ filter) with the given parameter overrides, the default
``constrained`` and ``--against`` (inverse depth) on seeds ``seed0..seed0+runs-1``, and prints
position RMSE (mean, median), time-averaged pose ANEES, landmarks and outliers, and the paired
comparison (wins, Wilcoxon) of the probed variant against each of the other two. No references
are solved, so it is cheap enough to try a parameter before a full ``bslam eval``.
"""
from __future__ import annotations

import argparse
import ast

import numpy as np

from sim.evaluation.montecarlo import anees_band, paired
from sim.evaluation.runner import metrics, run_filter, sightings_by_landmark
from sim.simulate import simulate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--seed0", type=int, default=0)
    p.add_argument("--initializer", default="constrained")
    p.add_argument("--param", action="append", default=[], help="name=value, an initializer parameter")
    p.add_argument("--against", default="inverse-depth")
    args = p.parse_args()
    params = {k: ast.literal_eval(v) for k, _, v in (s.partition("=") for s in args.param)}
    variants = {"probe": (args.initializer, params), "default": (args.initializer, {}), args.against: (args.against, {})}
    out = {k: [] for k in variants}
    for seed in range(args.seed0, args.seed0 + args.runs):
        run = simulate(args.scenario, seed)
        seen = sightings_by_landmark(run)
        for k, (name, prm) in variants.items():
            out[k].append(metrics(run, run_filter(run, name, prm), seen))
    lo, hi = anees_band(args.runs, 3)
    print(f"{args.scenario}, {args.runs} runs from seed {args.seed0}; probe = {args.initializer} {params}")
    print(f"pose ANEES 95% band [{lo:.2f}, {hi:.2f}]")
    for k, runs in out.items():
        rm = [r.pos_rmse for r in runs]
        anees = float(np.mean(np.mean([r.nees_pose[: min(len(x.nees_pose) for x in runs)] for r in runs], axis=0)))
        n_out, n_lm = sum(r.outliers for r in runs), sum(r.landmarks_scored for r in runs)
        print(f"  {k:14s} position RMSE mean {np.mean(rm):.2f} median {np.median(rm):.2f} m; pose ANEES {anees:.2f}; "
              f"landmarks {np.mean([r.landmarks_initialized for r in runs]):.1f}/run; outliers {n_out}/{n_lm}")
    for k in list(out)[1:]:
        c = paired([r.pos_rmse for r in out["probe"]], [r.pos_rmse for r in out[k]])
        print(f"  probe vs {k}: position RMSE won {c['wins_a']}/{c['n']}, median difference {c['median_diff']:.3f} m, "
              f"Wilcoxon p two-sided {c['p_two_sided']:.3g}, p (probe worse) {c['p_a_worse']:.3g}")


if __name__ == "__main__":
    main()
