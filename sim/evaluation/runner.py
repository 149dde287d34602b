"""One simulated run through one filter (and through the batch smoother), reduced to metrics.

Everything a report needs is computed here from the run's truth: the filters never see it.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from service.estimator.angles import wrap
from service.estimator.filter import EkfSlam, FilterConfig
from service.estimator.initializers import make_initializer
from service.estimator.sequencer import Sequencer

from ..simulate import SimRun

POSE = [0, 3, 4]
POS = [3, 4]
#: chi-square(2) at 99.73 % (3 sigma): a final landmark beyond this is an outlier.
OUTLIER_NEES = 11.829


def filter_config_for(run: SimRun, **overrides) -> FilterConfig:
    """The filter tuned to the simulated sensors: the true noise levels, nothing tuned down."""
    imu, cam = run.scenario.imu, run.scenario.camera
    cfg = FilterConfig(
        imu_density=(imu.gyro_density, imu.accel_density, imu.accel_density),
        sigma_bearing=cam.sigma,
    )
    return replace(cfg, **overrides)


@dataclass
class FilterTrace:
    """The filter's vehicle estimate at every frame time, and what it did."""

    name: str
    t: np.ndarray  # (F,)
    x: np.ndarray  # (F, 5)
    P: np.ndarray  # (F, 5, 5)
    landmarks: dict[int, tuple[np.ndarray, np.ndarray]]
    init_log: list
    counters: dict
    init_counters: dict
    nis: np.ndarray  # NIS of every landmark bearing (fused or not)
    runtime_s: float
    pending: int = 0


def run_filter(run: SimRun, initializer: str, init_params: dict | None = None, **config) -> FilterTrace:
    init = make_initializer(initializer, **(init_params or {}))
    filt = EkfSlam(filter_config_for(run, **config), init, t0=0.0)
    seq = Sequencer(filt)
    xs, Ps, ts, nis = [], [], [], []
    start = time.perf_counter()
    for e in run.events():
        for res in seq.add(e):
            xs.append(filt.state.x[:5].copy())
            Ps.append(filt.state.P_vehicle.copy())
            ts.append(res.t)
            nis += [s.nis for s in res.statuses if s.kind == "landmark"]
    runtime = time.perf_counter() - start
    return FilterTrace(
        name=initializer,
        t=np.array(ts),
        x=np.array(xs),
        P=np.array(Ps),
        landmarks=filt.landmark_estimates(),
        init_log=list(filt.init_log),
        counters=dict(filt.counters),
        init_counters=dict(filt.initializer.counters),
        nis=np.array(nis),
        runtime_s=runtime,
        pending=len(filt.pending()),
    )


