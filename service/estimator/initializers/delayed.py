"""Delayed initialization from pairs of sightings, shared by three policies.

Sightings of an unmapped id are kept as pose clones ``[psi, x, y]`` appended to the EKF state
(stochastic cloning), so every later update keeps their cross-covariances exact. Candidate
landmark positions come from pairs of sightings (the newest with each stored one), each with a
first-order covariance from the joint covariance of the two poses and the two bearings. A
policy decides which pair, if any, initializes the landmark; then the landmark is appended with
the exact Jacobians, the other stored bearings are fused as ordinary updates, and the clones are
removed. The policies differ only in ``admissible`` and ``choose``:

- ``first-pair``: the first two sightings, whatever their parallax;
- ``parallax-threshold``: the first pair that passes the parallax and range constraint;
- ``constrained``: among the admissible pairs the one of least predicted uncertainty, once that
  is good enough, or when the candidate must be decided.

Two options bring in inverse-depth features (docs/method.md#inverse-depth-features):
``unpaired = "inverse-depth"``: a candidate decided without an admissible pair becomes a
feature built from its stored sightings instead of being dropped with them; ``early =
"inverse-depth"``: a candidate is a feature from its first sighting, so every bearing of it
updates the vehicle at once, and the landmark the policy commits is then the feature converted
(its bearings are already fused: the pair's Gaussian would count them twice). A feature without
a candidate converts by the linearity index, as in the inverse-depth initializer.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dgeqrf, dgesv, dorgqr
from scipy.special import gammaincinv

from .. import inverse_depth as idp
from .. import iterated
from ..angles import wrap, wrap_float
from ..triangulation import MIN_ABS_SIN, Intersection
from ..updater import MeasurementStatus, Row
from ..vehicle import POSE
from . import inverse_depth as idf
from .base import InitRecord, Initializer, Pending, require_positive_fields

NAN = float("nan")
EARLY = ("none", "inverse-depth")
UNPAIRED = ("drop", "inverse-depth", "marginalize", "ray-feature")
FULL_BUFFER = ("decide", "thin")
#: How a ray feature's later bearings are linearized (``DelayedParams.ray_feature_rows``).
RAY_FEATURE_ROWS = ("first", "latest", "latest-second-order", "first-second-order")
#: When a ray feature becomes a point (``DelayedParams.ray_feature_convert``).
RAY_FEATURE_CONVERT = ("linearity", "never")


@dataclass(frozen=True)
class DelayedParams:
    """Thresholds of the pair constraint and of the sighting buffer.

    Defaults suit bearings of about 1 deg at 5-20 Hz and ranges up to ~50 m.
    """

    #: rad. Minimum camera rotation angle (parallax) |alpha| of a pair, and pi - alpha_min the
    #: maximum. 5 deg is about 3.5 bearing sigmas of the pair's difference at 1 deg per bearing.
    alpha_min: float = math.radians(5.0)
    #: The parallax must also exceed kappa times its own standard deviation (poses and bearings),
    #: so that heading uncertainty cannot fake parallax.
    kappa: float = 3.0
    #: m. Both ranges along the rays must lie in [r_min, r_max]: in front of the camera and not
    #: beyond where a bearing carries position information.
    r_min: float = 0.5
    r_max: float = 80.0
    #: Constrained policy: initialize once sqrt(trace Sigma) of the best pair is below this
    #: fraction of its range (docs/method.md#when-to-initialize: 5%; a parallax of about 28 deg at 1 deg
    #: bearings). At 10% the Gaussian from the pair was measurably overconfident (pose ANEES
    #: about 4.1 against 3 on densemap); at 5% it is consistent (see docs/estimator.md).
    rel_sigma_max: float = 0.05
    #: Constrained policy, when a candidate must be decided (lost or too old): its best pair is
    #: still used if within this looser bound, otherwise the candidate is dropped. A Gaussian
    #: from a pair of small parallax is overconfident (heavy tails): better no landmark than that.
    rel_sigma_max_forced: float = 0.08
    #: rad. A sighting is stored (cloned) only when its ray turned this much from the last stored
    #: one: a sighting not stored is a bearing lost, so this is small; it skips only sightings
    #: that add almost nothing (a vehicle at rest, a landmark straight ahead).
    min_store_parallax: float = math.radians(0.25)
    #: Sightings stored per candidate, at most. A full buffer forces a decision (with the looser
    #: bound of a forced one); if none passes, the least useful stored sighting is dropped.
    max_sightings: int = 16
    #: s. A candidate not seen for this long is decided now (initialized from its best
    #: admissible stored pair, or dropped). Longer than a sweeping camera's absence (8 s period).
    lost_timeout: float = 6.0
    #: s. A candidate older than this is decided now.
    max_wait: float = 30.0
    #: Sightings after which a candidate with no admissible pair may be evicted to make room
    #: when the clone budget is full.
    hopeless_after: int = 20
    #: "inverse-depth": every candidate is also an inverse-depth feature from its first
    #: sighting, whose bearings update the vehicle before the pair is chosen; "none": the
    #: candidate's bearings wait for the pair.
    early: str = "none"
    #: A candidate decided without a good enough pair: "drop" it with its stored bearings, make
    #: it an "inverse-depth" feature from them (converted later by the linearity index), or
    #: "marginalize" its landmark out of its stored rays and fuse what is left, a constraint
    #: on the poses that saw it (the multi-state constraint of an MSCKF), or make it a
    #: "ray-feature": an inverse-depth feature placed from all its rays at once, at their
    #: least-squares point, with no depth prior (marginalized when the rays do not meet).
    unpaired: str = "ray-feature"
    #: A "ray-feature" is made only if its rays fix the inverse depth to this fraction of itself
    #: (sigma_rho / rho, the rays' own information, poses given); weaker, it is marginalized.
    ray_feature_rel_sigma: float = 0.25
    #: And only if, without linearizing, its rays fit its point better than any point at
    #: infinity by this much (``depth_evidence``, a likelihood ratio: 6.63 is chi-square(1) at
    #: 99%); else it is dropped (counted: ``ray_feature_at_infinity``). 0: no such test (the
    #: default: on the shipped scenarios it removes 5 of densemap_range15's 43 outliers and
    #: nothing else measurable, and makes MR.CLAM robot 1's map worse; docs/estimator.md).
    ray_feature_min_evidence: float = 0.0
    #: A ray feature's later bearings: Jacobians at its "first" estimate (under FEJ, as a
    #: landmark's) or at the "latest"; "...-second-order": their variance also grows by the
    #: bearing's second-order term, which dominates when a loop closes after a long drift (the
    #: forward camera's overconfidence: docs/estimator.md, "Why the ray feature was
    #: overconfident on the forward camera").
    ray_feature_rows: str = "latest-second-order"
    #: A ray feature's bearings of a frame are fused by the iterated EKF (re-linearized at the
    #: Gauss-Newton solution, up to this many times; 0: off) when one EKF step moves a predicted
    #: bearing more than ``ray_feature_iteration_threshold`` sigmas off its linear prediction: a
    #: vehicle passing a feature of uncertain depth (docs/estimator.md, "Passing a ray feature").
    #: Ray features with "latest" rows only: first estimates have no iterate to follow, and a
    #: feature started from the depth prior (``early``, ``unpaired = "inverse-depth"``) is
    #: uncertain in depth for most of its life (on MR.CLAM the iteration made robot 1's hybrid
    #: map better and robot 2's worse: not its default).
    ray_feature_iterations: int = 10
    ray_feature_iteration_threshold: float = 1.0
    #: A ray feature converts to a point by Civera's "linearity" index, or "never": it keeps
    #: its rows (``ray_feature_rows``) for life: the map lists it among the landmarks, as a point
    #: (``Pending.final``). Converted, its later bearings are a landmark's (at the conversion's estimate
    #: under FEJ, no second-order term): on the forward camera and densemap_range15 that is
    #: where the overconfidence left by the second-order rows came from (docs/estimator.md).
    ray_feature_convert: str = "never"
    #: A full buffer: "decide" forces a decision (the looser forced bound), "thin" only thins
    #: it, so the candidate waits for a pair that passes the quality bound (or is decided when
    #: lost or too old). On a slowly panning camera the buffer fills in 3-5 s of nearly
    #: consecutive frames (docs/estimator.md, "A slowly sweeping camera").
    full_buffer: str = "decide"

    def __post_init__(self) -> None:
        require_positive_fields(self, skip=("early", "unpaired", "full_buffer", "ray_feature_rows",
                                             "ray_feature_convert", "ray_feature_min_evidence",
                                             "ray_feature_iterations"))
        if not (isinstance(self.ray_feature_iterations, int) and not isinstance(self.ray_feature_iterations, bool)
                and 0 <= self.ray_feature_iterations <= 50):
            raise ValueError(f"initializer.ray_feature_iterations: must be an integer in [0, 50], "
                             f"got {self.ray_feature_iterations!r}")
        if not (math.isfinite(self.ray_feature_min_evidence) and self.ray_feature_min_evidence >= 0.0):
            raise ValueError(f"initializer.ray_feature_min_evidence: must be finite and >= 0, "
                             f"got {self.ray_feature_min_evidence}")
        if self.early not in EARLY:
            raise ValueError(f"initializer.early: choose one of {', '.join(EARLY)}, got {self.early!r}")
        if self.unpaired not in UNPAIRED:
            raise ValueError(f"initializer.unpaired: choose one of {', '.join(UNPAIRED)}, got {self.unpaired!r}")
        if self.ray_feature_rows not in RAY_FEATURE_ROWS:
            raise ValueError(f"initializer.ray_feature_rows: choose one of {', '.join(RAY_FEATURE_ROWS)}, "
                             f"got {self.ray_feature_rows!r}")
        if self.ray_feature_convert not in RAY_FEATURE_CONVERT:
            raise ValueError(f"initializer.ray_feature_convert: choose one of {', '.join(RAY_FEATURE_CONVERT)}, "
                             f"got {self.ray_feature_convert!r}")
        if self.full_buffer not in FULL_BUFFER:
            raise ValueError(f"initializer.full_buffer: choose one of {', '.join(FULL_BUFFER)}, got {self.full_buffer!r}")
        if self.alpha_min >= math.pi / 2:
            raise ValueError("initializer.alpha_min: must be below pi/2")
        if self.r_min >= self.r_max:
            raise ValueError("initializer.r_min: must be below r_max")

    @property
    def uses_features(self) -> bool:
        return self.early != "none" or self.unpaired in ("inverse-depth", "ray-feature")


@dataclass(slots=True)
class Sighting:
    t: float
    z: float
    pan: float
    sigma: float
    clone: tuple | None  # state key of the pose clone; None = the vehicle's current pose


@dataclass(slots=True)
class Candidate:
    source_id: int
    first_t: float
    last_t: float
    stored: list[Sighting] = field(default_factory=list)
    seen: int = 0


class _PairBatch:
    """The pairs scored together (``DelayedInitializer._pairs``): what their Jacobians and
    covariances are formed from, and those, stacked, formed for every pair of the batch the
    first time one pair's is asked (most batches only choose a pair: a committed landmark
    needs its point, not its covariance)."""

    __slots__ = ("idx", "P6", "trig", "var", "_arrays")

    def __init__(self, idx: np.ndarray, P6: np.ndarray, trig: list[tuple[float, ...]], var: list[tuple[float, float]]):
        self.idx = idx  # (k, 6) the state indices [psi_a, x_a, y_a, psi_b, x_b, y_b]
        self.P6 = P6  # (k, 6, 6) their joint covariance when scored
        self.trig = trig  # per pair (c1, s1, c2, s2, sin(theta2 - theta1), r1, r2)
        self.var = var  # per pair the two bearing variances
        self._arrays: tuple | None = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``G`` (k, 2, 6) = dL/d(the six states), the bearing-noise part of the covariance
        ``noise`` (k, 2, 2), the point's covariance ``cov`` and the same relative to the newer
        camera ``cov_relative`` (k, 2, 2): ``triangulation.intersect``'s Jacobians and
        ``G P6 G^T + noise``, vectorized over the pairs."""
        if self._arrays is None:
            c1, s1, c2, s2, sn, r1, r2 = np.array(self.trig).T
            va, vb = np.array(self.var).T
            G = np.empty((len(self.trig), 2, 6))
            G[:, 0, 0], G[:, 1, 0] = r1 * c2 / sn, r1 * s2 / sn  # L_th1 = r1 u2 / s
            G[:, 0, 1], G[:, 0, 2] = -c2 * s1 / sn, c2 * c1 / sn  # L_p1 = u2 n1^T / s
            G[:, 1, 1], G[:, 1, 2] = -s2 * s1 / sn, s2 * c1 / sn
            G[:, 0, 3], G[:, 1, 3] = -r2 * c1 / sn, -r2 * s1 / sn  # L_th2 = -r2 u1 / s
            G[:, 0, 4], G[:, 0, 5] = c1 * s2 / sn, -c1 * c2 / sn  # L_p2 = -u1 n2^T / s
            G[:, 1, 4], G[:, 1, 5] = s1 * s2 / sn, -s1 * c2 / sn
            P6 = self.P6
            L_th1, L_th2 = G[:, :, 0], G[:, :, 3]
            noise = (va[:, None, None] * L_th1[:, :, None] * L_th1[:, None, :]
                     + vb[:, None, None] * L_th2[:, :, None] * L_th2[:, None, :])
            cov = G @ P6 @ G.transpose(0, 2, 1) + noise
            G_rel = G.copy()
            G_rel[:, 0, 4] -= 1.0  # d(L - p_b)
            G_rel[:, 1, 5] -= 1.0
            cov_relative = G_rel @ P6 @ G_rel.transpose(0, 2, 1) + noise
            self._arrays = (G, noise, cov, cov_relative)
        return self._arrays


