"""Two filter variants of one `bslam eval --cache` folder, compared run by run (the same runs).

    python bench/closure_compare.py CACHE [--a constrained] [--b constrained@oc] [--scenarios s1,s2]

Per scenario: outliers (final landmark NEES above 11.83) over scored landmarks against the nominal
0.27%; position RMSE over the causal optimum (ratio of the means at the prefix ends: whole run,
lap 2, after the loop closes); pose ANEES (mean over runs of the time average) with its 95% band;
the filter's CPU time per run; the paired position RMSE (runs won by b, Wilcoxon p two-sided).
Used for docs/estimator.md#observability-constrained-jacobians.
"""
from __future__ import annotations

import argparse
import math
import pickle
from collections import defaultdict
from pathlib import Path

import numpy as np

from sim.evaluation.montecarlo import anees_band, paired
from sim.evaluation.runner import NOMINAL_OUTLIER_RATE


def load(folder: str) -> dict:
    out: dict = defaultdict(dict)
    for p in Path(folder).glob("*.pkl"):
        with p.open("rb") as f:
            scenario, seed, metrics, batch = pickle.load(f)
        out[scenario][seed] = (metrics, batch)
    return out


def ratio(runs, batches, phase) -> float:
    f = [r.causal.get(phase, math.nan) for r in runs]
    c = [b.causal.get(phase, math.nan) for b in batches]
    ok = np.isfinite(f) & np.isfinite(c)
    return float(np.sum(np.asarray(f)[ok]) / np.sum(np.asarray(c)[ok])) if ok.any() else math.nan


def row(runs, batches) -> dict:
    n = min(len(r.nees_pose) for r in runs)
    out = sum(r.outliers for r in runs)
    scored = sum(r.landmarks_scored for r in runs)
    return dict(outliers=out, scored=scored, to_nominal=out / scored / NOMINAL_OUTLIER_RATE,
                ratios=[ratio(runs, batches, p) for p in ("all", "lap2", "closure")],
                anees=float(np.mean([r.nees_pose[:n] for r in runs])),
                rmse=float(np.mean([r.pos_rmse for r in runs])),
                cpu=float(np.mean([r.runtime_s for r in runs])))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--a", default="constrained")
    ap.add_argument("--b", default="constrained@oc")
    ap.add_argument("--scenarios", default="")
    args = ap.parse_args()
    data = load(args.cache)
    names = args.scenarios.split(",") if args.scenarios else sorted(data)
    print(f"| scenario (runs, seeds) | outliers / nominal: {args.a} / {args.b} | position RMSE / causal optimum "
          f"(run, lap 2, after closure): {args.a} / {args.b} | pose ANEES [95% band] | position RMSE (m) "
          f"| runs won by {args.b}, Wilcoxon p | filter CPU s per run |")
    print("|---|---|---|---|---|---|---|")
    for s in names:
        seeds = sorted(data[s])
        ra = [data[s][k][0][args.a] for k in seeds]
        rb = [data[s][k][0][args.b] for k in seeds]
        batches = [data[s][k][1] for k in seeds]
        a, b = row(ra, batches), row(rb, batches)
        lo, hi = anees_band(len(seeds), 3)
        p = paired([r.pos_rmse for r in ra], [r.pos_rmse for r in rb])
        rt = lambda x: ", ".join(f"{v:.3f}" for v in x["ratios"])  # noqa: E731
        print(f"| {s} ({len(seeds)}, {seeds[0]}-{seeds[-1]}) | {a['to_nominal']:.1f}x ({a['outliers']}/{a['scored']})"
              f" / {b['to_nominal']:.1f}x ({b['outliers']}/{b['scored']}) | {rt(a)} / {rt(b)} "
              f"| {a['anees']:.2f} / {b['anees']:.2f} [{lo:.2f}, {hi:.2f}] | {a['rmse']:.2f} / {b['rmse']:.2f} "
              f"| {p['wins_b']}/{p['n']}, p = {p['p_two_sided']:.3f} | {a['cpu']:.2f} / {b['cpu']:.2f} |")


if __name__ == "__main__":
    main()
