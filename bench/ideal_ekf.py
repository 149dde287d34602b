"""Where the gap to the causal optimum comes from (issue 10): the "ideal EKF" of the consistency
literature (Huang, Mourikis, Roumeliotis) against the default filter, on the same runs.

    python bench/ideal_ekf.py webmap_slow_sweep:8 webmap:8 --seed0 7400 \
        [--variant default --variant ideal ...] [--cache out/ideal-cache]

The ideal EKF is the default filter (constrained initializer, FEJ, the same decision rules)
with every Jacobian evaluated at a reference instead of at the first estimates: the IMU
transition (its heading column as FEJ builds it, ``J (v1 - v0)``, from the reference at both
ends of the step, and the input Jacobian at the reference heading), the vehicle's pose in every
bearing row, each pose clone (its linearization point: the reference pose at the time it was
cloned), each landmark (its linearization point: the reference landmark) and the rays of a
commit or of a marginalized candidate. Innovations stay ``z - h(estimate)``, the pair scoring
and every decision are the filter's own. A diagnostic: the service never sees the truth.

Variants (``--variant``):
  default          the filter as shipped (through the same subclass, nothing replaced)
  ideal            every Jacobian at the simulator's truth
  ideal_vehicle    only the vehicle's (propagation, the vehicle's pose, the clones) at the truth
  ideal_landmarks  only the landmarks' (first estimates, commit and marginalized rays) at the truth
  linear           ideal, and the predictions too: every innovation and the IMU step's mean from
                   the models linearized at the truth (``h(x) + Z_x (x^ - x)``), so the filter is
                   exactly the Kalman filter of the linearized system, the best any estimator can
                   do with the information it fuses: what is left of the gap is information.
                   Two paths stay at the estimates: a commit from the pair's Gaussian when the
                   rays have no solution (``committed_from_pair``, counted) and inverse-depth
                   features (``early``), whose parametrization has no true value to linearize at
  smoother         every Jacobian at the full smoother's solution of the run (the vehicle between
                   frames dead-reckoned from its states with the IMU; landmarks it did not place
                   keep their first estimate): an achievable linearization, but not a causal one
  refreshK         the default filter, each landmark's first estimate (FEJ's linearization point)
                   moved to its latest estimate whenever its covariance's trace has shrunk K-fold
                   since the last move (K = 2, 4, 10): a cheap re-linearization, tried as a fix
  V+key=value,...  any of them with initializer parameters (``DelayedParams``), e.g.
                   ideal+rel_sigma_max_forced=0.25

Per scenario: position RMSE over the causal optimum (ratio of the means over the runs at its
prefix ends: whole run, lap 2, after the loop closes), pose ANEES with its 95% band, landmark
outliers against the nominal 0.27%, landmarks mapped, bearings gated, and the paired position
RMSE against the default (runs won, Wilcoxon p).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from service.estimator import bearing, vehicle  # noqa: E402
from service.estimator.angles import wrap  # noqa: E402
from service.estimator.filter import EkfSlam  # noqa: E402
from service.estimator.initializers.constrained import ConstrainedInitializer  # noqa: E402
from service.estimator.initializers.delayed import DelayedParams  # noqa: E402
from service.estimator.propagator import ImuMotion, _perp  # noqa: E402
from service.estimator.state_helper import InitializerPort  # noqa: E402
from service.samples import BearingFrame  # noqa: E402
from sim.trajectory import Trajectory  # noqa: E402

#: Each variant: its reference, what is evaluated there, and whether the means are too.
VARIANTS = {
    "default": (None, frozenset(), False),
    "ideal": ("truth", frozenset({"vehicle", "landmarks"}), False),
    "ideal_vehicle": ("truth", frozenset({"vehicle"}), False),
    "ideal_landmarks": ("truth", frozenset({"landmarks"}), False),
    "linear": ("truth", frozenset({"vehicle", "landmarks"}), True),
    "smoother": ("smoother", frozenset({"vehicle", "landmarks"}), False),
    # Not references: the default filter whose landmarks' first estimates are moved to their
    # latest estimate each time their covariance's trace has shrunk by the factor.
    "refresh2": (None, frozenset(), False),
    "refresh4": (None, frozenset(), False),
    "refresh10": (None, frozenset(), False),
}


class TruthReference:
    """The simulator's truth: the vehicle at any time, the landmarks."""

    def __init__(self, run):
        self._traj = Trajectory(run.truth_t, run.truth_x, run.truth_u, run.completed)
        self._landmarks = run.landmarks
        self._last = (math.nan, None)

    def vehicle(self, t: float) -> np.ndarray:
        if t != self._last[0]:  # each step's end is the next one's start
            self._last = (t, self._traj.state_at(min(max(t, 0.0), float(self._traj.t[-1]))))
        return self._last[1]

    def landmark(self, lid: int) -> np.ndarray | None:
        return self._landmarks.get(lid)


