"""Where the default filter's overconfidence comes from: every initialization, traced (filters only).

    python bench/consist_probe.py corridor --runs 8 --seed0 7000 [--variant NAME ...]

For each run and variant, each landmark the constrained initializer commits is recorded with the
geometry of its pair (parallax, range, predicted relative sigma against the bound, trigger,
sightings stored) and three landmark NEES against the truth: of the pair's Gaussian alone, after
the stored bearings are fused, and at the end of the run. The pose NEES is averaged over the run.

Variants (diagnostic, not all are estimators one would ship):
  default    the filter as it is (FEJ)
  standard   every Jacobian at the latest estimate
  post       FEJ, but a new landmark's first estimate (its linearization point from then on) is
             its mean after the stored bearings are fused, not the pair's point
  ut         the pair's Gaussian by an unscented transform of the intersection (poses and
             bearings), statistically linearized, instead of its Jacobian
  <k=v,...>  initializer parameters, e.g. rel_sigma_max=0.03
"""
from __future__ import annotations

import argparse
import ast
import math
import os
from collections import defaultdict

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from service.estimator.filter import EkfSlam  # noqa: E402
from service.estimator.initializers.constrained import ConstrainedInitializer  # noqa: E402
from service.estimator.initializers.delayed import DelayedParams  # noqa: E402
from service.estimator.sequencer import Sequencer  # noqa: E402
from service.samples import BearingFrame  # noqa: E402
from sim.evaluation.montecarlo import anees_band  # noqa: E402
from sim.evaluation.runner import OUTLIER_NEES, filter_config_for, models_for, vehicle_errors, _nees, POSE  # noqa: E402
from sim.simulate import simulate  # noqa: E402


def nees(e, C) -> float:
    return float(e @ np.linalg.solve(C, e))


class Shared(dict):
    """Context the filter's rollback copies of the initializer share instead of copying."""

    __getattr__ = dict.__getitem__

    def __deepcopy__(self, memo):
        return self


class Traced(ConstrainedInitializer):
    """The default initializer, recording what each commit was made of."""

    def __init__(self, run, mode="default", params=None, **kw):
        super().__init__(params, **kw)
        self.ctx = Shared(run=run, truth=run.landmarks, trace=[])
        self.mode = mode

    def _initialize(self, port, cand, pair, current, trigger):
        lid = cand.source_id
        rec = dict(lid=lid, t=port.t, trigger=trigger, parallax=math.degrees(abs(pair.ix.parallax)),
                   range=pair.range, rel=math.sqrt(pair.score) / pair.range, stored=len(cand.stored),
                   seen=cand.seen, nees_pair=nees(pair.ix.point - self.ctx.truth[lid], pair.cov),
                   err_pair=float(np.hypot(*(pair.ix.point - self.ctx.truth[lid]))))
        tb = self.ctx.run.truth_at(pair.b.t if pair.b.clone is not None else port.t)
        e_rel = (pair.ix.point - port.x[pair.idx[4:6]]) - (self.ctx.truth[lid] - tb[3:5])
        rec["nees_pair_rel"] = nees(e_rel, pair.cov_relative)
        pb_true = tb[3:5]
        r_true = float(np.hypot(*(self.ctx.truth[lid] - pb_true)))
        rec["range_err_pair"] = (float(np.hypot(*(pair.ix.point - port.x[pair.idx[4:6]]))) - r_true) / r_true
        other = self._pair(port, cand.stored[0], current if current is not None else cand.stored[-1])
        rec["range_err_span"] = math.nan if other is None else (
            (float(np.hypot(*(other.ix.point - port.x[other.idx[4:6]]))) - r_true) / r_true)
        gn = multiray(port, cand, current)
        rec["range_err_gn"] = (float(np.hypot(*(gn - port.x[pair.idx[4:6]]))) - r_true) / r_true
        rec["err_gn"] = float(np.hypot(*(gn - self.ctx.truth[lid])))
        filt = port._filt
        rec["nees_pose_at"] = float(_nees(vehicle_errors(self.ctx.run, np.array([port.t]), filt.state.x[None, :5].copy()),
                                          filt.state.P_vehicle[None].copy(), POSE)[0])
        if self.mode == "ut":
            pair = unscented(port, pair)
        out = super()._initialize(port, cand, pair, current, trigger)
        if self.mode == "post" and filt.state.has(("lm", lid)):
            filt.state._first[("lm", lid)] = filt.state.mean(("lm", lid)).copy()
        if port._filt.state.has(("lm", lid)):
            m, C = port.mean(("lm", lid)), port.cov(("lm", lid))
            rec.update(nees_post=nees(m - self.ctx.truth[lid], C), err_post=float(np.hypot(*(m - self.ctx.truth[lid]))))
            self.ctx.trace.append(rec)
        return out


