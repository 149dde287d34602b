"""One simulated run through one filter (and through the batch smoother), reduced to metrics.

Everything a report needs is computed here from the run's truth: the filters never see it.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.stats import chi2

from service.estimator.angles import wrap
from service.estimator import body_velocity, odometry, range_update
from service.estimator.bearing_update import BearingUpdate
from service.estimator.body_velocity import BodyVelocityUpdate
from service.estimator.filter import EkfSlam, FilterConfig
from service.estimator.odometry import OdometryMotion
from service.samples import BearingFrame
from service.estimator.initializers import make_initializer
from service.estimator.sequencer import Sequencer

from ..simulate import SimRun

POSE = [0, 3, 4]
POS = [3, 4]
#: A final landmark is an outlier when its NEES (2 dof) exceeds chi-square(2) at the two-sided
#: 3-sigma probability of a 1-D Gaussian, P(|N(0,1)| < 3) = 99.73%: 11.83. A consistent filter
#: then has NOMINAL_OUTLIER_RATE = 0.27% of its landmarks beyond it. (A Mahalanobis distance
#: above 3 in 2-D, NEES > 9, would instead be exceeded by exp(-4.5) = 1.11%.)
NOMINAL_OUTLIER_RATE = float(chi2.sf(9.0, 1))  # P(|N(0,1)| > 3)
OUTLIER_NEES = float(chi2.isf(NOMINAL_OUTLIER_RATE, 2))
#: A landmark re-seen after this long unseen closes a loop (the route came back to it).
REVISIT_GAP = 60.0  # s
#: Default spacing of the causal optimum's prefix solves (s of data).
CAUSAL_SPACING = 10.0


def filter_config_for(run: SimRun, **overrides) -> FilterConfig:
    """The filter tuned to the simulated sensors: the true noise levels, nothing tuned down."""
    imu, cam = run.scenario.imu, run.scenario.camera
    cfg = FilterConfig(
        imu_density=(imu.gyro_density, imu.accel_density, imu.accel_density),
        sigma_bearing=cam.sigma,
    )
    return replace(cfg, **overrides)


def models_for(run: SimRun) -> dict:
    """The filter's motion and update models for the scenario's sensors, at their true noise:
    the IMU or wheel odometry drives it, the camera's bearings (with their ranges, if any) and
    wheel odometry beside an IMU are fused."""
    sc = run.scenario
    odo = sc.odometry
    bearings = BearingUpdate(sc.camera.range_sigma if sc.camera.range_sigma > 0 else range_update.SIGMA_RANGE)
    if sc.motion == "odometry":
        motion = OdometryMotion((odo.speed_density, odo.yaw_rate_density, odometry.DEFAULT_DENSITY[2]))
        return {"motion": motion, "updates": [bearings]}
    updates: list = [bearings]
    if run.odometry:
        # The body velocity's noise over one odometry interval, and a vehicle that does not slip.
        sigma = odo.speed_density * math.sqrt(odo.rate_hz)
        updates.append(BodyVelocityUpdate(sigma, body_velocity.SIGMA_LATERAL))
    return {"updates": updates}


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
    #: Inverse depth: the features still unconverted at the end, as Cartesian points with their
    #: linearized covariance (a feature at or behind infinity has none: counted in ``features_unplaced``).
    features: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    features_unplaced: int = 0


def run_filter(run: SimRun, initializer: str, init_params: dict | None = None, **config) -> FilterTrace:
    init = make_initializer(initializer, **(init_params or {}))
    filt = EkfSlam(filter_config_for(run, **config), init, t0=0.0, **models_for(run))
    return trace_filter(run, filt, initializer)


def trace_filter(run: SimRun, filt: EkfSlam, name: str) -> FilterTrace:
    """Feed ``run`` to ``filt`` in time order and trace it at the camera's frames."""
    seq = Sequencer(filt)
    xs, Ps, ts, nis = [], [], [], []
    start = time.perf_counter()
    for e in run.events():
        for res in seq.add(e):
            if not isinstance(res.sample, BearingFrame):
                continue  # the trace is taken at the camera's frames (the metrics' times)
            xs.append(filt.state.x[:5].copy())
            Ps.append(filt.state.P_vehicle.copy())
            ts.append(res.t)
            nis += [s.nis for s in res.statuses if s.kind == "landmark"]
    runtime = time.perf_counter() - start
    features, features_unplaced = {}, 0
    for p in filt.pending():
        if p.feature:
            if p.point is None:
                features_unplaced += 1
            else:
                features[p.source_id] = (np.asarray(p.point, dtype=float), np.asarray(p.cov, dtype=float))
    return FilterTrace(
        name=name,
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
        features=features,
        features_unplaced=features_unplaced,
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
    landmark_rmse: float  # over the placed landmarks (see ``score_landmarks``)
    landmarks_initialized: int  # entered the map
    landmarks_scored: int  # the map plus, for inverse depth, its unconverted features
    landmarks_unplaced: int  # scored but without the parallax to be placed (left out of the RMSE)
    landmark_sq_sum: float  # sum of squared errors of the placed landmarks, for pooled figures
    outliers: int  # scored landmarks beyond OUTLIER_NEES
    features_started: int  # candidates started (inverse depth: features created)
    init_err: np.ndarray  # per initialized landmark, at the end of its initialization
    init_err_pair: np.ndarray  # the same, from the selected pair alone
    init_parallax: np.ndarray  # rad
    time_to_init: np.ndarray  # s from first sighting
    sightings_to_init: np.ndarray
    mean_nis: float
    rejected: int
    fused: int
    runtime_s: float
    landmark_errors: dict[int, float] = field(default_factory=dict)  # placed landmarks only
    landmark_nees: dict[int, float] = field(default_factory=dict)  # every scored landmark with a covariance
    landmarks: dict = field(default_factory=dict)
    init_counters: dict = field(default_factory=dict)
    #: Position RMSE at the causal optimum's prefix ends (its solved ones): "all", "lap2", "closure".
    causal: dict = field(default_factory=dict)


def sightings_by_landmark(run: SimRun) -> dict[int, np.ndarray]:
    """Frame indices at which each landmark was seen."""
    seen: dict[int, list[int]] = {}
    for j, f in enumerate(run.frames):
        for lid, _ in f.obs:
            seen.setdefault(lid, []).append(j)
    return {lid: np.array(js) for lid, js in seen.items()}


def score_landmarks(run: SimRun, est_xy: np.ndarray, landmarks: dict, seen: dict, sigma: float):
    """Errors, NEES outliers and placement of estimated landmarks ``{id: (mean, cov)}``.

    The smoother's rule applies: a landmark whose rays, from the estimated positions that saw it to
    its estimated point, spread over too little parallax (``smoother.placeable``) cannot be placed;
    it is counted, and left out of the errors. The NEES test covers every landmark handed over.
    Returns ``(errors of the placed, NEES of each, unplaced)``.
    """
    from service.estimator.smoother import placeable, solved_parallax

    errors, nees, unplaced = {}, {}, 0
    for lid, (m, C) in landmarks.items():
        e = np.asarray(m) - run.landmarks[lid]
        nees[lid] = landmark_nees(e, C)
        if placeable(solved_parallax(est_xy[seen[lid]], m), sigma):
            errors[lid] = float(np.hypot(*e))
        else:
            unplaced += 1
    return errors, nees, unplaced


def landmark_nees(error: np.ndarray, cov: np.ndarray) -> float:
    return float(error @ np.linalg.solve(cov, error))


def count_outliers(nees: dict[int, float]) -> int:
    return sum(q > OUTLIER_NEES for q in nees.values())


def _rms(values) -> float:
    v = np.asarray(list(values), dtype=float)
    return float(np.sqrt(np.mean(v**2))) if v.size else math.nan


def metrics(run: SimRun, tr: FilterTrace, seen: dict | None = None) -> RunMetrics:
    err = vehicle_errors(run, tr.t, tr.x)
    pos_err = np.hypot(err[:, 3], err[:, 4])
    seen = sightings_by_landmark(run) if seen is None else seen
    scored = {**tr.landmarks, **tr.features}
    lm_err, lm_nees, unplaced = score_landmarks(run, tr.x[:, 3:5], scored, seen, run.scenario.camera.sigma)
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
        pos_rmse=_rms(pos_err),
        heading_rmse=_rms(err[:, 0]),
        final_pos_err=float(pos_err[-1]),
        landmark_rmse=_rms(lm_err.values()),
        landmarks_initialized=len(tr.landmarks),
        landmarks_scored=len(scored) + tr.features_unplaced,
        landmarks_unplaced=unplaced + tr.features_unplaced,
        landmark_sq_sum=float(np.sum(np.square(list(lm_err.values())))),
        outliers=count_outliers(lm_nees),
        features_started=tr.init_counters.get("started", 0),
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
        landmark_nees=lm_nees,
        landmarks={k: (m.tolist(), C.tolist()) for k, (m, C) in tr.landmarks.items()},
        init_counters=tr.init_counters,
    )