def vehicle_errors(run: SimRun, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Errors ``x - truth`` at the frame times, heading wrapped."""
    truth = run.frame_truth
    idx = np.searchsorted(np.array([f.t for f in run.frames]), t)
    err = x - truth[idx]
    err[:, 0] = wrap(err[:, 0])
    return err


def _nees(err: np.ndarray, P: np.ndarray, idx) -> np.ndarray:
    e = err[:, idx]
    S = P[:, idx][:, :, idx]
    return np.einsum("ki,ki->k", e, np.linalg.solve(S, e[..., None])[..., 0])


@dataclass
class RunMetrics:
    """Metrics of one filter on one run; the time series are on the frame times."""

    name: str
    t: np.ndarray
    err: np.ndarray  # (F, 5) estimate - truth, heading wrapped
    est_xy: np.ndarray  # (F, 2) estimated position
    pos_err: np.ndarray
    heading_err: np.ndarray
    nees_pose: np.ndarray  # [psi, x, y], 3 dof
    nees_pos: np.ndarray  # [x, y], 2 dof
    sigma: np.ndarray  # (F, 3) standard deviations of psi, x, y
    pos_rmse: float
    heading_rmse: float
    final_pos_err: float
    landmark_rmse: float
    landmarks_initialized: int
    outliers: int
    init_err: np.ndarray  # per initialized landmark, at the end of its initialization
    init_err_pair: np.ndarray  # the same, from the selected pair alone
    init_parallax: np.ndarray  # rad
    time_to_init: np.ndarray  # s from first sighting
    sightings_to_init: np.ndarray
    mean_nis: float
    rejected: int
    fused: int
    runtime_s: float
    landmark_errors: dict[int, float] = field(default_factory=dict)
    landmarks: dict = field(default_factory=dict)
    init_counters: dict = field(default_factory=dict)


def metrics(run: SimRun, tr: FilterTrace) -> RunMetrics:
    err = vehicle_errors(run, tr.t, tr.x)
    pos_err = np.hypot(err[:, 3], err[:, 4])
    lm_err, outliers = {}, 0
    for lid, (m, C) in tr.landmarks.items():
        e = m - run.landmarks[lid]
        lm_err[lid] = float(np.hypot(*e))
        outliers += int(e @ np.linalg.solve(C, e) > OUTLIER_NEES)
    log = tr.init_log
    truth = run.landmarks
    return RunMetrics(
        name=tr.name,
        t=tr.t,
        err=err,
        est_xy=tr.x[:, 3:5],
        pos_err=pos_err,
        heading_err=err[:, 0],
        nees_pose=_nees(err, tr.P, POSE),
        nees_pos=_nees(err, tr.P, POS),
        sigma=np.sqrt(np.stack([tr.P[:, i, i] for i in POSE], axis=1)),
        pos_rmse=float(np.sqrt(np.mean(pos_err**2))),
        heading_rmse=float(np.sqrt(np.mean(err[:, 0] ** 2))),
        final_pos_err=float(pos_err[-1]),
        landmark_rmse=float(np.sqrt(np.mean(np.square(list(lm_err.values()))))) if lm_err else math.nan,
        landmarks_initialized=len(tr.landmarks),
        outliers=outliers,
        init_err=np.array([np.hypot(*(r.point - truth[r.source_id])) for r in log]),
        init_err_pair=np.array([np.hypot(*(r.point_from_pair - truth[r.source_id])) for r in log]),
        init_parallax=np.array([abs(r.parallax) for r in log]),
        time_to_init=np.array([r.t - r.first_t for r in log]),
        sightings_to_init=np.array([r.sightings for r in log]),
        mean_nis=float(np.mean(tr.nis)) if tr.nis.size else math.nan,
        rejected=sum(v for k, v in tr.counters.items() if k.startswith("rejected")),
        fused=tr.counters.get("fused", 0),
        runtime_s=tr.runtime_s,
        landmark_errors=lm_err,
        landmarks={k: (m.tolist(), C.tolist()) for k, (m, C) in tr.landmarks.items()},
        init_counters=tr.init_counters,
    )


@dataclass
class BatchMetrics:
    pos_rmse: float
    heading_rmse: float
    landmark_rmse: float
    landmark_median: float
    landmark_errors: dict[int, float]
    converged: bool
    iterations: int
    runtime_s: float


def run_batch(run: SimRun, initial: FilterTrace) -> BatchMetrics:
    """The smoothing solution on the same data, started from a filter's estimate."""
    from service.estimator.smoother import smooth

    cfg = filter_config_for(run)
    start = time.perf_counter()
    x0 = np.array(cfg.x0)
    res = smooth(
        run.imu,
        run.frames,
        t0=0.0,
        x0=x0,
        P0=np.diag(np.square(cfg.P0_sigma)),
        imu_density=np.array(cfg.imu_density),
        sigma_bearing=cfg.sigma_bearing,
        initial_states=np.vstack([x0, initial.x]),
        initial_landmarks={k: m for k, (m, _) in initial.landmarks.items()},
        max_iterations=100,
    )
    runtime = time.perf_counter() - start
    err = vehicle_errors(run, res.times[1:], res.states[1:])
    pos_err = np.hypot(err[:, 3], err[:, 4])
    lm_err = {lid: float(np.hypot(*(p - run.landmarks[lid]))) for lid, p in res.landmarks.items()}
    return BatchMetrics(
        pos_rmse=float(np.sqrt(np.mean(pos_err**2))),
        heading_rmse=float(np.sqrt(np.mean(err[:, 0] ** 2))),
        landmark_rmse=float(np.sqrt(np.mean(np.square(list(lm_err.values()))))) if lm_err else math.nan,
        landmark_median=float(np.median(list(lm_err.values()))) if lm_err else math.nan,
        landmark_errors=lm_err,
        converged=bool(res.converged),
        iterations=int(res.iterations),
        runtime_s=runtime,
    )


def split_variant(variant: str) -> tuple[str, str]:
    """``"constrained"`` -> (constrained, fej); ``"constrained@standard"`` -> (.., standard)."""
    name, _, mode = variant.partition("@")
    return name, mode or "fej"


def evaluate_run(scenario, seed: int, initializers, batch: bool = True, keep_series: bool = True):
    """All filters (and the batch optimum) on one simulated run: ``(metrics by variant, batch)``.

    A variant is an initializer name, with ``@standard`` for textbook Jacobians (FEJ otherwise).
    """
    from ..simulate import simulate

    run = simulate(scenario, seed)
    traces = {}
    for variant in initializers:
        name, mode = split_variant(variant)
        traces[variant] = run_filter(run, name, jacobians=mode)
    out = {name: metrics(run, tr) for name, tr in traces.items()}
    batch_metrics = None
    if batch:
        start_from = traces.get("constrained") or next(iter(traces.values()))  # a good start
        batch_metrics = run_batch(run, start_from)
    if not keep_series:
        for m in out.values():
            m.landmarks = {}
    return out, batch_metrics