def multiray(port, cand, current):
    """Gauss-Newton point of every stored sighting (and the current one), poses at their
    estimates: the maximum-likelihood point of the rays."""
    from service.estimator import bearing
    sights = list(cand.stored) + ([current] if current is not None else [])
    poses = [np.array(port.x[list(cand_pose(port, s))]) for s in sights]
    # start from the pair of widest parallax
    best = None
    from service.estimator.triangulation import intersect
    for i in range(len(sights)):
        for j in range(i + 1, len(sights)):
            ix = intersect(poses[i][1:3], poses[i][0] + sights[i].pan + sights[i].z,
                           poses[j][1:3], poses[j][0] + sights[j].pan + sights[j].z)
            if ix is not None and ix.in_front and (best is None or abs(ix.parallax) > abs(best.parallax)):
                best = ix
    L = best.point.copy()
    for _ in range(10):
        A, b = np.zeros((2, 2)), np.zeros(2)
        for s, ps in zip(sights, poses):
            z, _, Z_l = bearing.predict(ps, L, s.pan)
            from service.estimator.angles import wrap
            r = wrap(s.z - z)
            A += np.outer(Z_l, Z_l) / s.sigma**2
            b += Z_l * r / s.sigma**2
        d = np.linalg.solve(A, b)
        L = L + d
        if np.hypot(*d) < 1e-6:
            break
    return L


def cand_pose(port, s):
    from service.estimator.vehicle import POSE as VP
    if s.clone is None:
        return VP
    o = port.offset(s.clone)
    return (o, o + 1, o + 2)


def unscented(port, pair):
    """The pair with its Gaussian from sigma points of (six pose states, two bearing noises)."""
    import dataclasses
    from service.estimator.triangulation import intersect

    P6 = port.sub_cov(pair.idx)
    x6 = np.array(port.x[pair.idx])
    sa, sb = pair.a.sigma, pair.b.sigma
    C = np.zeros((8, 8))
    C[:6, :6], C[6, 6], C[7, 7] = P6, sa**2, sb**2
    n = 8
    S = np.linalg.cholesky(n * C)
    pts = [np.zeros(n)] + [S[:, i] for i in range(n)] + [-S[:, i] for i in range(n)]
    w0 = 0.0
    w = np.array([w0] + [(1 - w0) / (2 * n)] * (2 * n))
    Ls = []
    for d in pts:
        x = x6 + d[:6]
        ix = intersect(x[1:3], x[0] + pair.a.pan + pair.a.z + d[6], x[4:6], x[3] + pair.b.pan + pair.b.z + d[7])
        if ix is None:
            return pair
        Ls.append(ix.point)
    Ls = np.array(Ls)
    Lm = w @ Ls
    D = np.array(pts)
    PLL = (w[:, None] * (Ls - Lm)).T @ (Ls - Lm)
    PLx = (w[:, None] * (Ls - Lm)).T @ D[:, :6]
    G = PLx @ np.linalg.inv(P6)
    noise = PLL - G @ P6 @ G.T
    noise = 0.5 * (noise + noise.T)
    cov = G @ P6 @ G.T + noise
    return dataclasses.replace(pair, G_x=G, noise=noise, cov=cov)


def run_variant(run, variant: str):
    params, cfg, mode = {}, {}, "default"
    if variant == "standard":
        cfg["jacobians"] = "standard"
    elif variant in ("post", "ut"):
        mode = variant
    elif variant != "default":
        params = {k: ast.literal_eval(v) for k, _, v in (s.partition("=") for s in variant.split(","))}
    init = Traced(run, mode, DelayedParams(**params))
    filt = EkfSlam(filter_config_for(run, **cfg), init, t0=0.0, **models_for(run))
    seq = Sequencer(filt)
    ts, xs, Ps = [], [], []
    for e in run.events():
        for res in seq.add(e):
            if isinstance(res.sample, BearingFrame):
                ts.append(res.t)
                xs.append(filt.state.x[:5].copy())
                Ps.append(filt.state.P_vehicle.copy())
    t, x, P = np.array(ts), np.array(xs), np.array(Ps)
    err = vehicle_errors(run, t, x)
    final = {lid: nees(m - run.landmarks[lid], C) for lid, (m, C) in filt.landmark_estimates().items()}
    for r in init.ctx.trace:
        r["nees_final"] = final.get(r["lid"], math.nan)
    return dict(t=t, nees_pose=_nees(err, P, POSE), pos_rmse=float(np.sqrt(np.mean(err[:, 3] ** 2 + err[:, 4] ** 2))),
                inits=init.ctx.trace)


