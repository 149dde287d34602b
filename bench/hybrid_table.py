"""The tables of docs/evaluation.md#inverse-depth-features-in-the-constrained-initializer, from the
cache of a ``bslam eval --cache DIR`` of the hybrid's ablation (the command is in that section):
per scenario and variant, then the paired tests against inverse depth and constrained.

    .venv/bin/python bench/hybrid_table.py out/hybrid-cache
"""
from __future__ import annotations

import argparse
import glob
import pickle
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim.evaluation.montecarlo import aggregate, paired  # noqa: E402

HYBRID = "constrained+early=inverse-depth+unpaired=inverse-depth"
EARLY = "constrained+early=inverse-depth"
UNPAIRED = "constrained+unpaired=inverse-depth"
LABEL = {"constrained": "constrained", HYBRID: "hybrid (early + unpaired)", EARLY: "early only",
         UNPAIRED: "unpaired only", "inverse-depth": "inverse depth"}
#: (a, b, figures): the paired comparisons printed, a against b.
PAIRS = ((HYBRID, "inverse-depth", ("pos_rmse", "landmark_rmse")), (HYBRID, "constrained", ("pos_rmse", "landmark_rmse")),
         ("constrained", "inverse-depth", ("pos_rmse", "landmark_rmse")), (EARLY, "inverse-depth", ("pos_rmse",)),
         (UNPAIRED, "inverse-depth", ("pos_rmse",)))


def _ci(d, key="mean") -> str:
    return f"{d[key]:.2f} [{d['ci'][0]:.2f}, {d['ci'][1]:.2f}]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache", help="the --cache folder of the bslam eval run")
    args = ap.parse_args()
    results = []
    for path in sorted(glob.glob(f"{args.cache}/*.pkl")):
        with open(path, "rb") as f:
            results.append(pickle.load(f))
    if not results:
        raise SystemExit(f"no runs in {args.cache}")
    report = aggregate(results)
    for scenario, r in report.items():
        causal = r["batch"]["causal"]["pos_rmse"]["all"]
        print(f"\n#### {scenario}: {r['filters']['constrained']['runs']} runs (seeds {r['seeds'][0]}-{r['seeds'][-1]}), "
              f"causal optimum {_ci(causal)} m\n")
        print("| variant | position RMSE (m), mean [95% CI] (median) | to the causal optimum | pose ANEES (band) | "
              "outliers (x nominal) | mapped / scored per run | error at commit, median (m): landmark / pair |")
        print("|---|---|---|---|---|---|---|")
        for variant, label in LABEL.items():
            x = r["filters"].get(variant)
            if x is None:
                continue
            a, o = x["anees_pose"], x["outlier_fraction"]
            print(f"| {label} | {_ci(x['pos_rmse'])} ({x['pos_rmse']['median']:.2f}) | {_ci(x['ratio_causal_all'], 'value')} | "
                  f"{a['mean']:.2f} ({a['band'][0]:.2f}-{a['band'][1]:.2f}) | {o['value']:.1%} ({o['to_nominal']:.1f}x) | "
                  f"{x['landmarks_initialized']['mean']:.1f} / {x['landmarks_scored']['mean']:.1f} | "
                  f"{x['init_err']['median']:.2f} / {x['init_err_pair']['median']:.2f} |")
        runs: dict[str, list] = {}
        for sc, _seed, metrics, _batch in results:
            if sc == scenario:
                for variant, m in metrics.items():
                    runs.setdefault(variant, []).append(m)
        print()
        for a, b, figures in PAIRS:
            if a not in runs or b not in runs:
                continue
            for fig in figures:
                c = paired([getattr(m, fig) for m in runs[a]], [getattr(m, fig) for m in runs[b]])
                print(f"- {LABEL[a]} vs {LABEL[b]}, {fig.replace('_', ' ')}: {LABEL[a]} better in {c['wins_a']} of "
                      f"{c['n']}, median difference {c['median_diff']:+.2f} m [{c['median_diff_ci'][0]:+.2f}, "
                      f"{c['median_diff_ci'][1]:+.2f}], Wilcoxon p two-sided {c['p_two_sided']:.2g}")
        for variant in (HYBRID, EARLY, UNPAIRED):
            if variant in runs:
                total: dict[str, int] = {}
                for m in runs[variant]:
                    for k, n in m.init_counters.items():
                        total[k] = total.get(k, 0) + n
                print(f"- {LABEL[variant]}, initializer counters over the runs: {dict(sorted(total.items()))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
