"""Bearing-only EKF-SLAM: the state, a propagator, the updater and an initializer wired together.

No I/O, no clocks: the filter is driven with samples in time order (see ``sequencer``). Every
public entry validates its input before it changes anything, and is a transaction: a prediction
or frame that fails, raises, or leaves the state unhealthy is rolled back, so the state is never
half-updated (``StateError`` says why).
"""
from __future__ import annotations

import copy
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..samples import BearingFrame, SampleError
from . import bearing, iterated, observability, relinearize
from .angles import wrap, wrap_float
from .bearing_update import BearingUpdate
from .initializers.base import InitRecord, Initializer, Pending
from .measurement import MotionModel, UpdateModel
from .propagator import ImuMotion
from .state import State, StateError
from .state_helper import InitializerPort
from .updater import MeasurementStatus, Row, fuse, fuse_block
from .vehicle import N_VEHICLE, POSE

#: Frame time and filter time must agree to this (s): the sequencer predicts to the frame time.
TIME_TOLERANCE = 1e-9


#: The filter's linearization choices (``FilterConfig.jacobians``).
JACOBIANS = ("fej", "standard", "oc")


@dataclass(frozen=True)
class _Seen:
    """A frame's own sighting of a landmark it committed (as a stored ``Sighting`` is)."""

    t: float
    z: float


def _candidates(initializer) -> dict:
    """A delayed initializer's candidates (source id -> ``Candidate``): their stored sightings."""
    return getattr(initializer, "candidates", {})


def check_relinearizable(imu_motion: bool, initializer) -> None:
    """What ``relinearize_every`` needs (``ValueError`` otherwise): the IMU as the motion input
    (the batch problem's factors) and a delayed initializer without inverse-depth features.
    Other measurements are registered freely: the first one fused stops the re-solves."""
    if not imu_motion:
        raise ValueError("relinearize_every: needs the IMU as the motion input")
    if not hasattr(initializer, "candidates") or getattr(initializer, "feature_params", None) is not None:
        raise ValueError("relinearize_every: needs a delayed initializer without inverse-depth features "
                         "(initializer.early and initializer.unpaired)")


class TimeError(ValueError):
    """A sample is older than the filter's time or its interval is unusable."""


#: What a numerical fault inside an update can raise; each is turned into a rollback.
NUMERICAL_ERRORS = (ArithmeticError, ValueError, np.linalg.LinAlgError, StateError)