def summary(name, results, runs):
    inits = [r for res in results for r in res["inits"]]
    n = min(len(r["nees_pose"]) for r in results)
    anees = float(np.mean([r["nees_pose"][:n] for r in results]))
    out = [r for r in inits if r["nees_final"] > OUTLIER_NEES]
    arr = lambda k, rs=inits: np.array([r[k] for r in rs])  # noqa: E731
    print(f"  {name:24s} pos RMSE {np.mean([r['pos_rmse'] for r in results]):6.2f} m  pose ANEES {anees:5.2f}  "
          f"landmarks {len(inits) / runs:5.1f}/run  outliers {len(out)}/{len(inits)}  "
          f"mean landmark NEES: pair {np.mean(arr('nees_pair')):5.2f} (relative {np.mean(arr('nees_pair_rel')):5.2f}, pose at commit {np.mean(arr('nees_pose_at')):5.2f}) post {np.mean(arr('nees_post')):5.2f} "
          f"final {np.nanmean(arr('nees_final')):5.2f} (median {np.nanmedian(arr('nees_final')):4.2f})")
    print(f"    range error / range, mean (median): pair {np.mean(arr('range_err_pair')):+.3f} ({np.median(arr('range_err_pair')):+.3f}), "
          f"the first and last sightings' pair {np.nanmean(arr('range_err_span')):+.3f} ({np.nanmedian(arr('range_err_span')):+.3f}), "
          f"Gauss-Newton on all stored rays {np.mean(arr('range_err_gn')):+.3f} ({np.median(arr('range_err_gn')):+.3f}); "
          f"point error (m) pair {np.mean(arr('err_pair')):.2f}, after fusion {np.mean(arr('err_post')):.2f}, GN {np.mean(arr('err_gn')):.2f}")
    edges = np.arange(0.0, results[0]["t"][n - 1] + 20.0, 20.0)
    t = results[0]["t"][:n]
    prof = np.mean([r["nees_pose"][:n] for r in results], axis=0)
    cells = [f"{prof[(t >= a) & (t < b)].mean():.1f}" for a, b in zip(edges[:-1], edges[1:]) if np.any((t >= a) & (t < b))]
    counts = [sum(1 for r in inits if a <= r["t"] < b) for a, b in zip(edges[:-1], edges[1:])]
    print(f"    pose NEES per 20 s: {' '.join(cells)}")
    print(f"    commits per 20 s:   {' '.join(str(c) for c in counts)}")
    return inits


def describe(inits):
    """NEES by the pair's geometry: which commits become outliers."""
    groups = defaultdict(list)
    for r in inits:
        groups["trigger=" + r["trigger"]].append(r)
        groups["parallax " + ("<20" if r["parallax"] < 20 else "20-30" if r["parallax"] < 30 else ">=30")].append(r)
        groups["rel/range " + ("<4%" if r["rel"] < 0.04 else "4-5%" if r["rel"] < 0.05 else "5-6.5%" if r["rel"] < 0.065 else ">=6.5%")].append(r)
        groups["range " + ("<15" if r["range"] < 15 else "15-30" if r["range"] < 30 else ">=30")].append(r)
        groups["stored " + ("<=4" if r["stored"] <= 4 else "5-10" if r["stored"] <= 10 else ">10")].append(r)
    print(f"    {'group':20s} {'n':>4s} {'out':>4s}  NEES pair (rel)  post  final(mean, median)  err pair/post (m)")
    for k in sorted(groups):
        rs = groups[k]
        f = np.array([r["nees_final"] for r in rs])
        print(f"    {k:20s} {len(rs):4d} {int(np.sum(f > OUTLIER_NEES)):4d}  {np.mean([r['nees_pair'] for r in rs]):9.2f} ({np.mean([r['nees_pair_rel'] for r in rs]):4.2f}) "
              f"{np.mean([r['nees_post'] for r in rs]):5.2f}  {np.nanmean(f):6.2f} {np.nanmedian(f):5.2f}            "
              f"{np.mean([r['err_pair'] for r in rs]):5.2f} / {np.mean([r['err_post'] for r in rs]):5.2f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--seed0", type=int, default=7000)
    p.add_argument("--variant", action="append", default=[])
    p.add_argument("--detail", action="store_true", help="NEES by pair geometry, per variant")
    p.add_argument("--outliers", action="store_true", help="list every outlier's commit")
    p.add_argument("--json", help="write per-run figures here (bench/consist_compare.py --probe reads them)")
    args = p.parse_args()
    variants = args.variant or ["default"]
    res = {v: [] for v in variants}
    for seed in range(args.seed0, args.seed0 + args.runs):
        run = simulate(args.scenario, seed)
        for v in variants:
            res[v].append(run_variant(run, v))
    if args.json:
        import json
        per_run = {v: [dict(seed=args.seed0 + i, pos_rmse=r["pos_rmse"], anees=float(np.mean(r["nees_pose"])),
                            outliers=sum(x["nees_final"] > OUTLIER_NEES for x in r["inits"]), landmarks=len(r["inits"]))
                       for i, r in enumerate(rs)] for v, rs in res.items()}
        with open(args.json, "w") as f:
            json.dump({"scenario": args.scenario, "runs": per_run}, f)
    lo, hi = anees_band(args.runs, 3)
    print(f"{args.scenario}, {args.runs} runs from seed {args.seed0}; pose ANEES band [{lo:.2f}, {hi:.2f}]; "
          f"landmark NEES expected 2 (outlier above {OUTLIER_NEES:.2f})")
    for v in variants:
        inits = summary(v, res[v], args.runs)
        if args.detail:
            describe(inits)
        if args.outliers:
            for r in inits:
                if r["nees_final"] > OUTLIER_NEES:
                    print("     outlier", {k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()})


if __name__ == "__main__":
    main()
