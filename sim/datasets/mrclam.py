"""The UTIAS MR.CLAM data set (Leung, Halpern, Barfoot, Liu, IJRR 2011): real odometry and real
camera bearings through the filter, scored against the surveyed landmark positions.

Reads the files as distributed (``Barcodes.dat``, ``Landmark_Groundtruth.dat``,
``RobotN_Odometry.dat``, ``RobotN_Measurement.dat``); see docs/real-data.md. Odometry is the
motion input (``service/estimator/odometry.py``), the camera is fixed and looks forward (pan 0),
bearings only unless ``with_range``. The map lives in the robot's starting frame; the score
comes after the best rigid 2-D alignment onto the survey.

Parsing rejects a bad line with a message naming ``file:line`` and counts it by reason; a file
with no usable line, or a missing one, is an error.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from service.estimator.bearing_update import BearingUpdate
from service.estimator.filter import EkfSlam, FilterConfig, TimeError
from service.estimator.initializers import make_initializer
from service.estimator.initializers.delayed import DelayedParams
from service.estimator.odometry import OdometryMotion
from service.estimator.state import StateError
from service.samples import BearingFrame, OdometrySample

#: Subjects 1-5 are robots; their barcodes are other robots, not landmarks.
ROBOT_SUBJECTS = range(1, 6)
N_LANDMARKS = 15
#: Measurements this close in time come from one camera frame (the files stamp a frame's
#: sightings equal or 1 ms apart).
FRAME_WINDOW = 0.0025  # s
#: Data set 1's survey (subjects 11 and 17) as distributed: these two entries are swapped
#: relative to what every robot observes (docs/real-data.md#the-survey). Identified by value.
DATASET1_SWAP = {11: (3.15071999, 2.38294871), 17: (0.03596156, -2.84396626)}

#: Noise estimated from the data, the mean of robots 1 and 2
#: (docs/real-data.md#noise-and-calibration-from-the-data): the bearing standard deviation (the
#: white-noise equivalent of the correlated errors), the range's, and the odometry densities
#: (forward speed m/s/sqrt(Hz), yaw rate rad/s/sqrt(Hz), lateral slip m/s/sqrt(Hz)).
SIGMA_BEARING = 0.02
SIGMA_RANGE = 0.13
ODOMETRY_DENSITY = (0.056, 0.063, 0.01)
#: The odometry calibration, true = scale x commanded (forward speed, yaw rate): a property of
#: each robot (its motors), estimated per robot from its own range-bearing run; a robot not
#: calibrated here gets the mean.
ODOMETRY_SCALE = {1: (0.94, 0.92), 2: (0.96, 0.78)}
ODOMETRY_SCALE_MEAN = (0.95, 0.85)
#: The longest motion interval predicted in one step; longer gaps (the files have up to ~1 s)
#: are split so the command is held over them.
MAX_STEP = 0.5


#: Initializer thresholds at this data set's scale (a room: ranges of 0.3-10 m, a slow robot
#: whose landmarks leave the fixed camera's view for tens of seconds); the defaults suit the
#: simulator's tens of metres.
INITIALIZER_PARAMS = {
    "inverse-depth": {"rho0": 0.3, "sigma_rho": 0.3},
    "delayed": {"r_min": 0.3, "r_max": 10.0, "lost_timeout": 20.0, "max_wait": 60.0,
                "rel_sigma_max": 0.1, "rel_sigma_max_forced": 0.15},
}


def initializer_params(name: str, early: str = "none", unpaired: str = DelayedParams.unpaired) -> dict:
    """The thresholds of ``name``; a delayed one with inverse-depth features (``early``,
    ``unpaired``) gets the features' too."""
    if name == "inverse-depth":
        return dict(INITIALIZER_PARAMS["inverse-depth"])
    out = dict(INITIALIZER_PARAMS["delayed"], unpaired=unpaired)
    if DelayedParams(early=early, unpaired=unpaired).uses_features:
        out.update(INITIALIZER_PARAMS["inverse-depth"], early=early)
    return out