@dataclass
class FilterConfig:
    imu_density: tuple[float, float, float] = (0.002, 0.01, 0.01)  # rad/s/sqrt(Hz), m/s^2/sqrt(Hz) x2
    sigma_bearing: float = math.radians(1.0)  # rad, used when a frame has no sigma
    gate: float = 6.63  # NIS gate per bearing: chi-square(1) at 99%
    max_landmarks: int = 1000
    max_clones: int = 96  # pose clones held by a delayed initializer at once
    max_dt: float = 0.5  # s, the longest IMU interval the filter will integrate in one step
    x0: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)  # [psi rad, vx m/s, vy m/s, x m, y m]
    P0_sigma: tuple[float, ...] = (math.radians(0.1), 0.01, 0.01, 0.01, 0.01)  # same units
    #: "fej": first-estimates Jacobians (landmarks and clones at their first estimate, the
    #: vehicle at its prior), which keep the unobservable global heading unobservable;
    #: "standard": every Jacobian at the latest estimate, the textbook EKF; "oc":
    #: observability-constrained, bearing Jacobians at the latest estimate with their component
    #: along the unobservable directions (taken at the first estimates) removed
    #: (``observability``), the rest as with "fej".
    jacobians: str = "fej"
    #: Re-linearizations of a frame's mean (``iterated``: the Gauss-Newton solution of the
    #: frame's bearings) when its EKF step is far from linear; 0: the plain EKF step.
    iterations: int = 0
    #: Bearing sigmas: a frame is iterated when the first re-linearized step moves a predicted
    #: bearing by more than this.
    iteration_threshold: float = 0.3
    #: Every this many frames, re-solve the filter's information so far as a batch and reset the
    #: state from it (``relinearize``: every measurement re-linearized at the current estimate,
    #: as the causal optimum does); 0: never, the plain EKF. A prototype: its cost grows with
    #: the run (docs/estimator.md, "Re-linearizing the past").
    relinearize_every: int = 0
    #: Bound the re-solves (``relinearize.solve_window``): each covers only the last this many
    #: frames (a multiple of ``relinearize_every``), with the filter's state at the window's
    #: start (mean and covariance) as its prior, and what is older is dropped; 0: the whole past.
    relinearize_window: int = 0
    #: The bearings a re-solve uses (``relinearize.BEARINGS``): "fused", the filter's own.
    relinearize_bearings: str = "fused"
    #: A mapped landmark's bearing from the vehicle gets the bearing's second-order term
    #: (``bearing.second_order_variance``) in its variance: a loop closing after a long drift,
    #: or a landmark passed at a few metres, is then not fused as if it were linear (the
    #: features' later bearings have it by ``initializer.ray_feature_rows``). False: the plain
    #: EKF's first-order variance.
    second_order_bearings: bool = True
    #: Degrees; 0: off (the default). A bearing whose landmark (or ray feature) alone spreads its
    #: prediction past this (``Z_l P_ll Z_l^T``) is not fused, status reason "nonlinear"
    #: (``bearing.linear_enough``; with ``second_order_bearings``). 45 takes the simulated
    #: scenarios' outliers down (webmap 5 -> 1, densemap_range15 43 -> 16 in 300 runs) but
    #: MR.CLAM robot 1's map from 0.24 to 3.6 m (docs/estimator.md): off until that is understood.
    max_landmark_spread: float = 0.0

    def validate(self) -> None:
        def positive(name, seq):
            a = np.asarray(seq, dtype=float)
            if not (np.all(np.isfinite(a)) and np.all(a > 0)):
                raise ValueError(f"{name}: must be finite and > 0, got {seq}")

        positive("imu_density", self.imu_density)
        positive("sigma_bearing", [self.sigma_bearing])
        positive("gate", [self.gate])
        positive("max_dt", [self.max_dt])
        if not 1e-4 <= self.max_dt <= 10.0:
            raise ValueError(f"max_dt: must be in [1e-4, 10] s, got {self.max_dt}")
        positive("P0_sigma", self.P0_sigma)
        if len(self.imu_density) != 3 or len(self.x0) != 5 or len(self.P0_sigma) != 5:
            raise ValueError("imu_density needs 3 values, x0 and P0_sigma 5")
        if not np.all(np.isfinite(self.x0)):
            raise ValueError("x0: must be finite")
        if self.jacobians not in JACOBIANS:
            raise ValueError(f"jacobians: must be one of {', '.join(JACOBIANS)}, got {self.jacobians!r}")
        if not (isinstance(self.iterations, int) and 0 <= self.iterations <= 50):
            raise ValueError(f"iterations: must be an integer in [0, 50], got {self.iterations!r}")
        positive("iteration_threshold", [self.iteration_threshold])
        if not (isinstance(self.relinearize_every, int) and not isinstance(self.relinearize_every, bool)
                and self.relinearize_every >= 0):
            raise ValueError(f"relinearize_every: must be an integer >= 0, got {self.relinearize_every!r}")
        if not (isinstance(self.relinearize_window, int) and not isinstance(self.relinearize_window, bool)
                and self.relinearize_window >= 0):
            raise ValueError(f"relinearize_window: must be an integer >= 0, got {self.relinearize_window!r}")
        if self.relinearize_window and not (self.relinearize_every
                                            and self.relinearize_window % self.relinearize_every == 0):
            raise ValueError(f"relinearize_window: must be a multiple of relinearize_every "
                             f"({self.relinearize_every}), got {self.relinearize_window}")
        if self.relinearize_bearings not in relinearize.BEARINGS:
            raise ValueError(f"relinearize_bearings: must be one of {', '.join(relinearize.BEARINGS)}, "
                             f"got {self.relinearize_bearings!r}")
        if int(self.max_landmarks) < 1 or int(self.max_clones) < 0:
            raise ValueError("max_landmarks must be >= 1 and max_clones >= 0")
        if not isinstance(self.second_order_bearings, bool):
            raise ValueError(f"second_order_bearings: must be true or false, got {self.second_order_bearings!r}")
        if not (isinstance(self.max_landmark_spread, (int, float)) and not isinstance(self.max_landmark_spread, bool)
                and 0.0 <= self.max_landmark_spread <= 180.0):
            raise ValueError(f"max_landmark_spread: must be in [0, 180] degrees (0: off), got {self.max_landmark_spread!r}")

    @property
    def max_dim(self) -> int:
        # Landmarks (2 each; an inverse-depth feature takes 4 until converted) plus clones (3 each).
        return N_VEHICLE + 4 * int(self.max_landmarks) + 3 * int(self.max_clones)