class PairEstimate:
    """One pair of sightings: the scalars the policies test and its point are attributes; the
    point's Jacobians and covariances (``ix``, ``idx``, ``G_x``, ``noise``, ``cov``,
    ``cov_relative``) are read from its batch when asked (most pairs are never chosen)."""

    __slots__ = ("a", "b", "parallax", "r1", "r2", "sigma_alpha", "score", "_point", "_batch", "_i", "_ix")

    def __init__(self, a: Sighting, b: Sighting, parallax: float, r1: float, r2: float, sigma_alpha: float,
                 score: float, point: tuple[float, float], batch: _PairBatch, i: int):
        self.a, self.b = a, b
        self.parallax = parallax  # wrap(theta_b - theta_a), the camera's rotation between them
        self.r1, self.r2 = r1, r2  # signed ranges along the rays of a and b
        self.sigma_alpha = sigma_alpha  # standard deviation of the parallax
        #: Predicted uncertainty of the pair's geometry: trace of the covariance of the point
        #: relative to the camera (m^2), ``trace(cov_relative)``. The vehicle's own position
        #: uncertainty is common to every pair and carried exactly by the cross-covariances,
        #: so it must not veto an initialization (after a long drift it would veto all of them).
        self.score = score
        self._point = point
        self._batch, self._i = batch, i
        self._ix: Intersection | None = None

    @property
    def range(self) -> float:
        return max(self.r1, self.r2)

    @property
    def in_front(self) -> bool:
        """Both ranges positive: the point lies in front of the camera on both rays."""
        return self.r1 > 0.0 and self.r2 > 0.0

    @property
    def point(self) -> np.ndarray:
        """The rays' intersection (2,), a new array."""
        return np.array(self._point)

    @property
    def ix(self) -> Intersection:
        if self._ix is None:
            G = self.G_x
            self._ix = Intersection(self.point, self.r1, self.r2, self.parallax, G[:, 1:3], G[:, 0], G[:, 4:6], G[:, 3])
        return self._ix

    @property
    def idx(self) -> np.ndarray:
        return self._batch.idx[self._i]

    @property
    def G_x(self) -> np.ndarray:
        return self._batch.arrays()[0][self._i]

    @property
    def noise(self) -> np.ndarray:
        """The bearing-noise part of the covariance (2, 2)."""
        return self._batch.arrays()[1][self._i]

    @property
    def cov(self) -> np.ndarray:
        """The predicted covariance of the point (2, 2)."""
        return self._batch.arrays()[2][self._i]

    @property
    def cov_relative(self) -> np.ndarray:
        """The same, of the point relative to the newer camera."""
        return self._batch.arrays()[3][self._i]