class SmootherReference:
    """A smoother's solution: its vehicle states at the frame times (and t0), between them
    dead-reckoned with the IMU samples from the state before; its placed landmarks."""

    def __init__(self, run, times, states, landmarks):
        self._times = np.asarray(times, dtype=float)
        self._states = np.asarray(states, dtype=float)
        self._landmarks = {int(k): np.asarray(v, dtype=float) for k, v in landmarks.items()}
        self._imu_t = np.array([s.t for s in run.imu])
        self._imu = run.imu
        self._last = (math.nan, None)

    def vehicle(self, t: float) -> np.ndarray:
        if t == self._last[0]:
            return self._last[1]
        k = max(int(np.searchsorted(self._times, t, side="right")) - 1, 0)
        x, tk = self._states[k].copy(), float(self._times[k])
        j = int(np.searchsorted(self._imu_t, tk, side="right"))  # the sample whose interval holds tk
        while tk < t - 1e-12 and j < len(self._imu):
            s = self._imu[j]
            t_next = min(float(s.t), t)
            x = vehicle.propagate(x, (s.wz, s.fx, s.fy), t_next - tk, jacobians=False)
            tk = t_next
            if t_next >= s.t:
                j += 1
        self._last = (t, x)
        return x

    def landmark(self, lid: int) -> np.ndarray | None:
        return self._landmarks.get(lid)


class ReferenceMotion(ImuMotion):
    """The IMU step of the estimate, its Jacobians at the reference over the same interval
    (``span``, set by the filter before each step)."""

    def __init__(self, imu_density, reference, linear: bool = False):
        super().__init__(imu_density)
        self.reference, self.linear = reference, linear
        self.span = (math.nan, math.nan)

    def propagate(self, xv, sample, dt, prior_xv=None):
        u = (sample.wz, sample.fx, sample.fy)
        a, b = (self.reference.vehicle(t) for t in self.span)
        a_next, X_x, X_u = vehicle.propagate(a, u, dt)
        V, P = [vehicle.VX, vehicle.VY], [vehicle.X, vehicle.Y]
        # FEJ's heading column, from the reference at both ends: the transitions then map the
        # world's rotation onto itself along the reference, as the bearing rows see it.
        X_x[V, vehicle.PSI] = _perp(b[V] - a[V])
        X_x[P, vehicle.PSI] = _perp(b[P] - a[P] - dt * a[V])
        if self.linear:
            d = xv - a
            d[vehicle.PSI] = wrap(d[vehicle.PSI])
            xv_next = a_next + X_x @ d
        else:
            xv_next = vehicle.propagate(xv, u, dt, jacobians=False)
        return xv_next, X_x, X_u @ vehicle.input_noise(self.imu_density, dt) @ X_u.T


class ReferencePort(InitializerPort):
    """A new landmark's first estimate (FEJ's linearization point) at the reference landmark."""

    def add_block(self, key, mean, idx, G_x, noise=None, first=None) -> None:
        f = self._filt
        if "landmarks" in f.parts and isinstance(key, tuple) and key[0] == "lm":
            ref = f.reference.landmark(key[1])
            first = first if ref is None else ref
        super().add_block(key, mean, idx, G_x, noise, first=first)