def run_phases(run: SimRun) -> dict[str, float | None]:
    """When lap 2 starts and when the first loop closes (None if never).

    Lap 2 starts when the vehicle reaches the last waypoint of lap 1 (as ``trajectory.drive``
    steps through the route). A loop closes at the first frame that sees a landmark unseen for
    ``REVISIT_GAP`` seconds: the route has come back to it.
    """
    from ..world import load_world

    sc = run.scenario
    lap2 = None
    if sc.laps >= 2:
        wp = load_world(sc.world).waypoints[: sc.waypoints_limit]
        target, r = 0, sc.vehicle.waypoint_radius
        for t, x, y in zip(run.truth_t.tolist(), run.truth_x[:, 3].tolist(), run.truth_x[:, 4].tolist()):
            while target < len(wp) and math.hypot(wp[target][0] - x, wp[target][1] - y) < r:
                target += 1
            if target == len(wp):
                lap2 = t
                break
    closure, last = None, {}
    for f in run.frames:
        for lid, _ in f.obs:
            if lid in last and f.t - last[lid] >= REVISIT_GAP:
                closure = f.t
                break
            last[lid] = f.t
        if closure is not None:
            break
    return {"lap2": lap2, "closure": closure}


@dataclass
class BatchMetrics:
    """The full smoother and the causal optimum on one run."""

    pos_rmse: float
    heading_rmse: float
    landmark_rmse: float  # over its placed landmarks
    landmark_median: float
    landmark_errors: dict[int, float]
    converged: bool
    ok: bool  # converged with a plausible chi-square: only then does the run count
    failure: str
    chi2_dof: float
    unplaced: int
    iterations: int
    runtime_s: float
    start: str = "filter"  # which start gave the kept solution
    #: NEES of every solved landmark (placed or not) under its marginal covariance at the solution
    #: (``smoother.landmark_covariances``): the outlier test a filter's map gets, on the best estimate.
    landmark_nees: dict[int, float] = field(default_factory=dict)
    #: Causal optimum: position RMSE at its solved prefix ends ("all", "lap2", "closure"), and
    #: how its solves went.
    causal: dict = field(default_factory=dict)