class DelayedInitializer(Initializer):
    """The shared machinery; subclasses set ``name`` and override the policy hooks."""

    stores_sightings = True
    trigger = "threshold"  # what a choice made at a sighting is called in the init records

    def __init__(self, params: DelayedParams | None = None, max_clones: int | None = None,
                 feature_params: idf.InverseDepthParams | None = None):
        super().__init__()
        self.params = params or DelayedParams()
        self.max_clones = max_clones
        self.candidates: dict[int, Candidate] = {}
        #: With early features: their parameters, and id -> (first_t, sightings) of each feature
        #: (every candidate has one; a feature outlives a candidate decided without a pair).
        self.feature_params = (feature_params or idf.InverseDepthParams()) if self.params.uses_features else None
        self.features: dict[int, tuple[float, int]] = {}
        self._clone_ids = itertools.count()
        self._n_clones = 0
        #: source id -> (its stored clones, indices of the pair pending() chose among them): the
        #: choice is redone only when the stored sightings change.
        self._pending_choice: dict[int, tuple[tuple, tuple[int, int] | None]] = {}

    def __deepcopy__(self, memo):
        """A rollback point, made once per frame: the candidates are copied by hand (the generic
        deepcopy of their sightings cost more than a small map's whole update), the frozen
        parameters are shared, every other attribute is deep-copied."""
        new = object.__new__(type(self))
        memo[id(self)] = new
        for name, value in self.__dict__.items():
            if name == "candidates":
                value = {lid: dataclasses.replace(c, stored=[copy.copy(s) for s in c.stored])
                         for lid, c in value.items()}
            elif name not in ("params", "feature_params"):
                value = copy.deepcopy(value, memo)
            new.__dict__[name] = value
        return new

    # --- policy hooks ------------------------------------------------------------------------
    def admissible(self, pair: PairEstimate) -> bool:
        """The constraint on a pair: parallax, its significance, and ranges."""
        p = self.params
        a = abs(pair.parallax)
        score = pair.score
        return (
            math.isfinite(score) and score > 0.0  # a numerically broken pair is no candidate
            and p.alpha_min <= a <= math.pi - p.alpha_min
            and a > p.kappa * pair.sigma_alpha
            and p.r_min <= pair.r1 <= p.r_max
            and p.r_min <= pair.r2 <= p.r_max
        )

    def choose(self, pairs: list[PairEstimate], forced: bool) -> PairEstimate | None:
        raise NotImplementedError

    # --- the frame ---------------------------------------------------------------------------
    def owns(self, source_id: int) -> bool:
        return source_id in self.candidates or source_id in self.features

    def process(self, port, t, pan, sigma, unmapped):
        statuses: list[MeasurementStatus] = []
        if self.max_clones is None:
            self.max_clones = port.max_clones
        if self.feature_params is not None and self.features:  # none: no rows to fuse
            statuses += self._fuse_features(port, pan, sigma, unmapped)
        for lid, z in unmapped:
            current = Sighting(t, z, pan, sigma, None)
            cand = self.candidates.get(lid)
            if cand is None:
                if lid not in self.features:  # a feature without a candidate waits for linearity
                    statuses.append(self._start(port, lid, current))
                continue
            cand.last_t = t
            cand.seen += 1
            pairs = [p for p in self._pairs(port, [(s, current) for s in cand.stored]) if p is not None]
            admissible = [p for p in pairs if self.admissible(p)]
            choice = self.choose(admissible, forced=False)
            trigger = self.trigger
            if choice is None and self._full(cand):
                # The buffer is full: decide now, or make room by thinning it.
                forced = self.params.full_buffer == "decide"
                choice, trigger = (self.choose(admissible, forced=True) if forced else None), "buffer_full"
                if choice is None:
                    self._thin(port, cand)
            if choice is not None:
                statuses += self._initialize(port, cand, choice, current, trigger)
            else:
                self._maybe_store(port, cand, current)
                statuses.append(_status(t, lid, "candidate"))
        for cand in list(self.candidates.values()):
            lost = t - cand.last_t > self.params.lost_timeout
            old = t - cand.first_t > self.params.max_wait
            if lost or old:
                statuses += self._decide_now(port, cand, "lost" if lost else "max_wait")
        if self.feature_params is not None:
            self._convert_linear(port, [lid for lid, _ in unmapped])
        return statuses

    # --- early features ------------------------------------------------------------------------
    def _fuse_features(self, port, pan, sigma, unmapped) -> list[MeasurementStatus]:
        # Features placed from their rays are linearized at their first estimate under FEJ, as
        # a landmark is (one started from the depth prior is not). With "ray-feature" and no
        # early features every feature is one (early features leave no candidate without one).
        from_rays = self.params.unpaired == "ray-feature" and self.params.early == "none"
        mode = self.params.ray_feature_rows if from_rays else "latest"
        first, second_order = mode.startswith("first"), mode.endswith("second-order")
        rows = []
        for lid, z in unmapped:
            if lid in self.features:
                rows.append(idf.feature_row(port, lid, z, pan, sigma, first=first, second_order=second_order))
                first_t, n = self.features[lid]
                self.features[lid] = (first_t, n + 1)
        if from_rays and not first and rows and self.params.ray_feature_iterations > 0:
            rows = self._iterated(port, rows, pan)
        return port.fuse(rows)

    def _iterated(self, port, rows: list, pan: float) -> list:
        """The frame's feature rows re-linearized at the iterated solution of the prior plus
        their bearings (``iterated.iterated_rows``) when one EKF step is not nearly linear:
        the vehicle passing a ray feature whose depth is still uncertain, where one linearized
        bearing collapsed the depth's variance onto a wrong point (webmap_fast's landmark 14,
        docs/estimator.md). Rows the first linearization gates out are not iterated (the gate
        stays the first linearization's, so the iteration cannot fit an outlier)."""
        cols = np.unique(np.concatenate([r.idx for r in rows]))
        where = [np.searchsorted(cols, r.idx) for r in rows]
        Pcc = port.sub_cov(cols)
        gate = port.gate
        ok = [r.linear and r.innovation * r.innovation <= gate * (r.H @ Pcc[np.ix_(w, w)] @ r.H + r.R)
              for r, w in zip(rows, where)]
        kept = [r for r, k in zip(rows, ok) if k]
        left = [r for r, k in zip(rows, ok) if not k]
        if not kept:
            return rows
        if left:  # rare: the columns of the kept rows only
            cols = np.unique(np.concatenate([r.idx for r in kept]))
            where = [np.searchsorted(cols, r.idx) for r in kept]
            Pcc = port.sub_cov(cols)
        x0 = port.x[cols].copy()

        def rows_at(x):
            H = np.zeros((len(kept), cols.size))
            z_hat = np.empty(len(kept))
            for i, w in enumerate(where):
                v = x[w]  # psi, x, y of the camera, then the feature
                z_hat[i], Z_pose, Z_f = idp.predict(v[:3], v[3:], pan)
                H[i, w[:3]], H[i, w[3:]] = Z_pose, Z_f
            return z_hat, H

        try:
            got = iterated.iterated_rows(x0, Pcc, np.array([r.innovation for r in kept]), np.array([r.R for r in kept]), rows_at,
                                         self.params.ray_feature_iterations, self.params.ray_feature_iteration_threshold)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):  # an iterate at a feature's anchor, diverged, a singular S
            # The frame is fused as if not iterated: nothing of the iteration reaches the state.
            self.counters["ray_feature_iteration_failed"] += 1
            return rows
        if got is None:
            return rows
        H, nu, steps = got
        self.counters["ray_feature_frames_iterated"] += 1
        self.counters["ray_feature_iterations"] += steps
        return [Row(r.source_id, r.kind, r.idx, H[i, w], float(nu[i]), r.R, r.linear)
                for i, (r, w) in enumerate(zip(kept, where))] + left

    def _features_never_convert(self) -> bool:
        return (self.params.ray_feature_convert == "never" and self.params.unpaired == "ray-feature"
                and self.params.early == "none")  # every feature is a ray feature (_fuse_features)

    def _convert_linear(self, port, ids) -> None:
        """Features left without a candidate (decided without a pair) convert by Civera's
        linearity index, as in the inverse-depth initializer (ray features: unless
        ``ray_feature_convert = "never"``)."""
        assert self.feature_params is not None
        if self._features_never_convert():
            return
        for lid in ids:
            if lid in self.features and lid not in self.candidates and idf.is_linear(port, lid, self.feature_params):
                key, p = idf.convert_feature(port, lid)
                first_t, n = self.features.pop(lid)
                self._record(port, lid, key, first_t, n, NAN, p, "linearity")

    def candidate_count(self) -> int:
        return len(self.candidates)

    def shift_time(self, dt: float) -> None:
        self.features = {lid: (t + dt, n) for lid, (t, n) in self.features.items()}
        for cand in self.candidates.values():
            cand.first_t += dt
            cand.last_t += dt
            for s in cand.stored:
                s.t += dt

    def pending(self, port) -> list[Pending]:
        """Each candidate's best stored pair, evaluated on the current state. Which pair is best
        is decided again only for a candidate whose stored sightings changed since the last
        call (O(its pairs)); the others cost one pair each (O(candidates), not O(pairs)).
        With inverse-depth features: each feature, as a point."""
        out = []
        choices = {}
        for cand in self.candidates.values():
            if cand.source_id in self.features:
                continue  # listed below
            best = None
            if len(cand.stored) >= 2:
                key = tuple(s.clone for s in cand.stored)
                hit = self._pending_choice.get(cand.source_id)
                if hit is not None and hit[0] == key:
                    ij = hit[1]
                    if ij is not None:
                        pair = self._pair(port, cand.stored[ij[0]], cand.stored[ij[1]])
                        best = self.choose([pair] if pair is not None and self.admissible(pair) else [], forced=True)
                else:
                    best = self.choose(self._admissible_stored_pairs(port, cand), forced=True)
                    ij = None if best is None else (_index(cand.stored, best.a), _index(cand.stored, best.b))
                choices[cand.source_id] = (key, ij)
            out.append(
                Pending(
                    cand.source_id,
                    cand.seen,
                    cand.first_t,
                    None if best is None else best.point,
                    None if best is None else best.cov.copy(),
                )
            )
        self._pending_choice = choices
        final = self._features_never_convert()
        out += [idf.feature_pending(port, lid, first_t, n, final=final and lid not in self.candidates)
                for lid, (first_t, n) in self.features.items()]
        return out

    # --- internals ---------------------------------------------------------------------------
    def _make_room(self, port, holding: int, asking: Candidate | None = None) -> bool:
        """The clone budget is shared fairly: when it is full, the candidate that holds the
        most clones (more than ``holding + 1``, and more than two) gives up its least useful
        sighting. Without this, a few ids seen on parallel rays (a hostile or a distant
        source) hold the whole budget and no other landmark can start."""
        assert self.max_clones is not None, "set by process() before any clone is made"
        if self._n_clones < self.max_clones:
            return True
        others = [c for c in self.candidates.values() if c is not asking]
        greedy = max(others, key=lambda c: len(c.stored), default=None)
        if greedy is not None and len(greedy.stored) > max(2, holding + 1):
            self._thin(port, greedy)
            self.counters["budget_shared"] += 1
            return True
        # Then a hopeless candidate: seen many times, never an admissible pair (a ray that
        # does not turn: a point at infinity, or a hostile id). The most-seen one goes.
        hopeless = sorted((c for c in others if c.seen >= self.params.hopeless_after),
                          key=lambda c: -c.seen)
        for cand in hopeless[:4]:
            if not self._admissible_stored_pairs(port, cand):
                self._unpaired(port, cand)
                self.counters["evicted_hopeless"] += 1
                return True
        return False

    def _start(self, port, lid, current: Sighting) -> MeasurementStatus:
        if self.params.early != "none":
            assert self.feature_params is not None
            if port.map_full(extra=len(self.features)):
                self.counters["map_full"] += 1
                return _status(current.t, lid, "map_full")
            idf.start_feature(port, lid, current.z, current.pan, current.sigma, self.feature_params)
            self.features[lid] = (current.t, 1)
        if not self._make_room(port, 0):
            self.counters["clone_budget_full"] += 1
            return _status(current.t, lid, "clone_budget_full")
        cand = Candidate(lid, current.t, current.t, seen=1)
        self._store(port, cand, current)
        self.candidates[lid] = cand
        self.counters["started"] += 1
        return _status(current.t, lid, "candidate")

    def _store(self, port, cand: Candidate, s: Sighting) -> None:
        key = ("clone", next(self._clone_ids))
        port.clone_pose(key)
        self._n_clones += 1
        s.clone = key
        cand.stored.append(s)

    def _full(self, cand: Candidate) -> bool:
        return self.stores_sightings and len(cand.stored) >= self.params.max_sightings

    def _thin(self, port, cand: Candidate) -> None:
        """Drop the stored sighting (never the first) whose ray is closest to its predecessor's:
        it adds the least parallax. Its bearing is lost, which is what the buffer bound costs."""
        x = port.x
        rays = [_ray(x, self._pose_idx(port, s), s) for s in cand.stored]
        gaps = [abs(wrap(rays[i] - rays[i - 1])) for i in range(1, len(rays))]
        victim = cand.stored.pop(1 + int(np.argmin(gaps)))
        port.remove([victim.clone])
        self._n_clones -= 1
        self.counters["thinned"] += 1

    def _maybe_store(self, port, cand: Candidate, current: Sighting) -> None:
        if not self.stores_sightings or self._full(cand):
            return
        x = port.x
        last = cand.stored[-1]
        turned = wrap(_ray(x, POSE, current) - _ray(x, port.indices(last.clone), last))
        if abs(turned) >= self.params.min_store_parallax:
            if not self._make_room(port, len(cand.stored), asking=cand):
                self.counters["clone_budget_full"] += 1
                return
            self._store(port, cand, current)

    def _pose_idx(self, port, s: Sighting):
        if s.clone is None:
            return POSE
        o = port.offset(s.clone)
        return (o, o + 1, o + 2)

    def _pair(self, port, a: Sighting, b: Sighting) -> PairEstimate | None:
        return self._pairs(port, [(a, b)])[0]

    def _pairs(self, port, pairs: list[tuple[Sighting, Sighting]]) -> list[PairEstimate | None]:
        """The candidate point of each pair of sightings and what the policies test, in scalar
        arithmetic (a numpy call costs more than a pair's arithmetic): ``triangulation.intersect``
        and the score ``trace(cov_relative)`` in closed form (``pair_score``); the Jacobians and
        covariances are formed for the whole batch when asked (``_PairBatch``)."""
        if not pairs:
            return []
        idx = np.array([self._pose_idx(port, a) + self._pose_idx(port, b) for a, b in pairs], dtype=np.intp)
        X = port.x[idx].tolist()  # per pair [psi_a, x_a, y_a, psi_b, x_b, y_b]
        P6 = port.sub_covs(idx)  # (k, 6, 6)
        trig: list[tuple[float, ...]] = []
        var: list[tuple[float, float]] = []
        out: list[PairEstimate | None] = []
        batch = _PairBatch(idx, P6, trig, var)
        sin, cos = math.sin, math.cos
        for i, ((a, b), (psi_a, xa, ya, psi_b, xb, yb), P) in enumerate(zip(pairs, X, P6.reshape(-1, 36).tolist())):
            th1, th2 = psi_a + (a.pan + a.z), psi_b + (b.pan + b.z)
            sn = sin(th2 - th1)
            ok = abs(sn) >= MIN_ABS_SIN
            if not ok:
                sn = 1.0
            c1, s1, c2, s2 = cos(th1), sin(th1), cos(th2), sin(th2)
            dx, dy = xb - xa, yb - ya
            r1 = (dx * s2 - dy * c2) / sn
            r2 = (dx * s1 - dy * c1) / sn
            va, vb = a.sigma * a.sigma, b.sigma * b.sigma
            trig.append((c1, s1, c2, s2, sn, r1, r2))
            var.append((va, vb))
            if not ok:
                out.append(None)
                continue
            sigma_alpha = math.sqrt(max(P[0] + P[21] - 2.0 * P[3] + va + vb, 0.0))
            score = pair_score(c1, s1, c2, s2, sn, r1, r2, va, vb, P)
            out.append(PairEstimate(a, b, wrap_float(th2 - th1), r1, r2, sigma_alpha, score, (xa + r1 * c1, ya + r1 * s1),
                                    batch, i))
        return out

    def _admissible_stored_pairs(self, port, cand: Candidate) -> list[PairEstimate]:
        pairs = self._pairs(port, list(itertools.combinations(cand.stored, 2)))
        return [p for p in pairs if p is not None and self.admissible(p)]

    def _decide_now(self, port, cand: Candidate, why: str) -> list[MeasurementStatus]:
        choice = self.choose(self._admissible_stored_pairs(port, cand), forced=True)
        if choice is not None:
            self.counters[f"initialized_on_{why}"] += 1
            return self._initialize(port, cand, choice, None, why)
        outcome = {"drop": "dropped", "inverse-depth": "to_feature", "marginalize": "marginalized",
                   "ray-feature": "to_ray_feature"}[self.params.unpaired]
        self.counters[f"{outcome}_{why}"] += 1
        return self._unpaired(port, cand)

    def _unpaired(self, port, cand: Candidate) -> list[MeasurementStatus]:
        """A candidate decided without a pair: its clones go; it stays (or becomes) an
        inverse-depth feature if ``unpaired`` says so, and is dropped otherwise."""
        lid = cand.source_id
        statuses: list[MeasurementStatus] = []
        if self.params.unpaired == "marginalize" and lid not in self.features:
            statuses += self._marginalize(port, cand)
        elif self.params.unpaired == "ray-feature" and lid not in self.features:
            if port.map_full(extra=len(self.features)):
                self.counters["map_full"] += 1
                statuses += self._marginalize(port, cand)
            else:
                statuses += self._ray_feature(port, cand)
        elif self.params.unpaired in ("drop", "marginalize"):
            if lid in self.features:
                port.remove([idf.feature_key(lid)])
                del self.features[lid]
        elif lid not in self.features:
            assert self.feature_params is not None
            if port.map_full(extra=len(self.features)):
                self.counters["map_full"] += 1
            else:
                # The feature from the first stored sighting, then every other stored bearing
                # fused against it from its own clone: no stored bearing is lost. One at a
                # time, in order, as they would have come: each relinearizes the depth.
                first, *rest = cand.stored
                idf.start_feature(port, lid, first.z, first.pan, first.sigma, self.feature_params, clone=first.clone)
                for s in rest:
                    statuses += port.fuse([idf.feature_row(port, lid, s.z, s.pan, s.sigma, clone=s.clone)])
                self.features[lid] = (cand.first_t, cand.seen)
        self._discard(port, cand)
        return statuses

    def _marginalize(self, port, cand: Candidate) -> list[MeasurementStatus]:
        """The stored rays of a candidate that will not be mapped, as a constraint on the poses
        that saw it: linearized at their least-squares point, their component along the
        point's Jacobian (the two ``Q1`` rows of ``_commit_rays``) is what would place the
        point and is left out; the ``n - 2`` rows that do not involve it are fused. On a forward
        camera most landmarks leave the view before any pair is good enough to map them, and
        these rows are then all that their bearings tell about the vehicle's motion. Nothing
        is fused unless the rays meet in front of every camera within ``[r_min, r_max]``
        (counted: ``marginalize_no_point``) and jointly pass a chi-square test
        (``marginalize_gate``)."""
        n = len(cand.stored)
        if n < 3:
            self.counters["marginalize_too_few"] += 1
            return []
        pairs = [p for p in self._pairs(port, [(cand.stored[0], s) for s in cand.stored[1:]])
                 if p is not None and p.ix.r1 > 0 and p.ix.r2 > 0]
        start = max(pairs, key=lambda p: abs(p.ix.parallax)).ix.point if pairs else None
        point = None if start is None else self._ray_solution(port, cand.stored, start)
        if point is None:
            self.counters["marginalize_no_point"] += 1
            return []
        sights = cand.stored
        pose_idx, Z_pose, Z_l, innovations = port.bearings_at(
            [s.z for s in sights], [s.pan for s in sights], [s.clone for s in sights], point)
        w = np.array([1.0 / s.sigma for s in sights])
        idx = pose_idx.reshape(-1)
        H_p = np.zeros((n, 3 * n))
        H_p.reshape(n, n, 3)[np.arange(n), np.arange(n)] = Z_pose * w[:, None]
        Q, _ = qr_complete(Z_l * w[:, None])
        Q2 = Q[:, 2:]
        H_null, nu_null = Q2.T @ H_p, Q2.T @ (innovations * w)
        S = H_null @ port.sub_cov(idx) @ H_null.T + np.eye(n - 2)
        if float(nu_null @ np.linalg.solve(S, nu_null)) > chi2_quantile(MARGINALIZE_GATE, n - 2):
            self.counters["marginalize_gate"] += 1
            return []
        self.counters["marginalized_rows"] += n - 2
        # Gated together above: the rows are one arbitrary basis of the rays' null space, so a
        # gate per row would be a test of that basis, not of the bearings.
        return port.fuse_block(cand.source_id, "stored", idx, H_null, nu_null, gate=math.inf)

    def _ray_feature(self, port, cand: Candidate) -> list[MeasurementStatus]:
        """The stored rays of a candidate without a good pair, as an inverse-depth feature
        anchored at its first sighting's camera position: ``_commit_rays`` in the coordinates
        ``(theta, rho)`` of the anchor's ray, where a far or weakly seen point is still nearly
        linear. The two ``Q1`` rows define ``(theta, rho)``, the ``n - 2`` others are fused as a
        pose update; no depth prior enters (the sequential ``"inverse-depth"`` conversion
        starts from ``rho0 +- sigma_rho``, information the bearings do not hold). The feature
        stays in the state for the loop's return and converts by the linearity index. When
        the rays do not meet in front of the cameras the candidate is marginalized instead."""
        sights = cand.stored
        n = len(sights)
        pairs = [p for p in self._pairs(port, [(sights[0], s) for s in sights[1:]])
                 if p is not None and p.ix.r1 > 0 and p.ix.r2 > 0] if n >= 3 else []
        start = max(pairs, key=lambda p: abs(p.ix.parallax)).ix.point if pairs else None
        point = None if start is None else self._ray_solution(port, sights, start)
        if point is None:
            self.counters["ray_feature_no_point"] += 1
            return self._marginalize(port, cand)
        anchor = port.mean(sights[0].clone)[1:]
        d = point - anchor
        f_star = np.array([anchor[0], anchor[1], math.atan2(d[1], d[0]), 1.0 / math.hypot(d[0], d[1])])
        _, P_f = idp.to_point(f_star)
        pose_idx, Z_pose, Z_l, innovations = port.bearings_at(
            [s.z for s in sights], [s.pan for s in sights], [s.clone for s in sights], point)
        w = np.array([1.0 / s.sigma for s in sights])
        idx = pose_idx.reshape(-1)
        # Whitened rays over (every clone's pose, theta, rho): the point moves with the anchor
        # (dp/d(x0, y0) = I), so each ray's Z_l also lands on the first clone's x and y.
        H_p = np.zeros((n, 3 * n))
        H_p.reshape(n, n, 3)[np.arange(n), np.arange(n)] = Z_pose
        H_p[:, 1:3] += Z_l
        H_p *= w[:, None]
        H_f = (Z_l @ P_f[:, 2:]) * w[:, None]
        nu = innovations * w
        Q, R = np.linalg.qr(H_f, mode="complete")
        R_inv = np.linalg.inv(R[:2])
        noise = np.zeros((4, 4))
        noise[2:, 2:] = R_inv @ R_inv.T
        if not math.sqrt(noise[3, 3]) <= self.params.ray_feature_rel_sigma * f_star[3]:  # NaN too
            self.counters["ray_feature_weak"] += 1
            return self._marginalize(port, cand)
        if self.params.ray_feature_min_evidence > 0.0 and not (
                depth_evidence(self._rays(port, sights), point) >= self.params.ray_feature_min_evidence):
            # Rays nearly along the motion: a point just ahead of the last camera can fit them
            # as well as any depth, and its linearization then claims a tight depth. Its rays
            # are not marginalized either: that would linearize them at the same point.
            self.counters["ray_feature_at_infinity"] += 1
            return []
        QH_p, Qnu = Q.T @ H_p, Q.T @ nu
        G_x = np.zeros((4, 3 * n))
        G_x[0, 1] = G_x[1, 2] = 1.0  # the anchor is the first clone's position
        G_x[2:] = -R_inv @ QH_p[:2]
        mean = f_star.copy()
        mean[2:] += R_inv @ Qnu[:2]
        port.add_block(idf.feature_key(cand.source_id), mean, idx, G_x, noise, first=f_star)
        self.features[cand.source_id] = (cand.first_t, cand.seen)
        self.counters["ray_features"] += 1
        return port.fuse_block(cand.source_id, "stored", idx, QH_p[2:], Qnu[2:])

    def _discard(self, port, cand: Candidate) -> None:
        """The candidate and its clones go; its early feature, if any, stays."""
        port.remove([s.clone for s in cand.stored])  # one pass, not one per clone
        self._n_clones -= len(cand.stored)
        del self.candidates[cand.source_id]

    def _initialize(self, port, cand, pair: PairEstimate, current: Sighting | None, trigger: str):
        lid = cand.source_id
        if lid in self.features:
            # Every bearing of the candidate is already in the feature: the landmark is the
            # feature, converted; the pair decided when, and is kept in the record.
            key, _ = idf.convert_feature(port, lid)
            first_t, _n = self.features.pop(lid)
            self._discard(port, cand)
            self._record(port, lid, key, first_t, cand.seen, pair.parallax, pair.point, trigger)
            return [_status(port.t, lid, "initialized")] if current is not None else []
        if port.map_full():
            self.counters["map_full"] += 1
            self._discard(port, cand)
            return [_status(port.t, lid, "map_full")]
        key = ("lm", lid)
        point_from_pair = pair.point
        statuses = self._commit_rays(port, cand, pair, current, key)
        if statuses is None:  # no solution of the rays: the pair's Gaussian, as the paper does
            self.counters["committed_from_pair"] += 1
            statuses = self._commit_pair(port, cand, pair, key)
        self._discard(port, cand)
        self._record(port, lid, key, cand.first_t, cand.seen, pair.parallax, point_from_pair, trigger)
        if current is not None:
            statuses.append(_status(port.t, lid, "initialized"))
        return statuses

    def _record(self, port, lid, key, first_t, sightings, parallax, point_from_pair, trigger) -> None:
        port.map_landmark(
            lid,
            key,
            InitRecord(
                source_id=lid,
                t=port.t,
                first_t=first_t,
                sightings=sightings,
                parallax=parallax,
                point_from_pair=point_from_pair,
                point=port.mean(key),
                cov=port.cov(key),
                method=self.name,
                trigger=trigger,
            ),
        )
        self.counters["initialized"] += 1

    def _commit_pair(self, port, cand, pair: PairEstimate, key) -> list[MeasurementStatus]:
        """The landmark from the pair's Gaussian (linearized at its intersection); the bearings
        not used by the pair carry information too: fused against their clones."""
        port.add_block(key, pair.point, pair.idx, pair.G_x, pair.noise)
        rest = [s for s in cand.stored if s is not pair.a and s is not pair.b]
        return port.fuse(port.bearing_rows(cand.source_id, "stored", [s.z for s in rest], [s.pan for s in rest],
                                           [s.sigma**2 for s in rest], [s.clone for s in rest], key))

    def _commit_rays(self, port, cand, pair: PairEstimate, current: Sighting | None, key):
        """The landmark from every stored ray at once, linearized at their least-squares point
        instead of the chosen pair's intersection. The pair is chosen, and committed, for its
        small predicted covariance, so its point lies too close to the camera (by 9-16% of the
        range on average, where the forced bound commits); its Gaussian and, with FEJ, every
        later Jacobian of the landmark inherited that (docs/estimator.md, "Consistency of the
        default filter").

        The rays, whitened and linearized at the point ``L*``, are ``nu = H_l dL + H_p dx + n``.
        With ``H_l = Q1 R`` (QR), the two rows ``Q1^T`` define the landmark, appended as
        ``L* + R^-1 (Q1^T nu - Q1^T H_p dx - Q1^T n)``; the other ``n - 2`` rows ``Q2^T``
        do not involve it and are fused as a pose update. Their noises are independent, so
        this is the same posterior as the pair plus the other bearings when the model is
        linear (tested), with every Jacobian at ``L*``. ``None`` if the rays have no solution in
        front of the cameras within the range bounds."""
        sights = cand.stored + ([current] if current is not None else [])
        point = self._ray_solution(port, sights, pair.point)
        if point is None:
            return None
        n = len(sights)
        pose_idx, Z_pose, Z_l, innovations = port.bearings_at(
            [s.z for s in sights], [s.pan for s in sights], [s.clone for s in sights], point)
        w = np.array([1.0 / s.sigma for s in sights])
        idx = pose_idx.reshape(-1)
        H_l = Z_l * w[:, None]
        Z_pose_w = Z_pose * w[:, None]  # H_p: block-diagonal, row i the whitened Z_pose of pose i
        nu = innovations * w
        Q, R = qr_complete(H_l)
        R_inv = inverse(R)  # R is upper triangular
        # Q^T H_p, column block i = Q[i]^T Z_pose_w[i] (the only non-zero row of H_p there).
        QH_p = (Q.T[:, :, None] * Z_pose_w[None, :, :]).reshape(n, 3 * n)
        port.add_block(key, point + R_inv @ (Q[:, :2].T @ nu), idx, -R_inv @ QH_p[:2], R_inv @ R_inv.T, first=point)
        return port.fuse_block(cand.source_id, "stored", idx, QH_p[2:], Q[:, 2:].T @ nu)

    def _ray_solution(self, port, sights: list[Sighting], start) -> np.ndarray | None:
        """Gauss-Newton point of the rays from the poses' latest estimates (the least-squares
        intersection), started at ``start``; ``None`` unless it lies in front of every camera
        within ``[r_min, r_max]``. The point is 2-D: each step solves its 2x2 normal equations
        in closed form, in scalar arithmetic (a candidate's ~17 rays: numpy's calls cost more
        than the arithmetic)."""
        rays = self._rays(port, sights)
        Lx, Ly = float(start[0]), float(start[1])
        cost, normal = _ray_residuals(rays, Lx, Ly)
        for _ in range(RAY_ITERATIONS):
            a, b, c, gx, gy, q_min, _, _ = normal
            det = a * c - b * b
            if not (det > 0.0 and math.isfinite(det)):  # parallel rays: no point
                return None
            sx, sy = (c * gx - b * gy) / det, (a * gy - b * gx) / det
            for _ in range(6):  # halve a step that does not lower the cost
                cost_new, normal_new = _ray_residuals(rays, Lx + sx, Ly + sy)
                if cost_new <= cost:
                    break
                sx, sy = 0.5 * sx, 0.5 * sy
            else:
                break
            Lx, Ly, normal, cost = Lx + sx, Ly + sy, normal_new, cost_new
            if math.hypot(sx, sy) < 1e-6 * math.sqrt(q_min):
                break
        *_, q_min, q_max, r_max = normal
        p = self.params
        if not (math.isfinite(Lx) and math.isfinite(Ly) and r_max < math.pi / 2
                and math.sqrt(q_min) >= p.r_min and math.sqrt(q_max) <= p.r_max):
            return None
        return np.array([Lx, Ly])

    def _rays(self, port, sights: list[Sighting]) -> list[tuple[float, float, float, float]]:
        """Per sighting: its ray's angle in the world (heading + pan + bearing) and its camera
        at the latest estimates, and its weight."""
        x = port.x[np.array([self._pose_idx(port, s) for s in sights], dtype=np.intp)].tolist()
        return [(psi + (s.pan + s.z), cx, cy, 1.0 / (s.sigma * s.sigma)) for (psi, cx, cy), s in zip(x, sights)]