class ReferenceInitializer(ConstrainedInitializer):
    """The constrained initializer, telling the filter which landmark a commit's or a
    marginalized candidate's rays are of (their Jacobians are then at its reference)."""

    def _commit_rays(self, port, cand, pair, current, key):
        port._filt.rays_of = cand.source_id
        try:
            return super()._commit_rays(port, cand, pair, current, key)
        finally:
            port._filt.rays_of = None

    def _marginalize(self, port, cand):
        port._filt.rays_of = cand.source_id
        try:
            return super()._marginalize(port, cand)
        finally:
            port._filt.rays_of = None


class ReferenceEkf(EkfSlam):
    """The default (FEJ) filter with the Jacobians of ``parts`` ("vehicle", "landmarks") at
    ``reference``; with no parts, the default filter exactly."""

    def __init__(self, config, initializer, reference=None, parts=frozenset(), linear=False, refresh=0.0, **models):
        if config.jacobians != "fej":
            raise ValueError("the reference linearization replaces FEJ's first estimates: jacobians must be fej")
        if linear and set(parts) != {"vehicle", "landmarks"}:
            raise ValueError("linear predictions need every part at the reference")
        super().__init__(config, initializer, t0=0.0, **models)
        self.reference, self.parts, self.linear = reference, frozenset(parts), bool(linear)
        self.port = ReferencePort(self)
        self.rays_of = None
        self.refresh, self._refresh_trace = float(refresh), {}
        if "vehicle" in self.parts:
            self.motion = ReferenceMotion(config.imu_density, reference, self.linear)

    def predict(self, sample, t_end=None):
        if isinstance(self.motion, ReferenceMotion):
            self.motion.span = (self.t, sample.t if t_end is None else float(t_end))
        super().predict(sample, t_end)

    def update(self, sample):
        if "vehicle" in self.parts and self.t is not None:
            # The vehicle's linearization point in this update's rows (and a new clone's first
            # estimate): the reference now, in place of FEJ's prior.
            self._prior_xv = self.reference.vehicle(self.t).copy()
        if self.refresh and isinstance(sample, BearingFrame):
            self._refresh_first_estimates(sample)
        return super().update(sample)

    def _refresh_first_estimates(self, frame):
        st = self.state
        for lid, _ in frame.obs:
            key = self.landmarks.get(lid)
            if key is None:
                continue
            tr = float(np.trace(st.cov(key)))
            last = self._refresh_trace.setdefault(key, tr)
            if tr * self.refresh <= last:
                st._first[key] = st.mean(key).copy()
                self._refresh_trace[key] = tr
                self.counters["first_estimates_refreshed"] += 1

    def bearings_at(self, zs, pans, clone_keys, point):
        point = np.asarray(point, dtype=float)
        lin = point
        if "landmarks" in self.parts and self.rays_of is not None:
            ref = self.reference.landmark(self.rays_of)
            lin = point if ref is None else ref
        return self._bearings(zs, pans, clone_keys, point, lin)

    def bearing_row(self, source_id, kind, z, pan, R, clone_key, lm_key):
        if not self.linear:
            return super().bearing_row(source_id, kind, z, pan, R, clone_key, lm_key)
        return self.bearing_rows(source_id, kind, [z], [pan], [R], [clone_key], lm_key)[0]

    def _bearings(self, zs, pans, clone_keys, lm, lm_lin):
        pose_idx, Z_pose, Z_l, nu = super()._bearings(zs, pans, clone_keys, lm, lm_lin)
        if not self.linear:
            return pose_idx, Z_pose, Z_l, nu
        # The innovations of the model linearized where its Jacobians are: h(pose_lin, lm_lin)
        # + Z_pose (pose - pose_lin) + Z_l (lm - lm_lin).
        st = self.state
        pose_lin = np.array([self._prior_xv[list(vehicle.POSE)] if c is None else st.first_estimate(c)
                             for c in clone_keys]).reshape(-1, 3)
        d_pose = st.x[pose_idx] - pose_lin
        d_pose[:, 0] = wrap(d_pose[:, 0])
        lm_lin = np.broadcast_to(np.asarray(lm_lin, dtype=float), (len(zs), 2))
        z_lin = bearing.predict_many(pose_lin, lm_lin, np.asarray(pans, dtype=float), jacobians=False)
        nu = wrap(np.asarray(zs, dtype=float) - z_lin) - np.sum(Z_pose * d_pose, axis=1) - Z_l @ (np.asarray(lm) - lm_lin[0])
        return pose_idx, Z_pose, Z_l, nu