class DatasetError(ValueError):
    """A data set that cannot be used (missing file, nothing parsable); the message says where."""


@dataclass
class Table:
    rows: np.ndarray  # (n, columns)
    lines: np.ndarray  # source line number of each row
    rejected: Counter = field(default_factory=Counter)  # reason -> count
    messages: list[str] = field(default_factory=list)  # the first few, "file:line: reason"


MAX_MESSAGES = 20


def parse_table(lines, columns: int, source: str) -> Table:
    """Whitespace-separated numbers, ``#`` comments; each bad line rejected, counted, named."""
    rows, nums, t = [], [], Table(np.zeros((0, columns)), np.zeros(0, dtype=int))

    def reject(no, reason, detail):
        t.rejected[reason] += 1
        if len(t.messages) < MAX_MESSAGES:
            t.messages.append(f"{source}:{no}: {detail}")

    for no, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        parts = text.split()
        if len(parts) != columns:
            reject(no, "columns", f"expected {columns} columns, got {len(parts)}")
            continue
        try:
            values = [float(p) for p in parts]
        except ValueError:
            reject(no, "not_a_number", f"not a number in {text!r}")
            continue
        if not all(math.isfinite(v) for v in values):
            reject(no, "not_finite", f"non-finite value in {text!r}")
            continue
        rows.append(values)
        nums.append(no)
    if rows:
        t.rows, t.lines = np.array(rows), np.array(nums)
    return t


def _read(path: Path, columns: int) -> Table:
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    with open(path, encoding="utf-8", errors="replace") as f:
        t = parse_table(f, columns, str(path))
    if len(t.rows) == 0:
        raise DatasetError(f"{path}: no usable line ({dict(t.rejected) or 'empty'})")
    return t


def _time_ordered(t: Table, source: str) -> Table:
    """Drop (and count) rows whose time goes backwards."""
    keep = np.ones(len(t.rows), dtype=bool)
    last = -math.inf
    for i, ti in enumerate(t.rows[:, 0]):
        if ti < last:
            keep[i] = False
            t.rejected["time_backwards"] += 1
            if len(t.messages) < MAX_MESSAGES:
                t.messages.append(f"{source}:{t.lines[i]}: time {ti} before {last}")
        else:
            last = ti
    t.rows, t.lines = t.rows[keep], t.lines[keep]
    return t


@dataclass
class Dataset:
    robot: int
    barcodes: dict[int, int]  # barcode -> subject
    survey: dict[int, np.ndarray]  # subject -> [x, y], None if no groundtruth file
    odometry: np.ndarray  # (n, 3): t, v, w
    measurements: np.ndarray  # (m, 4): t, subject, range, bearing (landmark subjects only)
    counters: Counter = field(default_factory=Counter)
    messages: list[str] = field(default_factory=list)
    survey_note: str = ""


def load(directory, robot: int) -> Dataset:
    d = Path(directory)
    counters: Counter = Counter()
    messages: list[str] = []

    def take(name, table):
        for k, v in table.rejected.items():
            counters[f"{name}_{k}"] += v
        messages.extend(table.messages)
        return table

    bc = take("barcodes", _read(d / "Barcodes.dat", 2))
    barcodes = {int(b): int(s) for s, b in bc.rows}
    survey = None
    note = ""
    if (d / "Landmark_Groundtruth.dat").is_file():
        gt = take("survey", _read(d / "Landmark_Groundtruth.dat", 5))
        survey = {int(r[0]): r[1:3].copy() for r in gt.rows}
        if all(s in survey and np.allclose(survey[s], xy, atol=1e-6) for s, xy in DATASET1_SWAP.items()):
            survey[11], survey[17] = survey[17], survey[11]
            note = "data set 1's survey: subjects 11 and 17 swapped back (docs/real-data.md#the-survey)"
    odo = take("odometry", _time_ordered(_read(d / f"Robot{robot}_Odometry.dat", 3), f"Robot{robot}_Odometry.dat"))
    meas = take("measurement", _time_ordered(_read(d / f"Robot{robot}_Measurement.dat", 4),
                                             f"Robot{robot}_Measurement.dat"))
    keep = []
    for row in meas.rows:
        barcode = int(row[1])
        subject = barcodes.get(barcode)
        if row[1] != barcode or subject is None:
            counters["measurement_unknown_barcode"] += 1
        elif subject in ROBOT_SUBJECTS:
            counters["measurement_other_robot"] += 1
        elif not (row[2] > 0.0 and abs(row[3]) <= math.pi):
            counters["measurement_out_of_range"] += 1
        else:
            keep.append([row[0], subject, row[2], row[3]])
    return Dataset(robot, barcodes, survey, odo.rows, np.array(keep).reshape(-1, 4), counters, messages, note)


