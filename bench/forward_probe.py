"""Why the constrained initializer maps almost nothing on a forward camera (filters only).

    python bench/forward_probe.py webmap_forward --runs 4 --seed0 7100 [--param unpaired=drop] [--detail]

Every candidate the default filter decides without a commit at a sighting (lost from view, too
old, buffer full) is recorded when it is decided: how long it was seen, how many sightings it
stored, the widest parallax among its stored pairs, whether any pair was admissible (parallax
>= alpha_min, > kappa sigma, ranges) and the best admissible pair's predicted relative sigma
against the forced bound (``rel_sigma_max_forced``). Printed: one line per candidate with
``--detail``, and the summary over the runs, with the filter's position RMSE per run.
"""
from __future__ import annotations

import argparse
import ast
import itertools
import math
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from service.estimator.initializers import delayed  # noqa: E402
from sim.evaluation.runner import metrics, run_filter, sightings_by_landmark  # noqa: E402
from sim.simulate import simulate  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--seed0", type=int, default=7100)
    p.add_argument("--param", action="append", default=[], help="name=value, an initializer parameter")
    p.add_argument("--detail", action="store_true")
    args = p.parse_args()
    params = {k: ast.literal_eval(v) if v[:1].isdigit() else v for k, _, v in (s.partition("=") for s in args.param)}
    decided = []
    real_decide = delayed.DelayedInitializer._decide_now

    def traced(self, port, cand, why):
        pairs = [q for q in self._pairs(port, list(itertools.combinations(cand.stored, 2))) if q is not None]
        admissible = [q for q in pairs if self.admissible(q)]
        decided.append(dict(
            id=cand.source_id, why=why, stored=len(cand.stored), seen=cand.seen, span=cand.last_t - cand.first_t,
            parallax=max((math.degrees(abs(q.ix.parallax)) for q in pairs), default=0.0),
            admissible=len(admissible),
            rel=min((math.sqrt(q.score) / q.range for q in admissible), default=math.nan),
            bound=self.params.rel_sigma_max_forced))
        return real_decide(self, port, cand, why)

    delayed.DelayedInitializer._decide_now = traced
    rmse, counters = [], {}
    for seed in range(args.seed0, args.seed0 + args.runs):
        run = simulate(args.scenario, seed)
        trace = run_filter(run, "constrained", params)
        rmse.append(metrics(run, trace, sightings_by_landmark(run)).pos_rmse)
        for k, v in trace.init_counters.items():
            counters[k] = counters.get(k, 0) + v
        bearings = sum(len(f.obs) for f in run.frames)
        print(f"seed {seed}: {bearings} bearings of {len(run.landmarks)} landmarks, position RMSE {rmse[-1]:.2f} m")
    if args.detail:
        print("id  why       stored seen span(s) parallax(deg) admissible best-rel-sigma")
        for d in decided:
            print(f"{d['id']:3d} {d['why']:9s} {d['stored']:6d} {d['seen']:4d} {d['span']:7.1f} {d['parallax']:13.1f} "
                  f"{d['admissible']:10d} {d['rel']:14.3f}")
    n = len(decided)
    if n:
        adm = [d for d in decided if d["admissible"]]
        print(f"{n} candidates decided without a commit at a sighting ({args.runs} runs):")
        print(f"  seen for {np.median([d['span'] for d in decided]):.1f} s (median), "
              f"{np.median([d['seen'] for d in decided]):.0f} sightings, {np.median([d['stored'] for d in decided]):.0f} stored")
        print(f"  widest stored parallax: median {np.median([d['parallax'] for d in decided]):.1f} deg, "
              f"90th percentile {np.percentile([d['parallax'] for d in decided], 90):.1f} deg")
        print(f"  no admissible pair: {n - len(adm)} ({100 * (n - len(adm)) / n:.0f}%)")
        if adm:
            print(f"  admissible, best pair's relative sigma: median {np.median([d['rel'] for d in adm]):.3f}, "
                  f"min {min(d['rel'] for d in adm):.3f}; within the forced bound {decided[0]['bound']:.2f}: "
                  f"{sum(d['rel'] <= d['bound'] for d in adm)}")
    print(f"position RMSE mean {np.mean(rmse):.2f} m, median {np.median(rmse):.2f} m")
    print("counters:", dict(sorted(counters.items())))


if __name__ == "__main__":
    main()
