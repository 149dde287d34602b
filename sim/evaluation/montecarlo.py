"""Monte Carlo over scenarios x seeds x initializers, aggregated into a report.

Each (scenario, seed) job simulates one run and passes the same data to every filter and to the
batch optimum, so ratios between them compare like with like.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import os
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from service.estimator.initializers import NAMES

from .runner import BatchMetrics, RunMetrics, evaluate_run


@dataclass
class Job:
    scenario: str
    seed: int
    initializers: tuple[str, ...]
    batch: bool


def _work(job: Job):
    metrics, batch = evaluate_run(job.scenario, job.seed, job.initializers, batch=job.batch)
    return job.scenario, job.seed, metrics, batch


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


def _mean(values) -> float:
    v = np.asarray(list(values), dtype=float)
    v = v[np.isfinite(v)]
    return float(np.mean(v)) if v.size else math.nan


def _median(values) -> float:
    v = np.asarray(list(values), dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan


def consistency(runs: list[RunMetrics], attr: str, dof: int) -> dict:
    """ANEES over time across runs, its band, and where it first leaves the band."""
    n = min(len(getattr(r, attr)) for r in runs)
    series = np.mean([getattr(r, attr)[:n] for r in runs], axis=0)
    lo, hi = anees_band(len(runs), dof)
    t = runs[0].t[:n]
    inside = (series >= lo) & (series <= hi)
    above = np.flatnonzero(series > hi)
    return {
        "dof": dof,
        "band": [lo, hi],
        "mean": float(np.mean(series)),
        "final": float(series[-1]),
        "fraction_in_band": float(np.mean(inside)),
        "fraction_above": float(np.mean(series > hi)),
        "first_above_t": float(t[above[0]]) if above.size else None,
        "t": t,
        "series": series,
    }


def aggregate(results) -> dict:
    """Per scenario: per initializer summary rows, the batch optimum, and ANEES series."""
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
        rows = {}
        for name, runs in s["filters"].items():
            row = {
                "runs": len(runs),
                "init_err_median": _median(np.concatenate([r.init_err for r in runs])),
                "init_err_mean": _mean(np.concatenate([r.init_err for r in runs])),
                "init_err_pair_median": _median(np.concatenate([r.init_err_pair for r in runs])),
                "landmark_rmse": _mean(r.landmark_rmse for r in runs),
                "pos_rmse": _mean(r.pos_rmse for r in runs),
                "pos_rmse_median": _median(r.pos_rmse for r in runs),
                "heading_rmse_deg": math.degrees(_mean(r.heading_rmse for r in runs)),
                "final_pos_err": _mean(r.final_pos_err for r in runs),
                "landmarks_initialized": _mean(r.landmarks_initialized for r in runs),
                "time_to_init": _mean(np.concatenate([r.time_to_init for r in runs])),
                "sightings_to_init": _mean(np.concatenate([r.sightings_to_init for r in runs])),
                "outliers": _mean(r.outliers for r in runs),
                "outlier_fraction": _mean(r.outliers / max(r.landmarks_initialized, 1) for r in runs),
                "rejected": _mean(r.rejected for r in runs),
                "mean_nis": _mean(r.mean_nis for r in runs),
                "runtime_s": _mean(r.runtime_s for r in runs),
                "anees_pose": consistency(runs, "nees_pose", 3),
                "anees_pos": consistency(runs, "nees_pos", 2),
            }
            if have_batch:
                row["ratio_pos_rmse"] = _mean(r.pos_rmse / b.pos_rmse for r, b in zip(runs, batches))
                # Landmarks: on the ones both estimated, so the ratio compares like with like.
                ratios = []
                for r, b in zip(runs, batches):
                    common = sorted(set(r.landmark_errors) & set(b.landmark_errors))
                    if common:
                        f = np.sqrt(np.mean([r.landmark_errors[i] ** 2 for i in common]))
                        o = np.sqrt(np.mean([b.landmark_errors[i] ** 2 for i in common]))
                        ratios.append(f / o)
                row["ratio_landmark_rmse"] = _mean(ratios)
            rows[name] = row
        report[scenario] = {
            "seeds": s["seeds"],
            "filters": rows,
            "batch": None
            if not have_batch
            else {
                "pos_rmse": _mean(b.pos_rmse for b in batches),
                "heading_rmse_deg": math.degrees(_mean(b.heading_rmse for b in batches)),
                "landmark_rmse": _mean(b.landmark_rmse for b in batches),
                "landmark_median": _mean(b.landmark_median for b in batches),
                "converged": sum(b.converged for b in batches),
                "runtime_s": _mean(b.runtime_s for b in batches),
            },
            "runs": s["filters"],
        }
    return report


def default_initializers() -> tuple[str, ...]:
    return tuple(NAMES)
