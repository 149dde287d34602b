"""A change to the filter, paired against a committed evaluation's runs: each (scenario, seed) of a
``bslam eval --cache`` folder filled at the base commit is run again with this tree's filter (its
default, or with filter and initializer overrides), filters only, and compared run by run with
the cached filter and its cached causal optimum (which does not depend on the filter).

    make results                                   # at the base commit: fills out/eval-cache
    python bench/paired_filters.py --cache out/eval-cache --scenarios densemap_range15,webmap_forward \\
        [--key HASH] [--initializer constrained] [--filter second_order_bearings=False] [--jobs 2]

``--key`` picks the cache's runs when it holds several evaluations (the 12 hex digits before
``.pkl``). Prints per scenario: position RMSE mean, its ratio to the causal optimum's mean over
the run, pose ANEES, outliers, runs won and lost, and the Wilcoxon signed-rank p (two-sided).
"""
from __future__ import annotations

import argparse
import ast
import multiprocessing as mp
import os
import pickle
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from scipy.stats import wilcoxon  # noqa: E402

from sim.evaluation.runner import metrics, run_filter  # noqa: E402
from sim.simulate import simulate  # noqa: E402


def cached(cache: Path, scenario: str, seed: int, key: str | None) -> Path:
    found = sorted(cache.glob(f"{scenario}-{seed}-{key or '*'}.pkl"))
    if len(found) != 1:
        raise SystemExit(f"{scenario} seed {seed}: {len(found)} cached runs in {cache}"
                         + ("" if key else " (give --key)"))
    return found[0]


def job(args):
    path, scenario, seed, initializer, init_params, filter_params = args
    with open(path, "rb") as f:
        _, _, filters, batch = pickle.load(f)
    run = simulate(scenario, seed)
    tr = run_filter(run, initializer, init_params, **filter_params)
    new, old = metrics(run, tr), filters[initializer]
    row = lambda m: (m.pos_rmse, float(np.mean(m.nees_pose)), m.outliers, m.landmarks_scored)  # noqa: E731
    return scenario, row(old), row(new), batch.causal["all"] if batch is not None and batch.causal else float("nan")


def key_values(items: list[str]) -> dict:
    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep:
            raise SystemExit(f"expected key=value, got {item!r}")
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, type=Path)
    ap.add_argument("--scenarios", required=True)
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--key")
    ap.add_argument("--initializer", default="constrained")
    ap.add_argument("--init", action="append", default=[], help="initializer key=value")
    ap.add_argument("--filter", action="append", default=[], help="filter key=value")
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args()
    init_params, filter_params = key_values(args.init), key_values(args.filter)
    jobs = [(cached(args.cache, sc, seed, args.key), sc, seed, args.initializer, init_params, filter_params)
            for sc in args.scenarios.split(",") for seed in range(args.seed0, args.seed0 + args.runs)]
    with mp.get_context("fork").Pool(args.jobs) as pool:
        results = list(pool.imap(job, jobs))
    print("| scenario (runs) | position RMSE (m): cached -> this tree | ratio to the causal optimum | pose ANEES "
          "| outliers (landmarks) | runs won / lost | p |")
    print("|---|---|---|---|---|---|---|")
    for sc in args.scenarios.split(","):
        rs = [r for r in results if r[0] == sc]
        old, new = np.array([r[1] for r in rs]), np.array([r[2] for r in rs])
        causal = np.mean([r[3] for r in rs])
        changed = old[:, 0] != new[:, 0]
        p = wilcoxon(new[:, 0], old[:, 0]).pvalue if changed.any() else float("nan")
        print(f"| {sc} ({len(rs)}) | {old[:, 0].mean():.3f} -> {new[:, 0].mean():.3f} | "
              f"{old[:, 0].mean() / causal:.3f} -> {new[:, 0].mean() / causal:.3f} | "
              f"{old[:, 1].mean():.2f} -> {new[:, 1].mean():.2f} | {int(old[:, 2].sum())} -> {int(new[:, 2].sum())} "
              f"({int(old[:, 3].sum())} -> {int(new[:, 3].sum())}) | {int((new[:, 0] < old[:, 0]).sum())} / "
              f"{int((new[:, 0] > old[:, 0]).sum())} of {int(changed.sum())} changed | {p:.3g} |")


if __name__ == "__main__":
    main()
