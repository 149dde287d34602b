"""Where the gap to the causal optimum is: linearization, or the bearings the filter leaves out (issue 10).

    python bench/relinearize_probe.py SCENARIO --seed 7500 [--every 100] [--bearings fused ungated all]
        [--window 0 70 140]

One run. The default filter (constrained, FEJ) and the same filter re-solved every ``--every``
frames (``filter.relinearize_every``) with each ``--bearings`` choice (``relinearize.BEARINGS``)
and each ``--window`` (``filter.relinearize_window``; 0, the default: the whole past),
against the causal optimum at its 20 s prefix ends: the ratio of position RMSEs over the run and
over its second half, and the per-end difference (filter - causal optimum, m). With ``--every
100`` the re-solves fall on the prefix ends (frames at 5 Hz): the ratio is then the re-solved
state itself, the batch optimum on the bearings chosen. Also printed: where each bearing of the
run went (used by the filter; of a mapped landmark before its entry and not kept; after its entry
but gated out; of a landmark never mapped).
"""
from __future__ import annotations

import argparse
import os
import time
from collections import Counter

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from service.estimator.filter import EkfSlam  # noqa: E402
from service.estimator.initializers import make_initializer  # noqa: E402
from service.estimator.sequencer import Sequencer  # noqa: E402
from service.estimator.smoother import smooth_prefixes  # noqa: E402
from service.samples import BearingFrame  # noqa: E402
from sim.evaluation.runner import _smoother_args, filter_config_for, models_for, prefix_ends, vehicle_errors  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.simulate import simulate  # noqa: E402


def run_filter(run, **overrides):
    filt = EkfSlam(filter_config_for(run, **overrides), make_initializer("constrained"), t0=0.0, **models_for(run))
    seq = Sequencer(filt)
    xs = []
    c0 = time.process_time()
    for e in run.events():
        for res in seq.add(e):
            if isinstance(res.sample, BearingFrame):
                xs.append(filt.state.x[:5].copy())
    return filt, np.array(xs), time.process_time() - c0


def bearings_went(filt) -> Counter:
    h, mapped = filt.history, set(filt.landmarks)
    entry = {r.source_id: r.t for r in filt.init_log}
    c: Counter = Counter()
    for f in h.frames:
        for lid in f.seen:
            if lid not in mapped:
                c["marginalized" if lid in h.marginalized else "never mapped"] += 1
            elif lid in f.obs:
                c["used"] += 1
            elif f.t <= entry[lid]:
                c["mapped, before entry, not kept"] += 1
            else:
                c["mapped, gated out"] += 1
    return c


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario")
    p.add_argument("--seed", type=int, default=7500)
    p.add_argument("--every", type=int, default=100)
    p.add_argument("--bearings", nargs="+", default=["fused", "ungated", "all"])
    p.add_argument("--window", type=int, nargs="+", default=[0])
    args = p.parse_args()
    run = simulate(load_scenario(args.scenario), args.seed)
    ends = prefix_ends(run, 20.0)
    variants = {"EKF": {}} | {f"re-solved, {b}" + (f", window {w}" if w else ""):
                               dict(relinearize_every=args.every, relinearize_bearings=b, relinearize_window=w)
                               for b in args.bearings for w in args.window}
    out = {name: run_filter(run, **cfg) for name, cfg in variants.items()}
    x0 = np.array(filter_config_for(run).x0)
    sols = smooth_prefixes(run.imu, run.frames, ends, **_smoother_args(run),
                           fallback_states=np.vstack([x0, out["EKF"][1]]), max_iterations=50)
    t = np.array([s.t for s in sols])
    ok = np.array([s.ok for s in sols])
    ec = vehicle_errors(run, t, np.array([s.state for s in sols]))
    pc = np.hypot(ec[:, 3], ec[:, 4])
    half = t > t[-1] / 2
    print(f"{args.scenario} seed {args.seed}: {len(run.frames)} frames, {ok.sum()}/{len(ok)} prefix solves plausible")
    probe, _, _ = run_filter(run, relinearize_every=10**9)
    print("bearings:", dict(bearings_went(probe)))
    for name, (filt, xs, cpu) in out.items():
        e = vehicle_errors(run, t, xs[ends - 1])
        pe = np.hypot(e[:, 3], e[:, 4])

        def ratio(m):
            return np.sqrt(np.mean(pe[m] ** 2)) / np.sqrt(np.mean(pc[m] ** 2))

        extra = {k: v for k, v in filt.counters.items() if k.startswith("relinearize")}
        print(f"{name}: ratio run {ratio(ok):.3f}, second half {ratio(ok & half):.3f}; CPU {cpu:.1f} s {extra}")
        print("  filter - causal optimum at each end (m):", " ".join(f"{d:.2f}" for d in pe - pc))


if __name__ == "__main__":
    main()
