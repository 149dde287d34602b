"""Why the ray commit is overconfident on a slowly sweeping camera (issue 10): each commit's
solved geometry against its covariance (filters only).

    python bench/sweep_probe.py webmap_slow_sweep --runs 8 --seed0 7200 [--variant V ...]

On top of ``bench/consist_probe.py``'s trace, for every landmark committed: its NEES relative to
the vehicle just after the commit (the landmark's error minus the vehicle's, against the
covariance of that difference: the commit's own geometry, free of the vehicle's drift), the
number of rays, and the rays' parallax on the solved geometry (the largest angle between two
rays at the committed point), the time they span and the relative range sigma.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from collections import defaultdict

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(__file__))

import numpy as np  # noqa: E402

import consist_probe as cp  # noqa: E402
from service.estimator.vehicle import POSE  # noqa: E402
from sim.evaluation.runner import OUTLIER_NEES  # noqa: E402
from sim.simulate import simulate  # noqa: E402


class Probe(cp.Traced):
    def _initialize(self, port, cand, pair, current, trigger):
        sights = list(cand.stored) + ([current] if current is not None else [])
        pos = np.array([port.x[list(self._pose_idx(port, s))][1:] for s in sights])
        times = [s.t for s in sights]
        lid = cand.source_id
        n_before = len(self.ctx.trace)
        if CLONES_AT_LATEST:
            # Diagnostic only: the commit linearizes the clones at their latest estimates.
            st = port._filt.state
            for s in cand.stored:
                st._first[s.clone] = st.mean(s.clone).copy()
        out = super()._initialize(port, cand, pair, current, trigger)
        if len(self.ctx.trace) == n_before:
            return out
        rec = self.ctx.trace[-1]
        key = ("lm", lid)
        if ORACLE_FIRST:
            # Diagnostic only: the landmark's first estimate (FEJ's linearization point from
            # now on) placed where the truth is relative to the vehicle's estimate.
            truth_now = self.ctx.run.truth_at(port.t)
            port._filt.state._first[key] = self.ctx.truth[lid] + (port.x[[POSE[1], POSE[2]]] - truth_now[3:5])
        li = list(port.indices(key))
        idx = li + [POSE[1], POSE[2]]
        C = port.sub_cov(idx)
        D = np.array([[1, 0, -1, 0], [0, 1, 0, -1]], float)
        Crel = D @ C @ D.T
        m = port.mean(key)
        truth_v = self.ctx.run.truth_at(port.t)
        e = (m - port.x[[POSE[1], POSE[2]]]) - (self.ctx.truth[lid] - truth_v[3:5])
        rec["nees_rel"] = cp.nees(e, Crel)
        ang = np.arctan2(m[1] - pos[:, 1], m[0] - pos[:, 0])
        ang = np.unwrap(ang)
        rec["span_deg"] = math.degrees(float(ang.max() - ang.min()))
        rec["n_rays"] = len(sights)
        rec["dt"] = times[-1] - times[0]
        rng = float(np.hypot(*(m - port.x[[POSE[1], POSE[2]]])))
        rec["rel_sigma"] = math.sqrt(np.trace(Crel)) / rng
        rec["pair_frac"] = abs(rec["parallax"]) / max(rec["span_deg"], 1e-9)
        return out


ORACLE_FIRST = False
CLONES_AT_LATEST = False


def run_variant(run, variant):
    """consist_probe's variants, and ``oracle_first``: the default with each new landmark's
    first estimate at the truth (shifted by the vehicle's error at the commit): how much of the
    overconfidence is FEJ linearizing at the committed point; ``clones_at_latest``: the commit's
    Jacobians at the clones' latest estimates instead of their first ones."""
    global ORACLE_FIRST, CLONES_AT_LATEST
    ORACLE_FIRST = variant == "oracle_first"
    CLONES_AT_LATEST = variant == "clones_at_latest"
    cp.Traced = Probe  # the consist_probe driver builds its initializer by this name
    return cp.run_variant(run, "default" if ORACLE_FIRST or CLONES_AT_LATEST else variant)


def describe(inits):
    groups = defaultdict(list)
    for r in inits:
        groups["trigger=" + r["trigger"]].append(r)
        s = r["span_deg"]
        groups["span " + ("<10" if s < 10 else "10-20" if s < 20 else "20-30" if s < 30 else "30-45" if s < 45 else ">=45")].append(r)
        n = r["n_rays"]
        groups["rays " + ("<=4" if n <= 4 else "5-10" if n <= 10 else ">10")].append(r)
        f = r["pair_frac"]
        groups["pair/span " + ("<0.5" if f < 0.5 else "0.5-0.8" if f < 0.8 else ">=0.8")].append(r)
        rs = r["rel_sigma"]
        groups["relsig " + ("<3%" if rs < 0.03 else "3-5%" if rs < 0.05 else ">=5%")].append(r)
    print(f"    {'group':16s} {'n':>4s} {'out':>4s}  NEES rel: pair  commit(mean,median)  final(mean,median)  span  rays")
    for k in sorted(groups):
        rs = groups[k]
        f = np.array([r["nees_final"] for r in rs])
        c = np.array([r["nees_rel"] for r in rs])
        print(f"    {k:16s} {len(rs):4d} {int(np.sum(f > OUTLIER_NEES)):4d}  {np.mean([r['nees_pair_rel'] for r in rs]):9.2f}  "
              f"{np.mean(c):6.2f} {np.median(c):5.2f}  {np.nanmean(f):8.2f} {np.nanmedian(f):5.2f}  "
              f"{np.mean([r['span_deg'] for r in rs]):5.1f} {np.mean([r['n_rays'] for r in rs]):5.1f}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--seed0", type=int, default=7200)
    p.add_argument("--variant", action="append", default=[])
    p.add_argument("--list", action="store_true", help="every commit, one line")
    args = p.parse_args()
    variants = args.variant or ["default"]
    for v in variants:
        allrec, anees = [], []
        for seed in range(args.seed0, args.seed0 + args.runs):
            res = run_variant(simulate(args.scenario, seed), v)
            for r in res["inits"]:
                r["seed"] = seed
            allrec += res["inits"]
            anees.append(float(np.mean(res["nees_pose"])))
            print(f"  {v} seed {seed}: pose ANEES {anees[-1]:.2f} pos RMSE {res['pos_rmse']:.2f} "
                  f"landmarks {len(res['inits'])} outliers {sum(r['nees_final'] > OUTLIER_NEES for r in res['inits'])} "
                  f"commit NEES rel mean {np.mean([r['nees_rel'] for r in res['inits']]):.2f}", flush=True)
        out = sum(r["nees_final"] > OUTLIER_NEES for r in allrec)
        print(f"{args.scenario} {v}: pose ANEES {np.mean(anees):.2f}, outliers {out}/{len(allrec)}, "
              f"commit NEES relative to the vehicle mean {np.mean([r['nees_rel'] for r in allrec]):.2f} (2 expected)")
        describe(allrec)
        if args.list:
            for r in allrec:
                print("    ", {k: (round(x, 3) if isinstance(x, float) else x) for k, x in r.items()
                            if k in ("seed", "lid", "t", "trigger", "parallax", "span_deg", "n_rays", "dt", "rel_sigma",
                                     "nees_pair_rel", "nees_rel", "nees_final", "range_err_gn", "range_err_pair")})


if __name__ == "__main__":
    main()