def run_batch(run: SimRun, initial: FilterTrace, alternative=None) -> BatchMetrics:
    """The smoothing solution on the same data, started from a filter's estimate. ``alternative``
    (a ``SmootherResult`` on the whole run, e.g. the causal optimum's last prefix) is kept
    instead when its cost is lower: both minimize the same function."""
    from service.estimator.smoother import smooth

    start = time.perf_counter()
    x0 = np.array(filter_config_for(run).x0)
    res = smooth(
        run.imu,
        run.frames,
        **_smoother_args(run),
        initial_states=np.vstack([x0, initial.x]),
        initial_landmarks={k: m for k, (m, _) in initial.landmarks.items()},
        max_iterations=100,
        covariances=True,
    )
    runtime = time.perf_counter() - start
    start_kept = "filter"
    if alternative is not None and alternative.cost < res.cost:
        res, start_kept = alternative, "causal optimum's last prefix"
    err = vehicle_errors(run, res.times[1:], res.states[1:])
    pos_err = np.hypot(err[:, 3], err[:, 4])
    lm_err = {lid: float(np.hypot(*(p - run.landmarks[lid]))) for lid, p in res.landmarks.items()}
    solved = {**res.landmarks, **res.unplaced_points}
    nees = {lid: landmark_nees(solved[lid] - run.landmarks[lid], C) for lid, C in res.landmark_covariances.items()}
    return BatchMetrics(
        pos_rmse=_rms(pos_err),
        heading_rmse=_rms(err[:, 0]),
        landmark_rmse=_rms(lm_err.values()),
        landmark_median=float(np.median(list(lm_err.values()))) if lm_err else math.nan,
        landmark_errors=lm_err,
        converged=bool(res.converged),
        ok=bool(res.ok),
        failure=res.failure,
        chi2_dof=res.cost / max(res.dof, 1),
        unplaced=len(res.unplaced),
        iterations=int(res.iterations),
        runtime_s=runtime,
        start=start_kept,
        landmark_nees=nees,
    )


def _smoother_args(run: SimRun) -> dict:
    cfg = filter_config_for(run)
    return dict(
        t0=0.0,
        x0=np.array(cfg.x0),
        P0=np.diag(np.square(cfg.P0_sigma)),
        imu_density=np.array(cfg.imu_density),
        sigma_bearing=cfg.sigma_bearing,
    )


def prefix_ends(run: SimRun, spacing: float) -> np.ndarray:
    """Frame counts of the prefixes: one every ``spacing`` seconds of data, and the whole run."""
    ft = np.array([f.t for f in run.frames])
    ends = np.searchsorted(ft, np.arange(spacing, ft[-1], spacing), side="right")
    return np.unique(np.concatenate([ends[ends >= 2], [len(ft)]]))


def _phase_masks(t: np.ndarray, phases: dict) -> dict[str, np.ndarray]:
    masks = {"all": np.ones(len(t), bool)}
    for name, start in phases.items():
        masks[name] = t >= start if start is not None else np.zeros(len(t), bool)
    return masks