def variant_base(variant: str) -> str:
    return variant.partition("+")[0]


def variant_params(variant: str) -> dict:
    """``"ideal+rel_sigma_max_forced=0.25,max_sightings=24"`` -> the initializer's parameters."""
    import ast

    items = variant.partition("+")[2]
    out = {}
    for item in filter(None, items.split(",")):
        key, _, value = item.partition("=")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def run_reference_filter(run, variant: str, smoother_solution=None):
    """One variant on one run, as ``runner.run_filter`` traces the default: a ``FilterTrace``."""
    from sim.evaluation.runner import filter_config_for, models_for, trace_filter

    base = variant_base(variant)
    kind, parts, linear = VARIANTS[base]
    refresh = float(base[len("refresh"):]) if base.startswith("refresh") else 0.0
    reference = None
    if kind == "truth":
        reference = TruthReference(run)
    elif kind == "smoother":
        reference = SmootherReference(run, *smoother_solution)
    filt = ReferenceEkf(filter_config_for(run), ReferenceInitializer(DelayedParams(**variant_params(variant))),
                        reference, parts, linear, refresh, **models_for(run))
    return trace_filter(run, filt, variant)


# --- the measurement ---------------------------------------------------------------------------

def _references(run, default_trace, spacing):
    """The causal optimum (prefix ends, which solved, phase masks, its RMSE per phase) and the
    full smoother's solution (times, states, landmarks), as the evaluation computes them."""
    from service.estimator.smoother import smooth
    from sim.evaluation.runner import _smoother_args, filter_config_for, run_causal, run_phases

    summary, ends, solved, masks, last = run_causal(run, default_trace, spacing, run_phases(run))
    x0 = np.array(filter_config_for(run).x0)
    full = smooth(run.imu, run.frames, **_smoother_args(run), initial_states=np.vstack([x0, default_trace.x]),
                  initial_landmarks={k: m for k, (m, _) in default_trace.landmarks.items()}, max_iterations=100)
    if last is not None and last.cost < full.cost:
        full = last
    return dict(causal=summary, ends=ends.tolist(), solved=solved.tolist(),
                masks={k: v.tolist() for k, v in masks.items()},
                smoother=(full.times.tolist(), full.states.tolist(), {int(k): v.tolist() for k, v in full.landmarks.items()}),
                smoother_ok=bool(full.ok))


def _figures(run, trace, refs, seen):
    from sim.evaluation.runner import _rms, metrics

    m = metrics(run, trace, seen)
    t_end = np.array([run.frames[k - 1].t for k in refs["ends"]])
    idx = np.minimum(np.searchsorted(m.t, t_end - 1e-9), len(m.t) - 1)
    solved = np.array(refs["solved"], bool)
    causal = {name: _rms(m.pos_err[idx][np.array(mask, bool) & solved]) for name, mask in refs["masks"].items()}
    bearings = sum(len(f.obs) for f in run.frames)
    c, ic = trace.counters, trace.init_counters
    return dict(pos_rmse=m.pos_rmse, causal=causal, anees=float(np.mean(m.nees_pose)), outliers=m.outliers,
                scored=m.landmarks_scored, mapped=m.landmarks_initialized, bearings=bearings,
                fused=c.get("fused", 0), gated=sum(v for k, v in c.items() if k.startswith("rejected")),
                marginalized=sum(v for k, v in ic.items() if k.startswith("marginalized_") and k != "marginalized_rows"),
                dropped=sum(v for k, v in ic.items() if k.startswith("dropped_")),
                committed_from_pair=ic.get("committed_from_pair", 0), runtime_s=trace.runtime_s)