#: Gauss-Newton iterations of a committed landmark's rays (a few suffice from the pair's point).
RAY_ITERATIONS = 10
#: Joint chi-square probability a marginalized candidate's rows must pass together (one
#: inconsistent id must not move the poses: per row, the filter's gate would let it in part).
MARGINALIZE_GATE = 0.99


def _ray_residuals(rays: list[tuple[float, float, float, float]], Lx: float, Ly: float,
                   _atan2=math.atan2, _wrap=wrap_float):
    """The rays' weighted squared residuals at ``(Lx, Ly)`` (``rays``: angle, camera x and y,
    weight) and what a Gauss-Newton step from there needs: ``(a, b, c, gx, gy)`` of its normal
    equations ``[[a, b], [b, c]] s = [gx, gy]`` (``J^T W J`` and ``-J^T W r``), and the least
    and largest squared distance and the largest absolute residual. (The underscored defaults
    are local names for the loop: global look-ups were a tenth of its cost.)"""
    cost = a = b = c = gx = gy = r_max = 0.0
    q_min, q_max = math.inf, 0.0
    for theta, cx, cy, w in rays:
        dx, dy = Lx - cx, Ly - cy
        r = _wrap(theta - _atan2(dy, dx))
        cost += w * r * r
        q = dx * dx + dy * dy
        # d residual / d L = [dy, -dx] / q; the signs are applied to b and gx (exact).
        zx, zy = dy / q, dx / q
        wx, wy = w * zx, w * zy
        a += wx * zx
        b += wx * zy
        c += wy * zy
        gx += wx * r
        gy += wy * r
        if q < q_min:
            q_min = q
        if q > q_max:
            q_max = q
        if r > r_max:
            r_max = r
        elif -r > r_max:
            r_max = -r
    return cost, (a, -b, c, -gx, gy, q_min, q_max, r_max)