def run_causal(run: SimRun, fallback: FilterTrace, spacing: float, phases: dict):
    """The causal optimum: smoothing on prefixes every ``spacing`` s, read at each prefix's end.

    Returns ``(summary, ends, solved, masks, last)``: its position RMSE over the solved prefix ends
    (overall and per phase), the prefix ends, which of them solved plausibly (the others are left
    out of every comparison with it), the phase masks, and the last prefix's whole solution.
    """
    from service.estimator.smoother import smooth_prefixes

    ends = prefix_ends(run, spacing)
    x0 = np.array(filter_config_for(run).x0)
    start = time.perf_counter()
    sols = smooth_prefixes(run.imu, run.frames, ends, **_smoother_args(run),
                           fallback_states=np.vstack([x0, fallback.x]), max_iterations=50, covariances=True)
    runtime = time.perf_counter() - start
    t = np.array([s.t for s in sols])
    err = vehicle_errors(run, t, np.array([s.state for s in sols]))
    pos_err = np.hypot(err[:, 3], err[:, 4])
    solved = np.array([s.ok for s in sols])
    masks = _phase_masks(t, phases)
    summary = {name: _rms(pos_err[m & solved]) for name, m in masks.items()}
    summary.update(
        spacing_s=spacing,
        solves=len(sols),
        failed=int(np.count_nonzero(~solved)),
        failures=sorted({s.failure for s in sols if not s.ok}),
        fallback_kept=sum(s.start == "fallback" for s in sols),
        runtime_s=runtime,
        **{f"{name}_t": start_t for name, start_t in phases.items()},
    )
    return summary, ends, solved, masks, sols[-1].result


def split_variant(variant: str) -> tuple[str, str, dict]:
    """``"constrained"`` -> (constrained, fej, {}); ``"constrained@standard"`` -> (.., standard, {});
    ``"constrained+early=inverse-depth"`` -> (constrained, fej, {"early": "inverse-depth"}):
    initializer parameters as ``+key=value`` (numbers where they parse as one)."""
    head, _, mode = variant.partition("@")
    name, *items = head.split("+")
    return name, mode or "fej", _key_values(items, f"variant {variant!r}", "+", float)


def split_mode(mode: str) -> tuple[str, dict]:
    """A variant's filter part: ``"fej"`` -> (fej, {}); ``"oc&iterations=4"`` -> (oc,
    {"iterations": 4}): filter configuration keys as ``&key=value`` (Python literals)."""
    import ast

    jacobians, *items = mode.split("&")
    return jacobians, _key_values(items, f"filter variant {mode!r}", "&", ast.literal_eval)


def _key_values(items: list[str], what: str, sep: str, parse) -> dict:
    """``key=value`` items as a dict, each value parsed where it parses, else kept as text."""
    out: dict = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ValueError(f"{what}: expected {sep}key=value, got {item!r}")
        try:
            out[key] = parse(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def evaluate_run(scenario, seed: int, initializers, batch: bool = True, keep_series: bool = True,
                 causal_spacing: float | None = CAUSAL_SPACING):
    """All filters (and the references) on one simulated run: ``(metrics by variant, batch)``.

    A variant is an initializer name, with ``@standard`` for textbook Jacobians (FEJ otherwise).
    With ``batch``, the full smoother runs, and the causal optimum too unless ``causal_spacing``
    is None; each filter's position RMSE is then also taken at the causal optimum's prefix ends.
    """
    from ..simulate import simulate

    run = simulate(scenario, seed)
    traces = {}
    for variant in initializers:
        name, mode, params = split_variant(variant)
        jacobians, overrides = split_mode(mode)
        traces[variant] = run_filter(run, name, params, jacobians=jacobians, **overrides)
    seen = sightings_by_landmark(run)
    out = {name: metrics(run, tr, seen) for name, tr in traces.items()}
    batch_metrics = None
    # The smoother solves the IMU-and-bearings problem: with another motion input or other
    # measurements it would not be this filter's problem, so there is no yardstick then.
    sc = run.scenario
    if sc.motion != "imu" or run.odometry or sc.camera.range_sigma > 0:
        batch = False
    if batch:
        start_from = traces.get("constrained") or next(iter(traces.values()))  # a good start
        causal = None
        if causal_spacing:
            causal = run_causal(run, start_from, causal_spacing, run_phases(run))
        batch_metrics = run_batch(run, start_from, causal[-1] if causal else None)
        if causal:
            summary, ends, solved, masks, _ = causal
            batch_metrics.causal = summary
            t_end = np.array([run.frames[k - 1].t for k in ends])
            for m in out.values():
                # The filter's estimate after the prefix's last frame.
                idx = np.minimum(np.searchsorted(m.t, t_end - 1e-9), len(m.t) - 1)
                m.causal = {name: _rms(m.pos_err[idx][mask & solved]) for name, mask in masks.items()}
    if not keep_series:
        for m in out.values():
            m.landmarks = {}
    return out, batch_metrics