@dataclass
class FrameResult:
    t: float
    statuses: list[MeasurementStatus] = field(default_factory=list)
    sample: Any = None  # the measurement fused (a camera frame: its pan and bearings are drawn)


class EkfSlam:
    """``motion``: the propagation input (default the IMU); ``updates``: the update models, one
    per sample type (default camera bearings). See ``measurement``."""

    def __init__(self, config: FilterConfig, initializer: Initializer, t0: float | None = None,
                 motion: MotionModel | None = None, updates: list[UpdateModel] | None = None):
        config.validate()
        self.config = config
        self.state = State(config.max_dim, config.x0, np.diag(np.square(config.P0_sigma)))
        self.motion: MotionModel = motion if motion is not None else ImuMotion(config.imu_density)
        self.updates: dict[type, UpdateModel] = {
            m.sample_type: m for m in (updates if updates is not None else [BearingUpdate()])}
        self.initializer = initializer
        self.port = InitializerPort(self)  # all the initializer sees of the filter
        self.t = None if t0 is None else float(t0)
        self.landmarks: dict[int, tuple] = {}  # source id -> state key
        self.init_log: list[InitRecord] = []
        self.counters: Counter[str] = Counter()
        # "oc" linearizes like FEJ (prior, first estimates) except for the bearing Jacobians.
        self.fej = config.jacobians in ("fej", "oc")
        self.oc = config.jacobians == "oc"
        self._prior_xv: np.ndarray | None = None  # vehicle before the last update (FEJ)
        self.history: relinearize.History | None = None
        if config.relinearize_every:
            check_relinearizable(isinstance(self.motion, ImuMotion), initializer)
            self.history = relinearize.History(config.relinearize_window // config.relinearize_every)

    # --- prediction ----------------------------------------------------------------------------
    def predict(self, sample: Any, t_end: float | None = None) -> None:
        """Predict from ``self.t`` to ``t_end`` (default ``sample.t``) with the motion input's
        values. The first sample only starts the clock when no ``t0`` was given."""
        if not isinstance(sample, self.motion.sample_type):
            raise SampleError(f"expected a {self.motion.sample_type.__name__}, got {type(sample).__name__}")
        t_end = sample.t if t_end is None else float(t_end)
        if not math.isfinite(t_end) or t_end > sample.t + TIME_TOLERANCE:
            raise TimeError(f"cannot predict past the sample's time {sample.t} (asked {t_end})")
        if self.t is None:
            self.t = t_end
            return
        dt = t_end - self.t
        if dt < -TIME_TOLERANCE:
            raise TimeError(f"time went backwards: sample at {t_end}, filter at {self.t}")
        if dt <= TIME_TOLERANCE:
            return
        if dt > self.config.max_dt * (1.0 + 1e-9):  # bridged steps may round a hair above
            raise TimeError(f"motion interval {dt:.3f} s exceeds max_dt {self.config.max_dt} s")
        self._anchor_window()
        st = self.state
        xv0, Pvv0, phi0 = st.x[:N_VEHICLE].copy(), st.P_vehicle.copy(), st._phi
        try:
            xv_next, X_x, Q = self.motion.propagate(st.x[:N_VEHICLE], sample, dt, self._prior_xv)
            st.propagate_vehicle(xv_next, X_x, Q)
            ok = bool(np.all(np.isfinite(st.x[:N_VEHICLE])) and np.all(np.isfinite(st.P_vehicle)))
        except NUMERICAL_ERRORS:
            ok = False
        if not ok:
            st.x[:N_VEHICLE] = xv0
            st.P_vehicle[...] = Pvv0
            st._phi = phi0
            self.counters["predict_rolled_back"] += 1
            raise StateError(f"prediction over {dt:.3f} s with inputs {sample} is not finite: rolled back")
        self._prior_xv = None
        if self.history is not None:
            self.history.motion(self.t, sample)
        self.t = t_end

    # --- update --------------------------------------------------------------------------------
    def update(self, sample: Any) -> FrameResult:
        """Fuse one measurement (a camera frame, ...) taken at the filter's current time, all or
        nothing, with the update model of its type."""
        model = self.updates.get(type(sample))
        if model is None:
            raise SampleError(f"no update model for a {type(sample).__name__}")
        if self.t is None or abs(sample.t - self.t) > TIME_TOLERANCE:
            raise TimeError(f"{type(sample).__name__} at {sample.t} but the filter is at {self.t}: predict to it first")
        self._anchor_window()
        # A model that declares it never changes the map (no landmarks, no initializer: a
        # velocity measurement at 50 Hz) spares the rollback point a copy of the initializer.
        saved = self._save(with_state=False, with_map=getattr(model, "changes_map", True))
        self.state.begin()
        try:
            if self.fej and self._prior_xv is None:
                self._prior_xv = self.state.x[:N_VEHICLE].copy()
            result = FrameResult(sample.t, model.update(self, sample), sample)
            self.state.check_health()
        except NUMERICAL_ERRORS as e:
            self.state.rollback()
            self._restore(saved)
            self.counters["frames_rolled_back"] += 1
            raise StateError(f"{type(sample).__name__} at {sample.t} rolled back: {e}") from None
        except BaseException:
            # Not a numerical fault (a bug): still never leave the state half-updated.
            self.state.rollback()
            self._restore(saved)
            raise
        self.state.commit()
        self.counters["frames"] += 1
        if self.history is not None:
            if isinstance(sample, BearingFrame):
                self._record(sample, result, saved)
            else:  # a measurement the batch problem does not hold: stop re-solving, say so
                self.history = None
                self.counters["relinearize_off"] += 1
        return result

    # --- re-linearizing the past (relinearize_every) ------------------------------------------
    def _record(self, frame: BearingFrame, result: FrameResult, saved) -> None:
        """Keep what the frame gave the filter, and re-solve every ``relinearize_every`` frames."""
        assert self.history is not None and self.t is not None
        t = self.t
        obs = dict(frame.obs)
        if frame.ranges:
            self.history = None  # a range is not in the batch problem: stop re-solving, say so
            self.counters["relinearize_off"] += 1
            return
        used = {s.source_id: obs[s.source_id] for s in result.statuses if s.kind == "landmark" and s.fused}
        rejected = {s.source_id: obs[s.source_id] for s in result.statuses if s.kind == "landmark" and not s.fused}
        before, candidates = saved[2], _candidates(saved[1])
        committed = {}
        for lid in self.landmarks.keys() - before.keys():
            sightings = list(candidates[lid].stored) if lid in candidates else []
            if lid in obs:
                sightings.append(_Seen(t, obs[lid]))
            committed[lid] = sightings
        # A candidate gone without a landmark whose rows were fused was marginalized into the poses.
        marginalized_rows = {s.source_id for s in result.statuses if s.kind == "stored" and s.fused}
        marginalized = {lid: list(c.stored) for lid, c in candidates.items()
                        if lid in marginalized_rows and lid not in self.landmarks and lid not in _candidates(self.initializer)}
        sigma = self.config.sigma_bearing if frame.sigma is None else frame.sigma
        try:
            self.history.frame(t, frame.pan, sigma, used, committed, self.state.x[:N_VEHICLE], obs, rejected,
                               marginalized)
        except relinearize.RelinearizeError:
            self.history = None
            self.counters["relinearize_off"] += 1
            return
        if len(self.history.frames) % self.config.relinearize_every == 0:
            self.relinearize()

    def _clone_times(self) -> dict:
        return {s.clone: s.t for c in _candidates(self.initializer).values() for s in c.stored if s.clone is not None}

    def _anchor(self) -> relinearize.Anchor:
        """The state as it is: where a window of bounded re-solves may start."""
        st = self.state
        assert self.t is not None
        return relinearize.Anchor(self.t, st.x.copy(), st.P, {k: st.block(k) for k in st.keys()},
                                  dict(self.landmarks), self._clone_times())

    def _anchor_window(self) -> None:
        """Bounded re-solves start their first window at the filter's first step."""
        h = self.history
        if h is not None and h.window_solves and not h.anchors and self.t is not None:
            h.advance(self._anchor())

    def relinearize(self) -> bool:
        """Replace the state by the batch solution of the filter's information so far
        (``relinearize.solve``), or of its last window (``relinearize.solve_window``); on any
        failure the state is kept as it was. Returns whether it was replaced."""
        if self.history is None or self.t is None:
            return False
        st = self.state
        clone_times = self._clone_times()
        blocks = {k: st.block(k) for k in st.keys()}
        snap = st.snapshot()
        h = self.history
        try:
            if h.window_solves:
                sol = relinearize.solve_window(h, self.t, st.x.copy(), blocks, self.landmarks, clone_times,
                                               imu_density=np.array(self.config.imu_density),
                                               sigma_bearing=self.config.sigma_bearing,
                                               bearings=self.config.relinearize_bearings)
            else:
                sol = relinearize.solve(h, self.t, st.x.copy(), blocks, self.landmarks, clone_times,
                                        x0=np.array(self.config.x0), P0=np.diag(np.square(self.config.P0_sigma)),
                                        imu_density=np.array(self.config.imu_density),
                                        sigma_bearing=self.config.sigma_bearing,
                                        bearings=self.config.relinearize_bearings)
            st.load(sol.x, sol.P, blocks, sol.first, None)
            st.check_health()
        except (relinearize.RelinearizeError, *NUMERICAL_ERRORS):
            st.restore(snap)
            self.counters["relinearize_failed"] += 1
            if h.window_solves:  # the EKF's state starts the next window: the history stays bounded
                h.advance(self._anchor())
            return False
        for f, x in zip(h.frames, sol.states):
            f.x = x
        if h.window_solves:
            h.advance(relinearize.Anchor(self.t, sol.x.copy(), sol.P, blocks, dict(self.landmarks), clone_times))
        self._prior_xv = None
        self.counters["relinearized"] += 1
        return True

    def _save(self, with_state: bool = True, reuse=None, with_map: bool = True):
        """What an update changes; the state itself only if ``with_state`` (a frame uses the
        state's own transaction instead of a copy of the covariance), the initializer only if
        ``with_map``."""
        return (self.state.snapshot(reuse) if with_state else None,
                copy.deepcopy(self.initializer) if with_map else self.initializer,
                dict(self.landmarks), len(self.init_log),
                None if self._prior_xv is None else self._prior_xv.copy(), Counter(self.counters))

    def _restore(self, saved) -> None:
        snap, initializer, landmarks, n_log, prior, counters = saved
        if snap is not None:
            self.state.restore(snap)
        self.initializer = initializer
        self.landmarks = landmarks
        del self.init_log[n_log:]
        self._prior_xv = prior
        self.counters = counters

    def snapshot(self, reuse=None):
        """Everything an update changes, to go back to with ``restore`` (a known-good point).
        ``reuse``: an older snapshot whose storage is overwritten (it is invalid afterwards)."""
        return (self.t, self._save(reuse=None if reuse is None else reuse[1][0]))

    def restore(self, snap) -> None:
        self.t, saved = snap[0], snap[1]
        if self.history is not None:  # the history is not part of a snapshot: stop re-solving
            self.history = None
            self.counters["relinearize_off"] += 1
        # The counters are a history of what happened, not state: they survive a restore.
        self._restore((saved[0], copy.deepcopy(saved[1]), dict(saved[2]), saved[3], saved[4], self.counters))

    def reanchor(self, t: float, sigmas) -> None:
        """Continue on a new clock at ``t`` after an outage or a clock jump: the vehicle's
        covariance grows by ``sigmas`` (independent, per vehicle state), the map and every
        correlation are kept, and the candidates' times move with the clock."""
        t = float(t)
        if not math.isfinite(t):
            raise TimeError(f"cannot re-anchor at t={t}")
        s = np.asarray(sigmas, dtype=float)
        if s.shape != (N_VEHICLE,) or not np.all(np.isfinite(s)) or np.any(s < 0):
            raise ValueError(f"re-anchor sigmas must be {N_VEHICLE} finite values >= 0")
        if self.t is not None:
            self.initializer.shift_time(t - self.t)
        if self.history is not None:  # the batch problem has one clock
            self.history = None
            self.counters["relinearize_off"] += 1
        self.state.inflate_vehicle(s)
        self._prior_xv = None
        self.t = t
        self.counters["reanchored"] += 1

    def bearing_row(self, source_id, kind, z, pan, R, clone_key, lm_key) -> Row:
        """The linearized bearing of landmark ``lm_key`` seen from the vehicle (``clone_key``
        None) or from a pose clone. The innovation is at the latest estimate; with FEJ the
        Jacobian is at the first estimates (the prior for the vehicle); with "oc" at the latest
        estimate, constrained to be blind to the world's rotation about the first estimates."""
        st = self.state
        pose_idx, pose, pose_lin = self._bearing_pose(clone_key)
        lm_off = st.block(lm_key).offset
        lm = st.mean(lm_key)
        z_hat = bearing.predict(pose, lm, pan, jacobians=False)
        lm_lin = st.first_estimate(lm_key) if self.fej else lm
        if self.oc:
            _, Z_pose, Z_l = bearing.predict(pose, lm, pan)
            Z_pose, Z_l = (a[0] for a in observability.constrain(Z_pose, Z_l, pose_lin, lm_lin))
        else:
            _, Z_pose, Z_l = bearing.predict(pose_lin, lm_lin, pan)
        idx = np.array([*pose_idx, lm_off, lm_off + 1])
        return Row(source_id, kind, idx, np.concatenate([Z_pose, Z_l]), wrap_float(z - z_hat), R)

    def bearing_at(self, z, pan, clone_key, point):
        """A bearing from the vehicle (``clone_key`` None) or a clone to ``point``, a landmark
        not yet in the state that will be appended with ``point`` as its first estimate: the
        pose's state indices, ``Z_pose`` and ``Z_l`` at the linearization point ``bearing_row``
        will use for it (with FEJ the pose's first estimate or prior, and ``point``), and the
        innovation at the latest pose."""
        pose_idx, pose, pose_lin = self._bearing_pose(clone_key)
        if self.oc:
            z_hat, Z_pose, Z_l = bearing.predict(pose, point, pan)
            Z_pose, Z_l = (a[0] for a in observability.constrain(Z_pose, Z_l, pose_lin, point))
        else:
            z_hat = bearing.predict(pose, point, pan, jacobians=False)
            _, Z_pose, Z_l = bearing.predict(pose_lin, point, pan)
        return np.array(pose_idx), Z_pose, Z_l, wrap(z - z_hat)

    def _bearing_pose(self, clone_key):
        """Indices, latest estimate and linearization point of the pose a bearing is seen from."""
        st = self.state
        if clone_key is None:
            pose = st.x[list(POSE)]
            return POSE, pose, self._prior_xv[list(POSE)] if self.fej and self._prior_xv is not None else pose
        o = st.block(clone_key).offset
        pose = st.mean(clone_key)
        return (o, o + 1, o + 2), pose, st.first_estimate(clone_key) if self.fej else pose

    def bearing_rows(self, source_id, kind, zs, pans, Rs, clone_keys, lm_key) -> list[Row]:
        """``bearing_row`` of each ``(zs[i], pans[i], Rs[i], clone_keys[i])`` against the one
        landmark ``lm_key``, built in one set of numpy calls (a stored candidate's sightings
        against its new landmark); the same rows, bit for bit."""
        k = len(zs)
        if k == 0:
            return []
        st = self.state
        lm_off = st.block(lm_key).offset
        lm = st.x[lm_off : lm_off + 2]
        pose_idx, Z_pose, Z_l, innovations = self._bearings(zs, pans, clone_keys, lm,
                                                            st.first_estimate(lm_key) if self.fej else lm)
        idx = np.empty((k, 5), dtype=np.intp)
        idx[:, :3] = pose_idx
        idx[:, 3:] = (lm_off, lm_off + 1)
        H = np.concatenate([Z_pose, Z_l], axis=1)
        nu = innovations.tolist()
        return [Row(source_id, kind, idx[i], H[i], nu[i], Rs[i]) for i in range(k)]

    def bearings_at(self, zs, pans, clone_keys, point):
        """``bearing_at`` of several sightings of one ``point`` at once, stacked: pose indices
        (k, 3), ``Z_pose`` (k, 3), ``Z_l`` (k, 2) and innovations (k,); the same values, bit for
        bit."""
        point = np.asarray(point, dtype=float)
        return self._bearings(zs, pans, clone_keys, point, point)

    def _bearings(self, zs, pans, clone_keys, lm, lm_lin):
        """The batched linearization behind ``bearing_rows`` and ``bearings_at``: bearings of the
        point ``lm`` (linearized at ``lm_lin``) from the vehicle or clones, as ``_bearing_pose``
        and ``bearing_row`` make them one at a time."""
        k = len(zs)
        st = self.state
        x = st.x
        vehicle_lin = (self._prior_xv if self.fej and self._prior_xv is not None else x)[list(POSE)]
        idx_list: list[tuple[int, int, int]] = []
        lin_list = []
        for c in clone_keys:
            if c is None:
                idx_list.append(POSE)
                lin_list.append(vehicle_lin)
            else:
                o = st.block(c).offset
                idx_list.append((o, o + 1, o + 2))
                lin_list.append(st.first_estimate(c) if self.fej else x[o : o + 3])
        pose_idx = np.array(idx_list, dtype=np.intp).reshape(k, 3)
        pans = np.asarray(pans, dtype=float)
        poses = x[pose_idx]
        # The one point as a (1, 2) row: it broadcasts against the poses (np.broadcast_to's
        # call cost more than the arithmetic).
        lm_row, lm_lin_row = np.reshape(lm, (1, 2)), np.reshape(lm_lin, (1, 2))
        z_hat = bearing.predict_many(poses, lm_row, pans, jacobians=False)
        pose_lin = np.array(lin_list).reshape(k, 3)
        if self.oc:
            Z_pose, Z_l = bearing.jacobians_many(poses, lm_row)
            Z_pose, Z_l = observability.constrain(Z_pose, Z_l, pose_lin, np.broadcast_to(lm_lin, (k, 2)))
        else:
            Z_pose, Z_l = bearing.jacobians_many(pose_lin, lm_lin_row)
        return pose_idx, Z_pose, Z_l, wrap(np.asarray(zs, dtype=float) - z_hat)

    def vehicle_linearization_point(self) -> np.ndarray:
        """Where an update model linearizes the vehicle: its prior (the estimate before this
        update's first correction) with FEJ, else the latest estimate. A copy."""
        src = self._prior_xv if self.fej and self._prior_xv is not None else self.state.x
        return src[:N_VEHICLE].copy()

    def pose_first_estimate(self) -> np.ndarray:
        """The vehicle pose a new clone should keep as its first estimate."""
        src = self._prior_xv if self.fej and self._prior_xv is not None else self.state.x
        return src[list(POSE)].copy()

    def fuse(self, rows: list[Row], iterate: bool = False) -> list[MeasurementStatus]:
        """Gate and fuse ``rows`` at once. ``iterate``: the rows are bearings of mapped landmarks
        (and ranges), whose mean may be iterated (``FilterConfig.iterations``)."""
        refine = self._refine if iterate and self.config.iterations > 0 else None
        return self._counted(fuse(self.state, rows, self.config.gate, math.nan if self.t is None else self.t, refine))

    def fuse_block(self, source_id, kind, idx, H, innovations, gate: float | None = None) -> list[MeasurementStatus]:
        """``fuse`` of whitened rows of one source given densely over distinct state indices
        (``updater.fuse_block``), each gated at ``gate`` (the configured per-bearing gate by
        default)."""
        return self._counted(fuse_block(self.state, source_id, kind, idx, H, innovations,
                                        self.config.gate if gate is None else gate,
                                        math.nan if self.t is None else self.t))

    def _counted(self, statuses: list[MeasurementStatus]) -> list[MeasurementStatus]:
        for s in statuses:
            self.counters["fused" if s.fused else f"rejected_{s.reason}"] += 1
        return statuses

    def _refine(self, cols, Pc, H, nu, R, rows, dx):
        problem = iterated.FrameProblem(self.state.x.copy(), cols, Pc, H, nu, R,
                                        [r.kind for r in rows], [r.idx for r in rows])
        dx, steps = iterated.refine(problem, dx, self.config.iterations, self.config.iteration_threshold)
        if steps:
            self.counters["frames_iterated"] += 1
            self.counters["iterations"] += steps
        return dx

    # --- map -----------------------------------------------------------------------------------
    def insert_landmark(self, source_id: int, mean, cov) -> None:
        """Put a known landmark (a prior map) into the state, uncorrelated with the rest."""
        if source_id in self.landmarks or self.initializer.owns(source_id):
            raise ValueError(f"landmark {source_id} is already in the state")
        cov = np.asarray(cov, dtype=float)
        if cov.shape != (2, 2) or not np.all(np.isfinite(cov)) or np.any(np.linalg.eigvalsh(cov) <= 0):
            raise ValueError("landmark covariance must be a finite positive-definite 2x2 matrix")
        key = ("lm", source_id)
        self.state.augment(key, mean, [], np.zeros((2, 0)), cov)
        self.landmarks[source_id] = key

    def add_landmark(self, source_id: int, record: InitRecord, key) -> None:
        self.landmarks[source_id] = key
        self.init_log.append(record)

    def landmark_estimates(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Mapped landmarks: id -> (mean (2,), covariance (2, 2)), copies."""
        means, covs = self.state.means_covs(self.landmarks.values())
        return {lid: (means[i], covs[i]) for i, lid in enumerate(self.landmarks)}

    def pending(self) -> list[Pending]:
        return self.initializer.pending(self.port)

    def map_estimates(self) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], list[Pending]]:
        """The map as it is published: the landmarks (id -> mean, covariance), with the features
        held as such for life (``Pending.final``) among them as points with their first-order
        covariance, and what is still being initialized."""
        landmarks, pending = self.landmark_estimates(), []
        for p in self.pending():
            if p.final and p.point is not None and p.cov is not None and np.all(np.isfinite(p.cov)):
                landmarks[p.source_id] = (p.point, p.cov)
            else:
                pending.append(p)
        return landmarks, pending

    @property
    def vehicle(self) -> np.ndarray:
        return self.state.x[:N_VEHICLE].copy()

    @property
    def vehicle_cov(self) -> np.ndarray:
        return self.state.P_vehicle.copy()