def frames(meas: np.ndarray, with_range: bool, counters: Counter) -> list[BearingFrame]:
    """Group sightings into camera frames (equal or ~1 ms apart); a subject seen twice in one
    frame keeps its first sighting (counted)."""
    out: list[BearingFrame] = []
    i, n = 0, len(meas)
    while i < n:
        j = i + 1
        while j < n and meas[j, 0] - meas[i, 0] <= FRAME_WINDOW:
            j += 1
        obs, ranges, seen = [], [], set()
        for t, subject, r, z in meas[i:j]:
            s = int(subject)
            if s in seen:
                counters["measurement_duplicate_in_frame"] += 1
                continue
            seen.add(s)
            obs.append((s, float(z)))
            ranges.append((s, float(r)))
        out.append(BearingFrame(float(meas[i, 0]), 0.0, tuple(obs), None, tuple(ranges) if with_range else ()))
        i = j
    return out


# --- running ---------------------------------------------------------------------------------
@dataclass
class RunConfig:
    initializer: str = "constrained"
    with_range: bool = False
    sigma_bearing: float = SIGMA_BEARING
    sigma_range: float = SIGMA_RANGE
    odometry_density: tuple[float, float, float] = ODOMETRY_DENSITY
    odometry_scale: tuple[float, float] | None = None  # None: ODOMETRY_SCALE of the robot
    jacobians: str = "fej"
    duration: float | None = None  # s of data from the first odometry record, None = all
    #: s: fuse the ranges during the first this many seconds only (a diagnostic: the map's
    #: first landmarks and the heading anchored by ranges, bearings only afterwards).
    range_for: float | None = None
    initializer_params: dict | None = None  # None: INITIALIZER_PARAMS for the initializer
    early: str = "none"  # a delayed initializer's early features (initializer.early)
    unpaired: str = DelayedParams.unpaired  # and what its candidates decided without a pair become (initializer.unpaired)


@dataclass
class RunResult:
    filt: EkfSlam
    trajectory: np.ndarray  # (k, 4): t, x, y, psi at each frame
    statuses: list  # every MeasurementStatus
    counters: Counter


def scale_of(ds: Dataset, rc: RunConfig) -> tuple[float, float]:
    return tuple(rc.odometry_scale or ODOMETRY_SCALE.get(ds.robot, ODOMETRY_SCALE_MEAN))


