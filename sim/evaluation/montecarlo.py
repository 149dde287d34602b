"""Monte Carlo over scenarios x seeds x initializers, aggregated into a report.

Each (scenario, seed) job simulates one run and passes the same data to every filter and to the
references (the full smoother and the causal optimum), so they compare like with like.

Every figure is reported as its median and its mean with a 95% bootstrap confidence interval
(percentile bootstrap over the runs, fixed seed: the same runs give the same report). Ratios are
ratios of the aggregated figures (the mean filter RMSE over the mean reference RMSE), never means
of per-run ratios. Figures pooled over landmarks resample whole runs, since a run's landmarks
share its trajectory error.
"""
from __future__ import annotations

import functools
import hashlib
import math
import multiprocessing as mp
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import chi2, wilcoxon

from service.estimator.initializers import NAMES

from .runner import (CAUSAL_SPACING, NOMINAL_OUTLIER_RATE, OUTLIER_NEES, BatchMetrics, RunMetrics, count_outliers,
                     evaluate_run)

BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 20131129  # fixed, so a report is reproducible from its runs
CI_LEVEL = 0.95
#: The initializer every other one is compared with, run by run.
REFERENCE_INITIALIZER = "constrained"


@dataclass
class Job:
    scenario: str
    seed: int
    initializers: tuple[str, ...]
    batch: bool
    causal_spacing: float | None = CAUSAL_SPACING
    #: Folder of finished runs: a job found there is loaded instead of run, so a long evaluation
    #: can be stopped and resumed, or run scenario by scenario and reported at once. The key is the
    #: job and the code that computes it (``code_digest``): a changed estimator runs again.
    cache: str | None = None

    def cache_path(self) -> Path | None:
        if self.cache is None:
            return None
        key = repr((self.initializers, self.batch, self.causal_spacing, code_digest())).encode()
        return Path(self.cache) / f"{self.scenario}-{self.seed}-{hashlib.sha256(key).hexdigest()[:12]}.pkl"


#: What a run's numbers depend on: the estimator, the samples, the simulator, its scenarios and
#: the evaluation itself (paths relative to the source tree).
CODE_PARTS = ("service/estimator", "service/samples.py", "sim")


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-256 of the source files a run's numbers depend on (content, not git: it holds for an
    uncommitted change and for a tree without git)."""
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for part in CODE_PARTS:
        p = root / part
        files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.suffix in (".py", ".toml") and f.is_file())
        for f in files:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def _work(job: Job):
    path = job.cache_path()
    if path is not None and path.is_file():
        with path.open("rb") as f:
            return pickle.load(f)
    metrics, batch = evaluate_run(job.scenario, job.seed, job.initializers, batch=job.batch,
                                  causal_spacing=job.causal_spacing)
    result = job.scenario, job.seed, metrics, batch
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with tmp.open("wb") as f:
            pickle.dump(result, f)
        tmp.replace(path)
    return result


def run_jobs(jobs: list[Job], workers: int, progress: bool = True):
    """Run the jobs on ``workers`` processes; results in job order."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="run", desc="monte carlo")
    results = []
    if workers <= 1:
        for j in jobs:
            results.append(_work(j))
            bar and bar.update()
    else:
        with mp.get_context("fork").Pool(workers) as pool:
            for r in pool.imap(_work, jobs):
                results.append(r)
                bar and bar.update()
    bar and bar.close()
    return results


