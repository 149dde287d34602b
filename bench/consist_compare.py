"""Two `bslam eval --cache` folders of the same scenarios and seeds, compared run by run.

    python bench/consist_compare.py BEFORE_CACHE AFTER_CACHE [--initializer constrained]
    python bench/consist_compare.py --probe BEFORE.json AFTER.json [...]   (bench/consist_probe.py --json)

Per scenario: pose ANEES (mean over runs of the time average) with its 95% band, outliers over
scored landmarks against the nominal 0.27%, position RMSE (mean) and its ratio to the causal
optimum (mean over mean, at the prefix ends), and the paired position RMSE (runs won by "after",
Wilcoxon p). Used for docs/estimator.md#consistency-of-the-default-filter.
"""
from __future__ import annotations

import argparse
import pickle
from collections import defaultdict
from pathlib import Path

import numpy as np

from sim.evaluation.montecarlo import anees_band, paired
from sim.evaluation.runner import NOMINAL_OUTLIER_RATE


def load(folder: str, initializer: str) -> dict:
    out: dict = defaultdict(dict)
    for p in Path(folder).glob("*.pkl"):
        with p.open("rb") as f:
            scenario, seed, metrics, batch = pickle.load(f)
        out[scenario][seed] = (metrics[initializer], batch)
    return out


def figures(runs: list) -> dict:
    m = [r for r, _ in runs]
    n = min(len(r.nees_pose) for r in m)
    causal = [b.causal["all"] for _, b in runs if b is not None and b.causal.get("all") is not None]
    filt_at = [r.causal["all"] for r in m if r.causal.get("all") is not None]
    return dict(anees=float(np.mean([r.nees_pose[:n] for r in m])),
                outliers=sum(r.outliers for r in m), scored=sum(r.landmarks_scored for r in m),
                rmse=float(np.mean([r.pos_rmse for r in m])),
                ratio=float(np.mean(filt_at) / np.mean(causal)) if causal and filt_at else float("nan"),
                landmarks=float(np.mean([r.landmarks_initialized for r in m])))


def probes(files: list[str]) -> None:
    """Filter-only runs of bench/consist_probe.py, given as before/after pairs of JSON files."""
    import json

    print("| scenario (runs) | pose ANEES before / after [95% band] | outliers before / after "
          "| position RMSE (m) before / after | runs won by after, Wilcoxon p | landmarks per run before / after |")
    print("|---|---|---|---|---|---|")
    for fb, fa in zip(files[::2], files[1::2]):
        b, a = json.load(open(fb)), json.load(open(fa))
        rb, ra = b["runs"]["default"], a["runs"]["default"]
        assert [r["seed"] for r in rb] == [r["seed"] for r in ra], "not the same seeds"
        lo, hi = anees_band(len(rb), 3)
        c = paired([r["pos_rmse"] for r in ra], [r["pos_rmse"] for r in rb])
        mean = lambda rs, k: float(np.mean([r[k] for r in rs]))  # noqa: E731
        total = lambda rs, k: sum(r[k] for r in rs)  # noqa: E731
        print(f"| {b['scenario']} ({len(rb)}, seeds {rb[0]['seed']}-{rb[-1]['seed']}) | {mean(rb, 'anees'):.2f} / "
              f"{mean(ra, 'anees'):.2f} [{lo:.2f}, {hi:.2f}] | "
              f"{total(rb, 'outliers')}/{total(rb, 'landmarks')} ({total(rb, 'outliers') / total(rb, 'landmarks') / NOMINAL_OUTLIER_RATE:.1f}x) / "
              f"{total(ra, 'outliers')}/{total(ra, 'landmarks')} ({total(ra, 'outliers') / total(ra, 'landmarks') / NOMINAL_OUTLIER_RATE:.1f}x) | "
              f"{mean(rb, 'pos_rmse'):.2f} / {mean(ra, 'pos_rmse'):.2f} | {c['wins_a']}/{c['n']}, p = {c['p_two_sided']:.3f} | "
              f"{mean(rb, 'landmarks'):.1f} / {mean(ra, 'landmarks'):.1f} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("before", nargs="?")
    p.add_argument("after", nargs="?")
    p.add_argument("--initializer", default="constrained")
    p.add_argument("--probe", nargs="+", help="before/after pairs of bench/consist_probe.py --json files")
    args = p.parse_args()
    if args.probe:
        probes(args.probe)
        return
    before, after = load(args.before, args.initializer), load(args.after, args.initializer)
    print("| scenario (runs) | pose ANEES before / after [95% band] | outliers / nominal before / after "
          "| position RMSE (m) before / after | ratio to the causal optimum before / after "
          "| runs won by after, Wilcoxon p | landmarks per run before / after |")
    print("|---|---|---|---|---|---|---|")
    for scenario in before:
        seeds = sorted(set(before[scenario]) & set(after.get(scenario, {})))
        if not seeds:
            continue
        b = figures([before[scenario][s] for s in seeds])
        a = figures([after[scenario][s] for s in seeds])
        lo, hi = anees_band(len(seeds), 3)
        c = paired([after[scenario][s][0].pos_rmse for s in seeds], [before[scenario][s][0].pos_rmse for s in seeds])

        def rate(f):
            return f"{f['outliers'] / f['scored'] / NOMINAL_OUTLIER_RATE:.1f}x ({f['outliers']}/{f['scored']})"
        print(f"| {scenario} ({len(seeds)}, seeds {seeds[0]}-{seeds[-1]}) | {b['anees']:.2f} / {a['anees']:.2f} "
              f"[{lo:.2f}, {hi:.2f}] | {rate(b)} / {rate(a)} | {b['rmse']:.2f} / {a['rmse']:.2f} "
              f"| {b['ratio']:.3f} / {a['ratio']:.3f} | {c['wins_a']}/{c['n']}, p = {c['p_two_sided']:.2f} "
              f"| {b['landmarks']:.1f} / {a['landmarks']:.1f} |")


if __name__ == "__main__":
    main()