def run(ds: Dataset, rc: RunConfig, progress=None) -> RunResult:
    cfg = FilterConfig(
        sigma_bearing=rc.sigma_bearing,
        jacobians=rc.jacobians,
        max_dt=MAX_STEP,
        # The robot's starting frame is the map's frame: it starts at the origin, known.
        P0_sigma=(1e-4, 1e-3, 1e-3, 1e-4, 1e-4),
    )
    params = initializer_params(rc.initializer, rc.early, rc.unpaired) if rc.initializer_params is None else rc.initializer_params
    init = make_initializer(rc.initializer, **params)
    filt = EkfSlam(cfg, init, motion=OdometryMotion(rc.odometry_density, scale_of(ds, rc)),
                   updates=[BearingUpdate(rc.sigma_range)])
    counters: Counter = Counter(ds.counters)
    odo = ds.odometry
    t0 = float(odo[0, 0])
    t_stop = math.inf if rc.duration is None else t0 + rc.duration
    meas = ds.measurements[(ds.measurements[:, 0] >= t0) & (ds.measurements[:, 0] <= min(t_stop, odo[-1, 0]))]
    counters["measurement_outside_odometry"] += int(len(ds.measurements) - len(meas))
    fr = frames(meas, rc.with_range or rc.range_for is not None, counters)
    if rc.range_for is not None and not rc.with_range:
        fr = [f if f.t <= t0 + rc.range_for else replace(f, ranges=()) for f in fr]
    filt.t = t0
    traj, statuses = [], []
    k = 0
    # A command holds from its time to the next record's: as a sample it ends at the next time.
    for i in range(len(odo) - 1):
        t_end = float(odo[i + 1, 0])
        if t_end > t_stop:
            break
        sample = OdometrySample(t_end, float(odo[i, 1]), float(odo[i, 2]))
        while k < len(fr) and fr[k].t <= t_end:
            _step(filt, sample, fr[k].t, counters)
            try:
                statuses += filt.update(fr[k]).statuses
            except StateError:
                counters["frame_rolled_back"] += 1
            xv = filt.vehicle
            traj.append([filt.t, xv[3], xv[4], xv[0]])
            k += 1
        _step(filt, sample, t_end, counters)
        if progress is not None and i % 5000 == 0:
            progress(i / len(odo))
    counters.update({f"filter_{k_}": v for k_, v in filt.counters.items()})
    counters.update({f"initializer_{k_}": v for k_, v in filt.initializer.counters.items()})
    return RunResult(filt, np.array(traj).reshape(-1, 4), statuses, counters)


def _step(filt: EkfSlam, sample: OdometrySample, t_end: float, counters: Counter) -> None:
    """Predict to ``t_end`` in steps of at most MAX_STEP (a gap holds the last command)."""
    while t_end - filt.t > MAX_STEP:
        counters["odometry_gap_split"] += 1
        filt.predict(replace(sample, t=filt.t + MAX_STEP))
    try:
        filt.predict(sample, t_end=t_end)
    except TimeError:
        counters["odometry_time_error"] += 1


# --- scoring ---------------------------------------------------------------------------------
def align_rigid(src: np.ndarray, dst: np.ndarray):
    """The rotation ``R`` and translation ``t`` minimizing ``sum |R src_i + t - dst_i|^2``
    (Kabsch/Umeyama without scale; a reflection is never allowed)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or len(src) < 2:
        raise ValueError("alignment needs two (n, 2) arrays with n >= 2")
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    C = (dst - md).T @ (src - ms)
    U, _, Vt = np.linalg.svd(C)
    D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    return R, md - R @ ms


def score(landmarks: dict[int, tuple[np.ndarray, np.ndarray]], survey: dict[int, np.ndarray],
          statuses=()) -> dict:
    """Map error after the best rigid alignment, landmarks mapped, and the innovation
    statistics (NIS) of the bearings of mapped landmarks."""
    ids = sorted(s for s in landmarks if s in survey)
    out: dict = {"mapped": len(ids), "of": N_LANDMARKS, "unsurveyed": len(landmarks) - len(ids)}
    if len(ids) >= 2:
        est = np.array([landmarks[s][0] for s in ids])
        ref = np.array([survey[s] for s in ids])
        R, t = align_rigid(est, ref)
        err = est @ R.T + t - ref
        e = np.hypot(err[:, 0], err[:, 1])
        nees = [float(d @ np.linalg.solve(R @ landmarks[s][1] @ R.T, d)) for s, d in zip(ids, err)]
        out.update(
            rmse=float(np.sqrt(np.mean(e**2))),
            median=float(np.median(e)),
            max=float(e.max()),
            errors={int(s): float(x) for s, x in zip(ids, e)},
            map_nees=float(np.mean(nees)),  # 2 if consistent (alignment takes a little off)
            rotation=float(math.atan2(R[1, 0], R[0, 0])),
            translation=[float(t[0]), float(t[1])],
        )
    out["nis"] = nis_stats(statuses)
    return out


def nis_stats(statuses) -> dict:
    """NIS of the mapped landmarks' measurements: mean (1 if consistent), the share inside the
    95% chi-square(1) bound (0.95 if consistent), and the share rejected by the gate."""
    nis = [s.nis for s in statuses if s.kind in ("landmark", "range") and math.isfinite(s.nis)]
    if not nis:
        return {"count": 0}
    a = np.array(nis)
    bound = float(chi2.ppf(0.95, 1))
    return {
        "count": int(a.size),
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "within_95": float(np.mean(a <= bound)),
        "gated": float(np.mean([not s.fused for s in statuses if s.kind in ("landmark", "range")])),
    }


def features_at_end(filt: EkfSlam) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The inverse-depth features the linearity test has not yet converted, as points with their
    first-order covariance. They are not in the map (the score counts converted landmarks only);
    they are reported beside it, since they are estimates in the state, fused like the rest."""
    out = {}
    for p in filt.pending():
        if p.feature and not p.final and p.point is not None and np.all(np.isfinite(p.cov)):
            out[p.source_id] = (p.point.copy(), p.cov.copy())
    return out