def measure(scenario: str, seed: int, variants, spacing: float, cache: Path | None) -> dict:
    """Every variant's figures on one run, and the causal optimum's; cached per run and variant."""
    from sim.evaluation.runner import run_filter, sightings_by_landmark
    from sim.simulate import simulate

    path = None if cache is None else cache / f"{scenario}-{seed}.json"
    out = json.loads(path.read_text()) if path is not None and path.exists() else {}
    if all(v in out.get("variants", {}) for v in variants):
        return out
    run = simulate(scenario, seed)
    seen = sightings_by_landmark(run)
    if "refs" not in out:
        out["refs"] = _references(run, run_filter(run, "constrained"), spacing)
        out["variants"] = {}
    refs = out["refs"]
    for v in variants:
        if v not in out["variants"]:
            tr = run_reference_filter(run, v, refs["smoother"])
            out["variants"][v] = _figures(run, tr, refs, seen)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out))
    return out


def table(results: dict, variants) -> None:
    from sim.evaluation.montecarlo import anees_band, paired
    from sim.evaluation.runner import NOMINAL_OUTLIER_RATE

    print("| scenario (runs) | variant | position RMSE / causal optimum: run, lap 2, after closure | pose ANEES [95% band] "
          "| outliers / nominal | position RMSE (m), mean (median) | runs won against default, Wilcoxon p "
          "| landmarks mapped per run | bearings fused / gated / in the run, per run | candidates marginalized per run |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for scenario, runs in results.items():
        n = len(runs)
        lo, hi = anees_band(n, 3)
        base = [r["variants"]["default"]["pos_rmse"] for r in runs] if "default" in variants else None
        for v in variants:
            rs = [r["variants"][v] for r in runs]
            ratios = []
            for phase in ("all", "lap2", "closure"):
                f = np.array([x["causal"].get(phase, math.nan) for x in rs], float)
                c = np.array([r["refs"]["causal"].get(phase, math.nan) for r in runs], float)
                ok = np.isfinite(f) & np.isfinite(c)
                ratios.append(f"{f[ok].sum() / c[ok].sum():.3f}" if ok.any() else "-")
            out, scored = sum(x["outliers"] for x in rs), sum(x["scored"] for x in rs)
            pos = [x["pos_rmse"] for x in rs]
            won = "-"
            if base is not None and v != "default":
                p = paired(base, pos)
                won = f"{p['wins_b']}/{p['n']}, p = {p['p_two_sided']:.3g}"
            per = lambda k: np.mean([x[k] for x in rs])  # noqa: E731
            print(f"| {scenario} ({n}) | {v} | {', '.join(ratios)} | {np.mean([x['anees'] for x in rs]):.2f} [{lo:.2f}, {hi:.2f}] "
                  f"| {out / max(scored, 1) / NOMINAL_OUTLIER_RATE:.1f}x ({out}/{scored}) | {np.mean(pos):.2f} ({np.median(pos):.2f}) "
                  f"| {won} | {per('mapped'):.1f} | {per('fused'):.0f} / {per('gated'):.1f} / {per('bearings'):.0f} "
                  f"| {per('marginalized'):.1f} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenarios", nargs="+", help="SCENARIO:RUNS")
    p.add_argument("--seed0", type=int, default=7400)
    p.add_argument("--variant", action="append", default=[], help=f"one of {', '.join(VARIANTS)}, with +key=value,...")
    p.add_argument("--spacing", type=float, default=20.0, help="s of data between the causal optimum's prefixes")
    p.add_argument("--cache", default="out/ideal-cache")
    args = p.parse_args()
    variants = args.variant or ["default", "ideal"]
    for v in variants:
        if variant_base(v) not in VARIANTS:
            p.error(f"unknown variant {v!r}")
    cache = Path(args.cache) if args.cache else None
    results = {}
    for item in args.scenarios:
        scenario, _, n = item.partition(":")
        results[scenario] = []
        for seed in range(args.seed0, args.seed0 + int(n or 8)):
            start = time.perf_counter()
            r = measure(scenario, seed, variants, args.spacing, cache)
            results[scenario].append(r)
            print(f"  {scenario} seed {seed} ({time.perf_counter() - start:.0f} s): "
                  + "  ".join(f"{v} {r['variants'][v]['pos_rmse']:.2f} m ANEES {r['variants'][v]['anees']:.2f}"
                              for v in variants), file=sys.stderr, flush=True)
    table(results, variants)


if __name__ == "__main__":
    main()