def depth_evidence(rays: list[tuple[float, float, float, float]], point) -> float:
    """How much better ``rays`` (``_ray_residuals``' tuples) fit ``point`` than any point at
    infinity: the rise of their weighted squared residuals from ``point`` to the best common
    direction (a likelihood ratio, chi-square(1) if the depth were unknown). For a linear problem
    it is ``(rho / sigma_rho)^2``; unlike that, it does not trust a linearization at ``point``."""
    cost_point = _ray_residuals(rays, float(point[0]), float(point[1]))[0]
    theta0 = rays[0][0]
    offsets = [(wrap_float(theta - theta0), w) for theta, _, _, w in rays]
    mean = sum(o * w for o, w in offsets) / sum(w for _, w in offsets)
    return sum(w * (o - mean) ** 2 for o, w in offsets) - cost_point


def pair_score(c1, s1, c2, s2, sn, r1, r2, va, vb, P) -> float:
    """``trace(cov_relative)`` of a pair (``_PairBatch.arrays``) in closed form, from its rays'
    directions ``u = (c, s)``, ``sn = sin(theta2 - theta1)``, its ranges, its bearing variances
    and the joint covariance ``P`` (36 numbers, row-major) of ``[psi_a, x_a, y_a, psi_b, x_b,
    y_b]``. Since ``L_p1 + L_p2 = I``, the point relative to the newer camera moves by
    ``(A u2 - B u1) / sn`` with ``A = r1 t1 + n1 . (p_a - p_b)`` and ``B = r2 t2`` (``t``: each
    ray's angle error, heading and bearing); the trace is ``E|.|^2``."""
    var_t1, var_t2 = P[0] + va, P[21] + vb
    # q = n1 . (p_a - p_b), n1 = (-s1, c1): its variance and covariances with the headings.
    var_dx = P[7] + P[28] - 2.0 * P[10]
    var_dy = P[14] + P[35] - 2.0 * P[17]
    cov_dxdy = P[8] + P[29] - P[11] - P[16]
    var_q = s1 * s1 * var_dx - 2.0 * s1 * c1 * cov_dxdy + c1 * c1 * var_dy
    cov_t1_q = c1 * (P[2] - P[5]) - s1 * (P[1] - P[4])
    cov_t2_q = c1 * (P[15] - P[33]) - s1 * (P[9] - P[27])
    var_A = r1 * r1 * var_t1 + 2.0 * r1 * cov_t1_q + var_q
    var_B = r2 * r2 * var_t2
    cov_AB = r2 * (r1 * P[3] + cov_t2_q)
    return (var_A + var_B - 2.0 * (c1 * c2 + s1 * s2) * cov_AB) / (sn * sn)