def anees_band(runs: int, dof: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the average NEES over ``runs`` runs (N * ANEES ~ chi2(N dof))."""
    a = (1.0 - level) / 2.0
    return chi2.ppf(a, runs * dof) / runs, chi2.ppf(1.0 - a, runs * dof) / runs


# --- statistics --------------------------------------------------------------------------------


def _resamples(n: int) -> np.ndarray:
    """(B, n) run indices; the same for every figure of ``n`` runs, so paired figures pair."""
    return np.random.default_rng(BOOTSTRAP_SEED).integers(0, n, size=(BOOTSTRAP_RESAMPLES, n))


def _ci(boot: np.ndarray) -> list[float]:
    boot = boot[np.isfinite(boot)]
    if boot.size == 0:
        return [math.nan, math.nan]
    a = 100.0 * (1.0 - CI_LEVEL) / 2.0
    return [float(np.percentile(boot, a)), float(np.percentile(boot, 100.0 - a))]


def describe(values) -> dict:
    """Median and mean of per-run values, with the bootstrap CI of the mean (non-finite dropped)."""
    v = np.asarray(list(values), dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "median": math.nan, "mean": math.nan, "ci": [math.nan, math.nan]}
    boot = v[_resamples(v.size)].mean(axis=1)
    return {"n": int(v.size), "median": float(np.median(v)), "mean": float(v.mean()), "ci": _ci(boot)}


def describe_pooled(per_run: list) -> dict:
    """Median and mean over every item of every run (e.g. every landmark), CI by resampling runs."""
    arrays = [np.asarray(a, dtype=float) for a in per_run]
    arrays = [a[np.isfinite(a)] for a in arrays]
    allv = np.concatenate(arrays) if arrays else np.array([])
    if allv.size == 0:
        return {"n": 0, "median": math.nan, "mean": math.nan, "ci": [math.nan, math.nan]}
    sums = np.array([a.sum() for a in arrays])
    counts = np.array([a.size for a in arrays], dtype=float)
    idx = _resamples(len(arrays))
    with np.errstate(invalid="ignore", divide="ignore"):
        boot = sums[idx].sum(axis=1) / counts[idx].sum(axis=1)
    return {"n": int(allv.size), "median": float(np.median(allv)), "mean": float(allv.mean()), "ci": _ci(boot)}


def ratio(numerator, denominator) -> dict:
    """``sum(num) / sum(den)`` over the runs where both are finite (the ratio of the means), with
    a paired bootstrap CI (the same resampled runs on both sides)."""
    a, b = np.asarray(list(numerator), dtype=float), np.asarray(list(denominator), dtype=float)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if a.size == 0 or b.sum() <= 0:
        return {"n": int(a.size), "value": math.nan, "ci": [math.nan, math.nan]}
    idx = _resamples(a.size)
    with np.errstate(invalid="ignore", divide="ignore"):
        boot = a[idx].sum(axis=1) / b[idx].sum(axis=1)
    return {"n": int(a.size), "value": float(a.sum() / b.sum()), "ci": _ci(boot)}


def ratio_of_rms(sq_num, sq_den) -> dict:
    """Ratio of pooled RMSEs from per-run sums of squares (same item counts on both sides)."""
    r = ratio(sq_num, sq_den)
    return {"n": r["n"], "value": math.sqrt(r["value"]), "ci": [math.sqrt(c) for c in r["ci"]]}


def fraction(counts, totals) -> dict:
    """Pooled fraction ``sum(counts) / sum(totals)``, CI by resampling runs."""
    r = ratio(counts, totals)
    return {"n": int(np.nansum(np.asarray(list(totals), dtype=float))), "value": r["value"], "ci": r["ci"]}


def paired(a, b) -> dict:
    """Run-by-run comparison of a lower-is-better figure: ``a`` (the reference initializer)
    against ``b`` on the same runs. Wins, the median of ``b - a`` with a bootstrap CI, and the
    Wilcoxon signed-rank test: two-sided, and one-sided for "``a`` is worse"."""
    a, b = np.asarray(list(a), dtype=float), np.asarray(list(b), dtype=float)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    d = b - a
    out = {
        "n": int(d.size),
        "wins_a": int(np.count_nonzero(d > 0)),
        "wins_b": int(np.count_nonzero(d < 0)),
        "ties": int(np.count_nonzero(d == 0)),
        "median_diff": float(np.median(d)) if d.size else math.nan,
        "median_diff_ci": _ci(np.median(d[_resamples(d.size)], axis=1)) if d.size else [math.nan] * 2,
        "p_two_sided": math.nan,
        "p_a_worse": math.nan,
    }
    if np.count_nonzero(d) >= 1:
        out["p_two_sided"] = float(wilcoxon(d, alternative="two-sided").pvalue)
        out["p_a_worse"] = float(wilcoxon(d, alternative="less").pvalue)  # b - a < 0: b better
    return out


def consistency(runs: list[RunMetrics], attr: str, dof: int) -> dict:
    """ANEES over time across runs, its band, and where it first leaves the band."""
    n = min(len(getattr(r, attr)) for r in runs)
    series = np.mean([getattr(r, attr)[:n] for r in runs], axis=0)
    lo, hi = anees_band(len(runs), dof)
    t = runs[0].t[:n]
    inside = (series >= lo) & (series <= hi)
    above = np.flatnonzero(series > hi)
    mean = float(np.mean(series))
    return {
        "dof": dof,
        "band": [lo, hi],
        "mean": mean,
        "mean_in_band": bool(lo <= mean <= hi),
        "final": float(series[-1]),
        "fraction_in_band": float(np.mean(inside)),
        "fraction_above": float(np.mean(series > hi)),
        "first_above_t": float(t[above[0]]) if above.size else None,
        "t": t,
        "series": series,
    }


# --- aggregation -------------------------------------------------------------------------------


def _common_sq(r: RunMetrics, b: BatchMetrics) -> tuple[float, float]:
    """Sums of squared landmark errors of filter and smoother over the landmarks both placed."""
    common = sorted(set(r.landmark_errors) & set(b.landmark_errors))
    return (float(sum(r.landmark_errors[i] ** 2 for i in common)),
            float(sum(b.landmark_errors[i] ** 2 for i in common)))


def _filter_row(runs: list[RunMetrics], batches: list[BatchMetrics | None]) -> dict:
    started = [r.features_started for r in runs]
    row = {
        "runs": len(runs),
        "init_err": describe_pooled([r.init_err for r in runs]),
        "init_err_pair": describe_pooled([r.init_err_pair for r in runs]),
        "landmark_rmse": describe(r.landmark_rmse for r in runs),
        "pos_rmse": describe(r.pos_rmse for r in runs),
        "heading_rmse_deg": describe(math.degrees(r.heading_rmse) for r in runs),
        "final_pos_err": describe(r.final_pos_err for r in runs),
        "landmarks_initialized": describe(r.landmarks_initialized for r in runs),
        "landmarks_scored": describe(r.landmarks_scored for r in runs),
        "landmarks_unplaced": describe(r.landmarks_unplaced for r in runs),
        "conversion": fraction([r.landmarks_initialized for r in runs], started) if sum(started) else None,
        "time_to_init": describe_pooled([r.time_to_init for r in runs]),
        "sightings_to_init": describe_pooled([r.sightings_to_init for r in runs]),
        "outliers": describe(r.outliers for r in runs),
        "outlier_fraction": outlier_row([r.outliers for r in runs], [r.landmarks_scored for r in runs]),
        "rejected": describe(r.rejected for r in runs),
        "mean_nis": describe(r.mean_nis for r in runs),
        "runtime_s": describe(r.runtime_s for r in runs),
        "anees_pose": consistency(runs, "nees_pose", 3),
        "anees_pos": consistency(runs, "nees_pos", 2),
    }
    if all(b is not None for b in batches):
        ok = [b.ok for b in batches]
        row["ratio_smoother"] = ratio([r.pos_rmse for r, k in zip(runs, ok) if k],
                                      [b.pos_rmse for b, k in zip(batches, ok) if k])
        sq = [_common_sq(r, b) for r, b, k in zip(runs, batches, ok) if k]
        row["ratio_landmark_smoother"] = ratio_of_rms([f for f, _ in sq], [o for _, o in sq])
        row["outliers_beside_smoother"] = outliers_beside(runs, batches, ok)
        if all(b.causal for b in batches):
            for phase in ("all", "lap2", "closure"):
                row[f"ratio_causal_{phase}"] = ratio([r.causal[phase] for r in runs],
                                                     [b.causal[phase] for b in batches])
            row["pos_rmse_at_prefixes"] = describe(r.causal["all"] for r in runs)
    return row


def outlier_row(outliers: list[int], scored: list[int]) -> dict:
    """The outlier fraction of ``sum(outliers) / sum(scored)``, with its multiple of the nominal rate."""
    row = fraction(outliers, scored)
    row["nominal"] = NOMINAL_OUTLIER_RATE
    row["to_nominal"] = row["value"] / NOMINAL_OUTLIER_RATE
    return row


def outliers_beside(runs: list[RunMetrics], batches: list[BatchMetrics], ok: list[bool]) -> dict:
    """A filter's outliers and the full smoother's on the same landmarks (those both scored, on the
    runs the smoother solved plausibly): what the best estimate's own Gaussian gets there."""
    pairs = [(r, b) for r, b, k in zip(runs, batches, ok) if k]
    common = [r.landmark_nees.keys() & b.landmark_nees.keys() for r, b in pairs]
    n = [len(c) for c in common]

    def side(pick):
        return outlier_row([count_outliers({i: pick(r, b)[i] for i in c}) for (r, b), c in zip(pairs, common)], n)

    return {"filter": side(lambda r, b: r.landmark_nees), "smoother": side(lambda r, b: b.landmark_nees)}


def _batch_summary(batches: list[BatchMetrics]) -> dict:
    ok = [b for b in batches if b.ok]
    out = {
        "runs": len(batches),
        "ok": len(ok),
        "failures": [b.failure for b in batches if not b.ok],
        "from_causal": sum(b.start != "filter" for b in batches),
        "chi2_dof": describe(b.chi2_dof for b in batches),
        "pos_rmse": describe(b.pos_rmse for b in ok),
        "heading_rmse_deg": describe(math.degrees(b.heading_rmse) for b in ok),
        "landmark_rmse": describe(b.landmark_rmse for b in ok),
        "landmark_median": describe(b.landmark_median for b in ok),
        "unplaced": describe(b.unplaced for b in batches),
        "outlier_fraction": outlier_row([count_outliers(b.landmark_nees) for b in ok], [len(b.landmark_nees) for b in ok]),
        "runtime_s": describe(b.runtime_s for b in batches),
    }
    if all(b.causal for b in batches):
        c = [b.causal for b in batches]
        out["causal"] = {
            "spacing_s": c[0]["spacing_s"],
            "solves": sum(x["solves"] for x in c),
            "failed": sum(x["failed"] for x in c),
            "failures": sorted({f for x in c for f in x["failures"]}),
            "fallback_kept": sum(x["fallback_kept"] for x in c),
            "pos_rmse": {p: describe(x[p] for x in c) for p in ("all", "lap2", "closure")},
            "lap2_t": describe(x["lap2_t"] for x in c if x["lap2_t"] is not None),
            "closure_t": describe(x["closure_t"] for x in c if x["closure_t"] is not None),
            "runtime_s": describe(x["runtime_s"] for x in c),
        }
    return out


def _paired_rows(filters: dict[str, list[RunMetrics]]) -> dict:
    """The reference initializer against each other one, per Jacobian variant, on the same runs."""
    out = {}
    for variant, runs in filters.items():
        name, _, mode = variant.partition("@")
        ref = REFERENCE_INITIALIZER + (f"@{mode}" if mode else "")
        if name == REFERENCE_INITIALIZER or ref not in filters:
            continue
        base = filters[ref]
        out[variant] = {
            "pos_rmse": paired([r.pos_rmse for r in base], [r.pos_rmse for r in runs]),
            "landmark_rmse": paired([r.landmark_rmse for r in base], [r.landmark_rmse for r in runs]),
        }
        if all(r.causal for r in runs + base):
            out[variant]["pos_rmse_lap2"] = paired([r.causal["lap2"] for r in base], [r.causal["lap2"] for r in runs])
    return out


def aggregate(results) -> dict:
    """Per scenario: per variant summary rows, the references, paired comparisons, ANEES series."""
    by_scenario: dict[str, dict] = {}
    for scenario, seed, metrics, batch in results:
        s = by_scenario.setdefault(scenario, {"seeds": [], "filters": {}, "batch": []})
        s["seeds"].append(seed)
        s["batch"].append(batch)
        for name, m in metrics.items():
            s["filters"].setdefault(name, []).append(m)
    report = {}
    for scenario, s in by_scenario.items():
        batches: list[BatchMetrics | None] = s["batch"]
        have_batch = all(b is not None for b in batches)
        report[scenario] = {
            "seeds": s["seeds"],
            "filters": {name: _filter_row(runs, batches) for name, runs in s["filters"].items()},
            "batch": _batch_summary(batches) if have_batch else None,
            "paired": _paired_rows(s["filters"]),
            "outlier_nees": OUTLIER_NEES,
            "runs": s["filters"],
        }
    return report


def default_initializers() -> tuple[str, ...]:
    return tuple(NAMES)