def map_at_end(filt: EkfSlam) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The map as the service publishes it (``EkfSlam.map_estimates``): the landmarks, and the
    features held as such for life as points."""
    return {lid: (m.copy(), C.copy()) for lid, (m, C) in filt.map_estimates()[0].items()}


def _rows(lms) -> list:
    return [[int(s), float(m[0]), float(m[1]), float(P[0, 0]), float(P[0, 1]), float(P[1, 1])]
            for s, (m, P) in sorted(lms.items())]


def result_json(ds: Dataset, rc: RunConfig, rr: RunResult) -> dict:
    lms = map_at_end(rr.filt)
    features = features_at_end(rr.filt)
    out = {
        "landmarks": _rows(lms),
        "inverse_depth_at_end": _rows(features),
        "frame": "the robot's starting frame (x forward, y left, origin at its start); covariance in m^2",
        "robot": ds.robot,
        "initializer": rc.initializer + ("" if rc.early == "none" else f"+early={rc.early}")
        + ("" if rc.unpaired == DelayedParams.unpaired else f"+unpaired={rc.unpaired}"),
        "with_range": rc.with_range,
        "noise": {"sigma_bearing": rc.sigma_bearing, "sigma_range": rc.sigma_range,
                  "odometry_density": list(rc.odometry_density), "odometry_scale": list(scale_of(ds, rc))},
        "duration": float(ds.odometry[-1, 0] - ds.odometry[0, 0]) if rc.duration is None else rc.duration,
        "trajectory": rr.trajectory[:: max(1, len(rr.trajectory) // 2000)].round(4).tolist(),
        "counters": dict(sorted(rr.counters.items())),
        "rejected_lines": ds.messages,
    }
    if ds.survey is not None:
        out["score"] = score(lms, ds.survey, rr.statuses)
        if features:
            sc = score({**lms, **features}, ds.survey)
            out["score"]["with_features_at_end"] = {k: sc[k] for k in ("mapped", "rmse", "median", "max") if k in sc}
        out["survey_note"] = ds.survey_note
    return out


def format_score(res: dict) -> str:
    s = res.get("score")
    head = f"robot {res['robot']} {res['initializer']}{' +range' if res['with_range'] else ''}:"
    if s is None:
        return f"{head} {len(res['landmarks'])} landmarks mapped (no survey to score against)"
    if "rmse" not in s:
        return f"{head} {s['mapped']}/{s['of']} landmarks mapped: too few to align"
    nis = s["nis"]
    return (f"{head} mapped {s['mapped']}/{s['of']}, map RMSE {s['rmse']:.3f} m, median {s['median']:.3f} m, "
            f"max {s['max']:.3f} m, map NEES {s['map_nees']:.2f}; NIS mean {nis.get('mean', float('nan')):.2f}, "
            f"within 95% {nis.get('within_95', float('nan')):.2f}, gated {nis.get('gated', float('nan')):.3f}"
            + ("" if "with_features_at_end" not in s else
               " (with the inverse-depth features left at the end: {mapped}/15, RMSE {rmse:.3f} m, median {median:.3f} m)"
               .format(**s["with_features_at_end"])))


# --- noise from the data ---------------------------------------------------------------------
#: What ``estimate_noise`` varies, and the factors it tries around the current value (the
#: odometry scale factors: the values it tries).
NOISE_KEYS = ("scale_v", "scale_w", "sigma_bearing", "sigma_range", "density_v", "density_w")
NOISE_STEPS = (0.5, 0.7, 1.0, 1.4, 2.0)
SCALE_STEPS = (0.72, 0.76, 0.8, 0.84, 0.88, 0.9, 0.92, 0.94, 0.96, 1.0)


def innovation_nll(statuses) -> float:
    """Negative log-likelihood of the mapped landmarks' innovations, ``sum(log S + nu^2 / S) / 2``
    per row (gated rows included: a filter that gates its way out of trouble is penalized)."""
    return float(sum(0.5 * (math.log(s.innovation_variance) + s.nis) for s in statuses
                     if s.kind in ("landmark", "range") and math.isfinite(s.nis)))


def _get(rc: RunConfig, key: str) -> float:
    if key.startswith("density"):
        return rc.odometry_density["vw".index(key[-1])]
    if key.startswith("scale"):
        return rc.odometry_scale["vw".index(key[-1])]
    return getattr(rc, key)


def _with(rc: RunConfig, key: str, value: float) -> RunConfig:
    for prefix, name in (("density", "odometry_density"), ("scale", "odometry_scale")):
        if key.startswith(prefix):
            v = list(getattr(rc, name))
            v["vw".index(key[-1])] = value
            return replace(rc, **{name: tuple(v)})
    return replace(rc, **{key: value})


def estimate_noise(ds: Dataset, start: RunConfig, passes: int = 1, log=print) -> tuple[RunConfig, list]:
    """Maximum likelihood of the innovations of the range-bearing filter (no survey and no
    ground truth: the robot's own odometry, bearings and ranges), by coordinate search over
    ``NOISE_KEYS``: the odometry scale factors, then the noise. The lateral slip density stays
    at its small default (it only keeps the vehicle block positive definite)."""
    best = replace(start, with_range=True, odometry_scale=scale_of(ds, start))
    cache: dict = {}
    history = []

    def nll(rc):
        k = tuple(_get(rc, key) for key in NOISE_KEYS)
        if k not in cache:
            cache[k] = innovation_nll(run(ds, rc).statuses)
            history.append({**dict(zip(NOISE_KEYS, k)), "nll": cache[k]})
            log(f"  {history[-1]}")
        return cache[k]

    for _ in range(passes):
        for key in NOISE_KEYS:
            values = SCALE_STEPS if key.startswith("scale") else [_get(best, key) * f for f in NOISE_STEPS]
            best = min((_with(best, key, v) for v in values), key=nll)
    return best, history


def innovation_correlation(statuses, kind: str = "landmark", max_gap: float = 0.5) -> float:
    """Correlation of consecutive normalized innovations of the same landmark (sightings at most
    ``max_gap`` apart): 0 for white measurement noise."""
    last: dict = {}
    a, b = [], []
    for s in statuses:
        if s.kind != kind or not math.isfinite(s.nis):
            continue
        e = s.innovation / math.sqrt(s.innovation_variance)
        prev = last.get(s.source_id)
        if prev is not None and s.t - prev[0] <= max_gap:
            a.append(prev[1])
            b.append(e)
        last[s.source_id] = (s.t, e)
    return float(np.corrcoef(a, b)[0, 1]) if len(a) > 2 else float("nan")


def white_equivalent(sigma: float, rho: float) -> float:
    """The white-noise sigma that carries the information of AR(1) noise with lag-one
    correlation ``rho``: the variance of a mean of many correlated samples is
    ``sigma^2 (1 + rho) / (1 - rho)`` per sample."""
    rho = min(max(rho, 0.0), 0.95)
    return sigma * math.sqrt((1.0 + rho) / (1.0 - rho))