@functools.lru_cache(maxsize=256)
def chi2_quantile(p: float, dof: int) -> float:
    """``scipy.stats.chi2.ppf(p, dof)``, the same arithmetic (scipy's own ``_ppf``), without
    importing scipy.stats: that import alone is 30 MB of the service's resident memory."""
    return float(2.0 * gammaincinv(dof / 2.0, p))


def qr_complete(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.qr(A, mode="complete")`` of a tall ``A`` (m x k), ``R`` as its k x k top: the
    same LAPACK calls (``dgeqrf``, ``dorgqr``; the same digits, tested) without the wrapper's
    overhead, which cost more than the factorization of a candidate's 17 x 2 rays."""
    m, k = A.shape
    qr, tau, _, info = dgeqrf(A)
    if info != 0:
        raise np.linalg.LinAlgError("qr: dgeqrf failed")
    a = np.zeros((m, m), order="F")
    a[:, :k] = qr
    Q, _, info = dorgqr(a, tau, overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError("qr: dorgqr failed")
    R = qr[:k].copy()
    for i in range(1, k):  # zero below the diagonal (np.triu's mask cost more for k = 2)
        R[i, :i] = 0.0
    # C order, as numpy returns it: the products of Q then take the same BLAS paths (digits).
    return np.ascontiguousarray(Q), R


def inverse(A: np.ndarray) -> np.ndarray:
    """``np.linalg.inv(A)``: the same LAPACK call (``dgesv`` on the identity; the same digits,
    tested) at a fifth of the wrapper's cost."""
    _, _, X, info = dgesv(A, _identity(A.shape[0]))
    if info != 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return X


@functools.lru_cache(maxsize=8)
def _identity(n: int) -> np.ndarray:
    eye = np.eye(n)
    eye.flags.writeable = False  # shared: dgesv copies it (overwrite_b=0)
    return eye


def _index(stored: list[Sighting], s: Sighting) -> int:
    return next(i for i, x in enumerate(stored) if x is s)


def _ray(x, pose_idx, s: Sighting) -> float:
    return x[pose_idx[0]] + s.pan + s.z


def _status(t, lid, reason) -> MeasurementStatus:
    return MeasurementStatus(t, lid, "initializer", NAN, NAN, NAN, NAN, False, reason)
