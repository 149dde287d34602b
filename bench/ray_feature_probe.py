"""Why ray features are overconfident on the forward camera (issue 10): every ray feature traced,
and diagnostic variants that switch one part of its life off (filters only).

    python bench/ray_feature_probe.py webmap_forward --runs 8 --seed0 7600 [--variant V ...] [--events]

For each run and variant: the position RMSE, the pose ANEES, the landmark outliers; with
``--events`` the pose NEES around each part of a feature's life (its creation from the rays,
each frame's fusion of its later bearings, its conversion to a point), summed over the runs,
and each feature's geometry at creation (rays, relative depth sigma, range, the parallax its
rays span, from the true poses to the true point) with its NEES relative to the vehicle.

Variants (``+``-joined; any other ``key=value`` is an initializer parameter):
  ray          unpaired = ray-feature as shipped (the base of every other variant)
  marg         unpaired = marginalize (the default)
  nolater      the features' later bearings are not fused (a feature's life is its creation)
  noconvert    features never convert (linearity_threshold=1e-12)
  std          the features' later bearings linearized at their latest estimate
               (ray_feature_rows=latest)
  so           their variance grown by the bearing's second-order term (with std:
               ray_feature_rows=latest-second-order, else first-second-order)
  fo           mapped landmarks' bearings with their first-order variance only
               (filter.second_order_bearings = false; the default before session 8)
  cnvso        a feature converts only when its bearing's second-order term is under a tenth
               of a bearing's variance (beside the linearity index)
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from collections import defaultdict

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from service.estimator import inverse_depth as idp  # noqa: E402
from service.estimator.filter import EkfSlam  # noqa: E402
from service.estimator.initializers import inverse_depth as idf  # noqa: E402
from service.estimator.initializers.constrained import ConstrainedInitializer  # noqa: E402
from service.estimator.initializers.delayed import DelayedParams  # noqa: E402
from service.estimator.vehicle import POSE  # noqa: E402
from sim.evaluation.montecarlo import anees_band  # noqa: E402
from sim.evaluation.runner import (_nees, filter_config_for, metrics, models_for, trace_filter,  # noqa: E402
                                   vehicle_errors)
from sim.simulate import simulate  # noqa: E402

FLAGS = ("ray", "marg", "nolater", "noconvert", "std", "so", "fo", "cnvso")


class Shared(dict):
    """What the rollback copies of the initializer share instead of copying."""

    __getattr__ = dict.__getitem__

    def __deepcopy__(self, memo):
        return self


def pose_nees(run, filt) -> float:
    e = vehicle_errors(run, np.array([filt.t]), filt.state.x[None, :5].copy())
    return float(_nees(e, filt.state.P_vehicle[None].copy(), POSE)[0])


class Probe(ConstrainedInitializer):
    def __init__(self, run, flags, params, feature_params):
        super().__init__(params, feature_params=feature_params)
        self.ctx = Shared(run=run, flags=flags, events=[], features={})

    def _ray_feature(self, port, cand):
        filt, run = port._filt, self.ctx.run
        before = pose_nees(run, filt)
        sights = list(cand.stored)
        out = super()._ray_feature(port, cand)
        lid = cand.source_id
        key = idf.feature_key(lid)
        if not filt.state.has(key):
            return out
        f, C = port.mean(key), port.cov(key)
        p, P_f = idp.to_point(f)
        truth = run.landmarks[lid]
        tv = run.truth_at(port.t)
        v = port.x[[POSE[1], POSE[2]]]
        idx = list(port.indices(key)) + [POSE[1], POSE[2]]
        D = np.hstack([P_f, -np.eye(2)])
        Crel = D @ port.sub_cov(idx) @ D.T
        e_rel = (p - v) - (truth - tv[3:5])
        t0 = run.truth_at(sights[0].t)
        true_range = float(np.hypot(*(truth - t0[3:5])))
        rays = []
        for s in sights:
            ts = run.truth_at(s.t)
            rays.append(math.atan2(truth[1] - ts[4], truth[0] - ts[3]))
        span = max(rays) - min(rays)
        rec = dict(lid=lid, t=port.t, n=len(sights), rel=math.sqrt(C[3, 3]) / f[3], range=1.0 / f[3],
                   true_range=true_range, span=math.degrees(span), nees_rel=float(e_rel @ np.linalg.solve(Crel, e_rel)),
                   ahead=float(np.hypot(*(truth - tv[3:5]))), before=before, after=pose_nees(run, filt))
        self.ctx.features[lid] = rec
        self.ctx.events.append(("create", rec["before"], rec["after"]))
        return out

    def _fuse_features(self, port, pan, sigma, unmapped):
        flags = self.ctx.flags
        mine = [(lid, z) for lid, z in unmapped if lid in self.features]
        if not mine:
            return []
        if "nolater" in flags:
            return []
        filt = port._filt
        before = pose_nees(self.ctx.run, filt)
        out = super()._fuse_features(port, pan, sigma, unmapped)
        after = pose_nees(self.ctx.run, filt)
        # A feature re-seen after a long absence (the loop) or in the same pass.
        gap = min(port.t - self.ctx.features.get(lid, {}).get("t", port.t) for lid, _ in mine)
        kind = "later_loop" if gap > 20.0 else "later_pass"
        self.ctx.events.append((kind, before, after, sum(s.fused for s in out), len(out)))
        return out

    def _convert_linear(self, port, ids):
        filt = port._filt
        before = pose_nees(self.ctx.run, filt)
        n = len(filt.landmarks)
        if "cnvso" in self.ctx.flags:
            # Only features whose bearing from here is nearly linear too (second-order term
            # under a tenth of a bearing's variance).
            keep = []
            for lid in ids:
                if lid in self.features:
                    key = idf.feature_key(lid)
                    o = port.offset(key)
                    v = idp.second_order_variance(port.mean(key), port.x[[POSE[1], POSE[2]]],
                                                  port.sub_cov(np.array([o, o + 1, o + 2, o + 3, POSE[1], POSE[2]])))
                    if v < 0.1 * filt.config.sigma_bearing**2:
                        keep.append(lid)
            ids = keep
        super()._convert_linear(port, ids)
        if len(filt.landmarks) > n:
            self.ctx.events.append(("convert", before, pose_nees(self.ctx.run, filt)))


def make_filter(run, variant):
    flags, params = set(), {}
    for item in variant.split("+"):
        if item in FLAGS:
            flags.add(item)
        elif "=" in item:
            k, _, v = item.partition("=")
            try:
                params[k] = float(v)
            except ValueError:
                params[k] = v.strip("'\"")
        else:
            raise SystemExit(f"unknown variant part {item!r}")
    params.setdefault("unpaired", "marginalize" if "marg" in flags else "ray-feature")
    if flags & {"std", "so"}:
        params["ray_feature_rows"] = ("latest" if "std" in flags else "first") + ("-second-order" if "so" in flags else "")
    feature = {k: params.pop(k) for k in ("rho0", "sigma_rho", "linearity_threshold") if k in params}
    if "noconvert" in flags:
        feature["linearity_threshold"] = 1e-12
    dp = DelayedParams(**params)
    fp = idf.InverseDepthParams(**feature) if dp.uses_features else None
    init = Probe(run, flags, dp, fp)
    cfg = filter_config_for(run, **({"second_order_bearings": False} if "fo" in flags else {}))
    return EkfSlam(cfg, init, t0=0.0, **models_for(run)), init


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--seed0", type=int, default=7600)
    ap.add_argument("--variant", action="append", default=[])
    ap.add_argument("--events", action="store_true")
    args = ap.parse_args()
    variants = args.variant or ["marg", "ray"]
    rows = defaultdict(list)
    events = defaultdict(list)
    feats = defaultdict(list)
    for seed in range(args.seed0, args.seed0 + args.runs):
        run = simulate(args.scenario, seed)
        line = []
        for v in variants:
            filt, init = make_filter(run, v)
            tr = trace_filter(run, filt, v)
            m = metrics(run, tr)
            rows[v].append((m.pos_rmse, float(np.mean(m.nees_pose)), m.outliers, m.landmarks_scored,
                            init.counters.get("ray_features", 0)))
            events[v] += init.ctx.events
            feats[v] += [dict(r, seed=seed) for r in init.ctx.features.values()]
            line.append(f"{v} {m.pos_rmse:.2f} m ANEES {np.mean(m.nees_pose):.2f} out {m.outliers}/{m.landmarks_scored}")
        print(f"  seed {seed}: " + "  ".join(line), file=sys.stderr, flush=True)
    lo, hi = anees_band(args.runs, 3)
    print(f"| variant ({args.runs} runs from {args.seed0}) | position RMSE (m), mean (median) | pose ANEES [{lo:.2f}, {hi:.2f}] "
          "| outliers (landmarks) | ray features per run |")
    print("|---|---|---|---|---|")
    for v in variants:
        a = np.array(rows[v], float)
        print(f"| {v} | {a[:, 0].mean():.2f} ({np.median(a[:, 0]):.2f}) | {a[:, 1].mean():.2f} | "
              f"{int(a[:, 2].sum())} ({int(a[:, 3].sum())}) | {a[:, 4].mean():.1f} |")
    if not args.events:
        return
    for v in variants:
        print(f"\n{v}: pose NEES around each event (sum of after - before over the runs; count; rows fused/offered)")
        by = defaultdict(list)
        for e in events[v]:
            by[e[0]].append(e)
        for kind, es in by.items():
            d = np.array([e[2] - e[1] for e in es])
            extra = ""
            if kind.startswith("later"):
                extra = f", rows {sum(e[3] for e in es)}/{sum(e[4] for e in es)}"
            print(f"  {kind}: n {len(es)}, sum {d.sum():.1f}, mean {d.mean():.3f}, median {np.median(d):.3f}, "
                  f"max {d.max():.2f}{extra}")
        fs = feats[v]
        if fs:
            keys = ("n", "rel", "range", "true_range", "span", "nees_rel", "ahead")
            print("  features at creation (median [10%, 90%]): " + ", ".join(
                f"{k} {np.median([f[k] for f in fs]):.3g} [{np.percentile([f[k] for f in fs], 10):.3g}, "
                f"{np.percentile([f[k] for f in fs], 90):.3g}]" for k in keys))
            nr = np.array([f["nees_rel"] for f in fs])
            print(f"  NEES relative to the vehicle at creation: mean {nr.mean():.2f}, > 9.21 (chi2(2) 99%): "
                  f"{int((nr > 9.21).sum())} of {len(nr)}")


if __name__ == "__main__":
    main()
