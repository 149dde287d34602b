"""The batch optimum: nonlinear least squares over the whole trajectory and map (docs/method.md#batch-optimum).

Variables: the vehicle state ``[psi, vx, vy, x, y]`` at ``t0`` and at every frame time (the
keyframes), and every landmark seen from at least two keyframes. Factors: a prior on the ``t0``
state, one preintegrated IMU factor between consecutive keyframes, one factor per bearing. It is
solved by Levenberg-Marquardt on an analytic sparse Jacobian.

Two references come from it: the full smoother (``smooth``: every bearing, past and future) and
the causal optimum (``smooth_prefixes``: the solution on data up to ``t``, read at ``t``), which
is what a causal filter can at best reach. A solve counts only if its chi-square is plausible
for its degrees of freedom (``chi2_bounds``), and a landmark is reported only if its solved rays
have the parallax to place it (``placeable``).

``cost`` is chi-square: the sum of squared whitened residuals (not half of it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.stats import chi2

from ..samples import BearingFrame, ImuSample
from . import bearing, vehicle
from .angles import wrap

#: Two rays closer than this to parallel give a point dominated by noise (the error grows as
#: 1 / sin(parallax)), or one at near-infinity that stalls the solver: such a landmark is dropped.
MIN_PARALLAX = math.radians(0.5)

#: A landmark is placed only if the rays from its solved camera positions to its solved point
#: spread over at least this many bearing sigmas (and MIN_PARALLAX): with less, its depth cannot
#: be told from infinity, and the solver may put it hundreds of km away (the initializers'
#: parallax significance test uses 3 sigma too).
PLACE_SIGMAS = 3.0

#: A solve counts only if its chi-square lies inside this two-sided interval of chi2(dof): the
#: optimizer also stops when it stalls in a wrong basin, and that is not a solution.
PLAUSIBLE_LEVEL = 0.999

#: Added, relative, to the diagonal of each preintegrated covariance. With a single IMU piece
#: between two keyframes the covariance has rank 3 (a held input ties dp to dv exactly); this
#: keeps it invertible (1 ppm of each variance: no visible change otherwise) and turns that
#: exact tie into a stiff one (about 1000x the weight of the other directions).
COV_JITTER = 1e-6


# --------------------------------------------------------------------------------------------
# Generic pieces, shared with the g2o solver.


#: SuperLU on a symmetric positive definite matrix: a symmetric fill-reducing ordering and no
#: pivoting off the diagonal (pivoting would undo the ordering: 10-100x the fill on a smoother).
_SPD_LU = dict(permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))


@dataclass(frozen=True)
class LmResult:
    x: np.ndarray
    cost: float
    initial_cost: float
    iterations: int
    converged: bool


def levenberg_marquardt(
    evaluate: Callable,
    x: np.ndarray,
    *,
    max_iterations: int = 30,
    ftol: float = 1e-9,
    xtol: float = 1e-10,
    normal: Callable | None = None,
) -> LmResult:
    """Minimize ``|r(x)|^2``; ``evaluate(x, True) -> (r, J)`` with ``J`` sparse, ``(x, False) -> r``.
    ``normal(J)``: ``J^T J`` (sparse, CSC) where the problem knows it cheaper than the product
    (a dense, constant prior block).

    Stops when an accepted step lowers the cost by less than ``ftol`` relative, when the step is
    below ``xtol`` relative to ``x``, or when no step lowers the cost at all (a minimum to
    rounding). Damping is Marquardt's ``lam * diag(H)``, so it does not care that some unknowns
    are radians and others metres.
    """
    x = np.array(x, dtype=float)
    r, J = evaluate(x, True)
    cost = initial = float(r @ r)
    lam, nu = 1e-6, 2.0  # start as Gauss-Newton; damp only when a step fails
    for it in range(1, max_iterations + 1):
        H = (J.T @ J).tocsc() if normal is None else normal(J)
        g = J.T @ r
        scale = np.maximum(H.diagonal(), 1e-12 * max(H.diagonal().max(), 1.0))
        while True:
            A = (H + sp.diags(lam * scale)).tocsc()
            try:
                dx = -splu(A, **_SPD_LU).solve(g)
            except RuntimeError:  # exactly singular: damp harder
                dx = None
            if dx is not None:
                r_new = evaluate(x + dx, False)
                cost_new = float(r_new @ r_new)
                if math.isfinite(cost_new) and cost_new <= cost:
                    break
            lam *= nu
            nu *= 2.0
            if lam > 1e12:  # no descent step exists at machine precision
                return LmResult(x, cost, initial, it, True)
        predicted = cost - float(np.sum(np.square(r + J @ dx)))
        rho = (cost - cost_new) / predicted if predicted > 0.0 else 0.0
        lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        nu = 2.0
        small_step = np.linalg.norm(dx) <= xtol * (np.linalg.norm(x) + xtol)
        small_gain = cost - cost_new <= ftol * cost
        x, cost = x + dx, cost_new
        r, J = evaluate(x, True)
        if small_step or small_gain:
            return LmResult(x, cost, initial, it, True)
    return LmResult(x, cost, initial, max_iterations, False)


def triangulate(origins: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray | None, str]:
    """Least-squares intersection of the rays ``origins[k] + r [cos angles[k], sin angles[k]]``.

    Minimizes the sum of squared perpendicular distances to the rays. Returns ``(point, "")``,
    or ``(None, reason)`` when the rays are too close to parallel (see ``MIN_PARALLAX``) or the
    point lies behind half of them or more.
    """
    origins = np.asarray(origins, dtype=float).reshape(-1, 2)
    angles = np.asarray(angles, dtype=float)
    n = np.column_stack([-np.sin(angles), np.cos(angles)])  # ray normals
    A = n.T @ n
    b = n.T @ np.einsum("ki,ki->k", n, origins)
    eig = np.linalg.eigvalsh(A)
    # For two rays at parallax alpha the eigenvalue ratio is tan^2(alpha / 2).
    if eig[0] < math.tan(0.5 * MIN_PARALLAX) ** 2 * eig[1]:
        return None, f"rays within {math.degrees(MIN_PARALLAX):.2g} deg of parallel"
    point = np.linalg.solve(A, b)
    u = np.column_stack([np.cos(angles), np.sin(angles)])
    # Most rays, not all: a sighting from very close flips sign with a small pose error (the
    # distance metric weighs near rays little), yet the point is sound. Two rays need both.
    in_front = np.count_nonzero(np.einsum("ki,ki->k", u, point - origins) > 0.0)
    if 2 * in_front <= len(angles):
        return None, "intersection behind most of the cameras"
    return point, ""


# --------------------------------------------------------------------------------------------
# IMU preintegration.


def preintegrate(inputs: np.ndarray, dts: np.ndarray, imu_density: np.ndarray):
    """IMU pieces between two keyframes, expressed in the frame of the first one.

    Returns ``delta = [dpsi, dv (2), dp (2)]`` and its covariance. In 2-D rotations commute, so
    ``R(psi_i)^T`` of what ``vehicle.propagate`` does from ``x_i`` is ``vehicle.propagate`` itself
    run from the zero state, with ``dp`` relative to ``p_i + v_i T``: the preintegration is exact,
    and so are its Jacobians for the covariance.
    """
    delta = np.zeros(vehicle.N_VEHICLE)
    cov = np.zeros((vehicle.N_VEHICLE, vehicle.N_VEHICLE))
    for u, dt in zip(inputs, dts):
        delta, F_x, F_u = vehicle.propagate(delta, u, dt)
        cov = F_x @ cov @ F_x.T + F_u @ vehicle.input_noise(imu_density, dt) @ F_u.T
    return delta, cov


def _compose(xi: np.ndarray, delta: np.ndarray, T: float) -> np.ndarray:
    """The state at the end of a preintegrated interval started from ``xi`` (dead reckoning)."""
    c, s = math.cos(xi[0]), math.sin(xi[0])
    R = np.array([[c, -s], [s, c]])
    return np.concatenate(
        [[xi[0] + delta[0]], xi[1:3] + R @ delta[1:3], xi[3:5] + xi[1:3] * T + R @ delta[3:5]]
    )


def _rot_t(c, s, a):
    """``R(psi)^T a`` for stacks of angles (given by cos, sin) and 2-vectors."""
    return np.column_stack([c * a[:, 0] + s * a[:, 1], -s * a[:, 0] + c * a[:, 1]])


def _perp_neg(q):
    """``-J q`` with ``J`` the 90 deg rotation: ``d(R(psi)^T a)/dpsi = -J R(psi)^T a``."""
    return np.column_stack([q[:, 1], -q[:, 0]])


# --------------------------------------------------------------------------------------------
# The problem.


@dataclass
class SmootherResult:
    times: np.ndarray  # (K+1,): t0, then every frame time
    states: np.ndarray  # (K+1, 5), psi wrapped to (-pi, pi]
    landmarks: dict[int, np.ndarray]
    cost: float  # chi-square at the solution
    dof: int  # residuals minus unknowns: cost ~ dof when the model fits and the basin is right
    initial_cost: float
    iterations: int
    converged: bool  # the optimizer stopped on a small step or gain (it also does when it stalls)
    dropped: dict[int, str] = field(default_factory=dict)  # landmark id -> why it was left out
    #: Landmarks solved but not reported: their solved rays lack the parallax to place them.
    unplaced: dict[int, str] = field(default_factory=dict)
    unplaced_points: dict[int, np.ndarray] = field(default_factory=dict)  # where they were solved
    #: When asked for (``covariances=True``): every solved landmark's marginal covariance (placed
    #: and unplaced), see ``landmark_covariances``; empty when the curvature is singular.
    landmark_covariances: dict[int, np.ndarray] = field(default_factory=dict)
    chi2_bounds: tuple[float, float] = (0.0, math.inf)

    @property
    def plausible(self) -> bool:
        """The chi-square is inside its 99.9% interval for the degrees of freedom."""
        return self.chi2_bounds[0] <= self.cost <= self.chi2_bounds[1]

    @property
    def ok(self) -> bool:
        """Converged to a plausible minimum: only such a solve counts as a reference."""
        return self.converged and self.plausible

    @property
    def failure(self) -> str:
        """Why the solve does not count ("" if it does)."""
        if not self.plausible:
            d = max(self.dof, 1)
            lo, hi = self.chi2_bounds
            return f"chi2/dof {self.cost / d:.2f} outside [{lo / d:.2f}, {hi / d:.2f}]"
        return "" if self.converged else f"not converged in {self.iterations} iterations"


def chi2_bounds(dof: int, level: float = PLAUSIBLE_LEVEL) -> tuple[float, float]:
    """Two-sided ``level`` interval of a chi-square with ``dof`` degrees of freedom."""
    if dof < 1:
        return 0.0, math.inf
    a = 0.5 * (1.0 - level)
    return float(chi2.ppf(a, dof)), float(chi2.isf(a, dof))


def solved_parallax(cameras: np.ndarray, point: np.ndarray) -> float:
    """The widest angle (rad) between the rays from ``cameras`` (n, 2) to ``point``."""
    d = np.asarray(point, dtype=float) - np.asarray(cameras, dtype=float).reshape(-1, 2)
    a = np.arctan2(d[:, 1], d[:, 0])
    rel = wrap(a - a[0])
    return float(rel.max() - rel.min())


def placeable(parallax: float, sigma: float) -> bool:
    """Whether rays spread over ``parallax`` (rad) with bearing noise ``sigma`` place a point."""
    return parallax >= max(MIN_PARALLAX, PLACE_SIGMAS * sigma)


class SmootherProblem:
    """Residuals and analytic Jacobian of the smoothing problem; built by ``build_problem``.

    Unknowns ``x``: the ``K+1`` states (5 each), then the landmarks in ``landmark_ids`` order
    (2 each). Residual rows: ``rows_prior``, ``rows_imu`` (5 per interval), ``rows_bearing``.
    """

    def __init__(self, times, x0, W0, deltas, Ts, W_imu, b_key, b_lm, b_z, b_pan, b_w, landmark_ids):
        self.times = times
        self.landmark_ids = landmark_ids
        self._x0, self._W0 = x0, W0
        self._deltas, self._Ts, self._W = deltas, Ts, W_imu
        self._b_key, self._b_lm, self._b_z, self._b_pan, self._b_w = b_key, b_lm, b_z, b_pan, b_w
        K = len(Ts)
        self.n_states = K + 1
        self.n = 5 * (K + 1) + 2 * len(landmark_ids)
        nb = len(b_z)
        self.rows_prior = slice(0, 5)
        self.rows_imu = slice(5, 5 + 5 * K)
        self.rows_bearing = slice(5 + 5 * K, 5 + 5 * K + nb)
        self.m = 5 + 5 * K + nb
        # Fixed sparsity pattern, in the order ``evaluate`` lays out the values.
        i5 = np.arange(5)
        prior_r, prior_c = np.repeat(i5, 5), np.tile(i5, 5)
        k = np.arange(K)[:, None, None]
        a, b = np.arange(5)[None, :, None], np.arange(5)[None, None, :]
        imu_r = np.broadcast_to(5 + 5 * k + a, (K, 5, 5))
        imu_ci = np.broadcast_to(5 * k + b, (K, 5, 5))
        imu_rows = np.concatenate([imu_r, imu_r], axis=2).ravel()
        imu_cols = np.concatenate([imu_ci, imu_ci + 5], axis=2).ravel()
        brow = np.repeat(self.rows_bearing.start + np.arange(nb), 5)
        lm_col = 5 * (K + 1) + 2 * b_lm
        bcol = np.column_stack(
            [5 * b_key + vehicle.PSI, 5 * b_key + vehicle.X, 5 * b_key + vehicle.Y, lm_col, lm_col + 1]
        ).ravel()
        self._rows = np.concatenate([prior_r, imu_rows, brow])
        self._cols = np.concatenate([prior_c, imu_cols, bcol])

    def split(self, x: np.ndarray):
        """``x`` as ``(states (K+1, 5), landmarks (N, 2))`` views."""
        ns = 5 * self.n_states
        return x[:ns].reshape(-1, 5), x[ns:].reshape(-1, 2)

    def evaluate(self, x: np.ndarray, jacobian: bool = False):
        X, L = self.split(x)
        # Prior.
        e0 = X[0] - self._x0
        e0[vehicle.PSI] = wrap(e0[vehicle.PSI])
        r_prior = self._W0 @ e0
        # IMU factors: r = [psi_j - psi_i - dpsi, Rt (v_j - v_i) - dv, Rt (p_j - p_i - v_i T) - dp].
        Xi, Xj, D, T = X[:-1], X[1:], self._deltas, self._Ts
        c, s = np.cos(Xi[:, 0]), np.sin(Xi[:, 0])
        qv = _rot_t(c, s, Xj[:, 1:3] - Xi[:, 1:3])
        qp = _rot_t(c, s, Xj[:, 3:5] - Xi[:, 3:5] - Xi[:, 1:3] * T[:, None])
        e = np.column_stack([wrap(Xj[:, 0] - Xi[:, 0] - D[:, 0]), qv - D[:, 1:3], qp - D[:, 3:5]])
        r_imu = np.einsum("kab,kb->ka", self._W, e).ravel()
        Xk, lms = X[self._b_key], L[self._b_lm]
        r_b, b_vals = bearing_residuals(Xk[:, vehicle.PSI], Xk[:, vehicle.X], Xk[:, vehicle.Y], lms,
                                        self._b_z, self._b_pan, self._b_w, jacobian)
        if not jacobian:
            return np.concatenate([r_prior, r_imu, r_b])
        r = np.concatenate([r_prior, r_imu, r_b])
        K = len(T)
        Rt = np.empty((K, 2, 2))
        Rt[:, 0, 0], Rt[:, 0, 1], Rt[:, 1, 0], Rt[:, 1, 1] = c, s, -s, c
        R_xi = np.zeros((K, 5, 5))  # dr/dx_i
        R_xj = np.zeros((K, 5, 5))  # dr/dx_j
        R_xi[:, 0, 0], R_xj[:, 0, 0] = -1.0, 1.0
        R_xi[:, 1:3, 0] = _perp_neg(qv)
        R_xi[:, 1:3, 1:3], R_xj[:, 1:3, 1:3] = -Rt, Rt
        R_xi[:, 3:5, 0] = _perp_neg(qp)
        R_xi[:, 3:5, 1:3] = -Rt * T[:, None, None]
        R_xi[:, 3:5, 3:5], R_xj[:, 3:5, 3:5] = -Rt, Rt
        imu_vals = np.concatenate([self._W @ R_xi, self._W @ R_xj], axis=2).ravel()
        vals = np.concatenate([self._W0.ravel(), imu_vals, b_vals])
        J = sp.csr_matrix((vals, (self._rows, self._cols)), shape=(self.m, self.n))
        return r, J


def bearing_residuals(psi, px, py, lms, z, pan, w, jacobian: bool):
    """Whitened bearing residuals ``w wrap(z - h)`` of landmarks ``lms`` (m, 2) seen from poses
    ``(psi, px, py)`` (m each), vectorized (``bearing.predict`` per row, the same formulas), and
    with ``jacobian`` their derivatives by ``[psi, x, y, xl, yl]``, flattened row by row (else None).
    A landmark on a camera has no bearing: its residual is infinite (no solution lands there),
    and its Jacobian an error."""
    dx, dy = lms[:, 0] - px, lms[:, 1] - py
    h = wrap(np.arctan2(dy, dx) - psi - pan)
    r = w * wrap(z - h)
    q = dx * dx + dy * dy
    degenerate = q < 1e-18
    if not jacobian:
        r[degenerate] = math.inf
        return r, None
    # r = w wrap(z - h): dr = -w dh, with dh/d[psi, x, y, xl, yl] = [-1, dy/q, -dx/q, -dy/q, dx/q].
    if np.any(degenerate):
        raise ValueError("bearing undefined: a landmark coincides with a camera")
    B = np.column_stack([-np.ones_like(q), dy / q, -dx / q, -dy / q, dx / q])
    return r, -(w[:, None] * B).ravel()


def _as_array(name, value, shape):
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a numeric array of shape {shape}") from None
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite")
    return a


def _whitener(name, cov):
    """``W`` with ``W^T W = cov^-1`` (``W = chol(cov)^-1``)."""
    if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-15):
        raise ValueError(f"{name}: must be symmetric")
    try:
        return np.linalg.inv(np.linalg.cholesky(cov))
    except np.linalg.LinAlgError:
        raise ValueError(f"{name}: must be positive definite") from None


def _timeline(imu_t: np.ndarray, t0: float, frame_t: np.ndarray):
    """Cut ``(t0, t_K]`` at every IMU sample and frame time.

    Returns per piece ``(dt, imu index, keyframe interval index)``. A sample holds over the interval
    ending at its timestamp, so a piece ``(a, b]`` takes the first sample at or after ``b``; a
    frame inside a sample's interval splits it, with that sample's inputs on both parts.
    """
    inner = imu_t[(imu_t > t0) & (imu_t < frame_t[-1])]
    ends = np.union1d(inner, frame_t)
    dts = np.diff(np.concatenate([[t0], ends]))
    src = np.searchsorted(imu_t, ends, side="left")
    interval = np.searchsorted(frame_t, ends, side="left")
    return dts, src, interval


@dataclass(frozen=True)
class _Data:
    """A run's data, validated and preintegrated once; any prefix of it is assembled from this."""

    times: np.ndarray  # (K+1,): t0, then every frame time
    x0: np.ndarray
    W0: np.ndarray
    deltas: np.ndarray  # (K, 5) preintegrated IMU between keyframes
    Ts: np.ndarray  # (K,)
    W_imu: np.ndarray  # (K, 5, 5)
    # Sightings, sorted by (landmark id, keyframe): keyframe index 1..K, id, bearing, pan, weight.
    s_key: np.ndarray
    s_lid: np.ndarray
    s_z: np.ndarray
    s_pan: np.ndarray
    s_w: np.ndarray

    @property
    def n_frames(self) -> int:
        return len(self.Ts)

    def dead_reckoning(self, start: np.ndarray, k0: int, k1: int) -> np.ndarray:
        """States at keyframes ``k0..k1`` composed from ``start`` (the state at ``k0``)."""
        states = np.empty((k1 - k0 + 1, 5))
        states[0] = start
        for n, k in enumerate(range(k0, k1)):
            states[n + 1] = _compose(states[n], self.deltas[k], self.Ts[k])
        return states


def _prepare(imu, frames, *, t0, x0, P0, imu_density, sigma_bearing) -> _Data:
    """Validate the data and preintegrate the IMU between consecutive frames."""
    if not isinstance(t0, (int, float)) or isinstance(t0, bool) or not math.isfinite(t0):
        raise ValueError(f"t0: expected a finite number, got {t0!r}")
    x0 = _as_array("x0", x0, (5,))
    P0 = _as_array("P0", P0, (5, 5))
    W0 = _whitener("P0", P0)
    imu_density = _as_array("imu_density", imu_density, (3,))
    if np.any(imu_density <= 0.0):
        raise ValueError("imu_density: every density must be > 0 (it weighs the IMU factors)")
    if not (isinstance(sigma_bearing, (int, float)) and math.isfinite(sigma_bearing) and sigma_bearing > 0):
        raise ValueError(f"sigma_bearing: expected a finite number > 0, got {sigma_bearing!r}")
    if any(not isinstance(s, ImuSample) for s in imu):
        raise ValueError("imu: every item must be an ImuSample")
    if any(not isinstance(f, BearingFrame) for f in frames):
        raise ValueError("frames: every item must be a BearingFrame")
    if len(frames) == 0:
        raise ValueError("frames: need at least one frame")
    imu_t = np.array([s.t for s in imu])
    imu_u = np.array([[s.wz, s.fx, s.fy] for s in imu]).reshape(-1, 3)
    frame_t = np.array([f.t for f in frames])
    if np.any(np.diff(imu_t) <= 0.0):
        k = int(np.argmax(np.diff(imu_t) <= 0.0)) + 1
        raise ValueError(f"imu: timestamps must increase strictly (sample {k} at {imu_t[k]} s)")
    if np.any(np.diff(frame_t) <= 0.0):
        k = int(np.argmax(np.diff(frame_t) <= 0.0)) + 1
        raise ValueError(f"frames: timestamps must increase strictly (frame {k} at {frame_t[k]} s)")
    if frame_t[0] <= t0:
        raise ValueError(f"frames: the first frame ({frame_t[0]} s) must come after t0 ({t0} s)")
    if len(imu_t) == 0 or imu_t[-1] < frame_t[-1]:
        end = imu_t[-1] if len(imu_t) else None
        raise ValueError(f"imu: ends at {end} s, before the last frame at {frame_t[-1]} s")

    K = len(frames)
    dts, src, interval = _timeline(imu_t, t0, frame_t)
    deltas = np.empty((K, 5))
    covs = np.empty((K, 5, 5))
    bounds = np.searchsorted(interval, np.arange(K + 1))
    for k in range(K):
        piece = slice(bounds[k], bounds[k + 1])
        deltas[k], covs[k] = preintegrate(imu_u[src[piece]], dts[piece], imu_density)
    diag = np.einsum("kii->ki", covs)
    covs[:, range(5), range(5)] += COV_JITTER * diag
    W_imu = np.linalg.inv(np.linalg.cholesky(covs))
    Ts = np.diff(np.concatenate([[t0], frame_t]))

    rows = []
    for k, f in enumerate(frames, start=1):
        w = 1.0 / (f.sigma if f.sigma is not None else sigma_bearing)
        rows += [(lid, k, z, f.pan, w) for lid, z in f.obs]
    b = np.array(rows, dtype=float).reshape(-1, 5)
    b = b[np.lexsort((b[:, 1], b[:, 0]))]
    return _Data(
        times=np.concatenate([[t0], frame_t]),
        x0=x0,
        W0=W0,
        deltas=deltas,
        Ts=Ts,
        W_imu=W_imu,
        s_key=b[:, 1].astype(int),
        s_lid=b[:, 0].astype(int),
        s_z=b[:, 2],
        s_pan=b[:, 3],
        s_w=b[:, 4],
    )


def _assemble(data: _Data, K: int, states: np.ndarray, initial_landmarks: dict):
    """The problem over the first ``K`` frames, started from ``states`` ``(K+1, 5)``."""
    mask = data.s_key <= K
    key, lid, z, pan, w = data.s_key[mask], data.s_lid[mask], data.s_z[mask], data.s_pan[mask], data.s_w[mask]
    ids_seen, first, counts = np.unique(lid, return_index=True, return_counts=True)
    dropped: dict[int, str] = {}
    landmarks: dict[int, np.ndarray] = {}
    for l, a, c in zip(ids_seen.tolist(), first.tolist(), counts.tolist()):
        if c < 2:  # one sighting per frame, so this counts distinct keyframes
            dropped[l] = "seen from fewer than 2 poses"
            continue
        if l in initial_landmarks:
            landmarks[l] = _as_array(f"initial_landmarks[{l}]", initial_landmarks[l], (2,))
            continue
        rows = slice(a, a + c)
        keys = key[rows]
        rays = wrap(states[keys, vehicle.PSI] + pan[rows] + z[rows])
        point, reason = triangulate(states[keys][:, [vehicle.X, vehicle.Y]], rays)
        if point is None:
            dropped[l] = reason
        else:
            landmarks[l] = point
    ids = sorted(landmarks)
    keep = np.isin(lid, ids)
    problem = SmootherProblem(
        times=data.times[: K + 1],
        x0=data.x0,
        W0=data.W0,
        deltas=data.deltas[:K],
        Ts=data.Ts[:K],
        W_imu=data.W_imu[:K],
        b_key=key[keep],
        b_lm=np.searchsorted(np.array(ids, dtype=int), lid[keep]),
        b_z=z[keep],
        b_pan=pan[keep],
        b_w=w[keep],
        landmark_ids=ids,
    )
    x_init = np.concatenate([states.ravel(), np.array([landmarks[i] for i in ids]).reshape(-1)])
    return problem, x_init, dropped


def build_problem(
    imu: Sequence[ImuSample],
    frames: Sequence[BearingFrame],
    *,
    t0: float,
    x0: np.ndarray,
    P0: np.ndarray,
    imu_density: np.ndarray,
    sigma_bearing: float,
    initial_states: np.ndarray | None = None,
    initial_landmarks: dict[int, np.ndarray] | None = None,
) -> tuple[SmootherProblem, np.ndarray, dict[int, str]]:
    """Validate the data, preintegrate, and set up the problem.

    Returns ``(problem, x_init, dropped)``. See ``smooth`` for the arguments.
    """
    data = _prepare(imu, frames, t0=t0, x0=x0, P0=P0, imu_density=imu_density, sigma_bearing=sigma_bearing)
    K = data.n_frames
    if initial_states is None:
        states = data.dead_reckoning(data.x0, 0, K)
    else:
        states = _as_array("initial_states", initial_states, (K + 1, 5))
    return _assemble(data, K, states, dict(initial_landmarks or {}))


#: Right-hand sides solved at once for the landmarks' marginals (even: a landmark's two columns
#: stay together); bounds the memory to n x this many numbers.
_MARGINAL_COLUMNS = 64


def landmark_covariances(problem: SmootherProblem, x: np.ndarray) -> dict[int, np.ndarray]:
    """Each landmark's marginal covariance at ``x``: its 2 x 2 block of ``(J^T J)^-1``.

    At the solution this is the Laplace approximation of the posterior (Gauss-Newton curvature,
    the residuals' second derivatives left out, as a filter's linearization leaves them): what the
    best estimate's own Gaussian says of its landmarks, the yardstick of a filter's landmark
    NEES. Empty when the curvature is singular or the solve is not finite; a landmark whose block
    is not positive definite (rounding on a nearly singular curvature) is left out.
    """
    _, J = problem.evaluate(x, True)
    try:
        lu = splu((J.T @ J).tocsc(), **_SPD_LU)
    except RuntimeError:  # exactly singular: an unobservable direction
        return {}
    ns = 5 * problem.n_states
    n_lm = 2 * len(problem.landmark_ids)
    out: dict[int, np.ndarray] = {}
    for start in range(0, n_lm, _MARGINAL_COLUMNS):
        cols = np.arange(start, min(start + _MARGINAL_COLUMNS, n_lm))
        E = np.zeros((problem.n, len(cols)))
        E[ns + cols, np.arange(len(cols))] = 1.0
        block = lu.solve(E)[ns + start:ns + start + len(cols)]
        if not np.all(np.isfinite(block)):
            return {}
        for c in range(0, len(cols), 2):
            C = block[c:c + 2, c:c + 2]
            C = 0.5 * (C + C.T)
            if C[0, 0] > 0.0 and C[0, 0] * C[1, 1] - C[0, 1] ** 2 > 0.0:
                out[problem.landmark_ids[(start + c) // 2]] = C
    return out


def _solve(problem: SmootherProblem, x_init, dropped, max_iterations: int, ftol: float = 1e-9,
           covariances: bool = False) -> SmootherResult:
    sol = levenberg_marquardt(problem.evaluate, x_init, max_iterations=max_iterations, ftol=ftol)
    X, L = problem.split(sol.x)
    states = X.copy()
    states[:, vehicle.PSI] = wrap(states[:, vehicle.PSI])
    # Re-check every landmark's parallax on the solved geometry: the check before the solve saw
    # noisy rays from the initial trajectory.
    cams = X[problem._b_key][:, [vehicle.X, vehicle.Y]]
    bounds = np.searchsorted(problem._b_lm, np.arange(len(problem.landmark_ids) + 1))
    landmarks, unplaced, unplaced_points = {}, {}, {}
    for n, lid in enumerate(problem.landmark_ids):
        rows = slice(bounds[n], bounds[n + 1])
        par = solved_parallax(cams[rows], L[n])
        sigma = 1.0 / float(np.median(problem._b_w[rows]))
        if placeable(par, sigma):
            landmarks[lid] = L[n].copy()
        else:
            unplaced[lid] = f"solved parallax {math.degrees(par):.2f} deg < {math.degrees(max(MIN_PARALLAX, PLACE_SIGMAS * sigma)):.2f} deg"
            unplaced_points[lid] = L[n].copy()
    dof = problem.m - problem.n
    return SmootherResult(
        times=problem.times,
        states=states,
        landmarks=landmarks,
        cost=sol.cost,
        dof=dof,
        initial_cost=sol.initial_cost,
        iterations=sol.iterations,
        converged=sol.converged,
        dropped=dropped,
        unplaced=unplaced,
        unplaced_points=unplaced_points,
        landmark_covariances=landmark_covariances(problem, sol.x) if covariances else {},
        chi2_bounds=chi2_bounds(dof),
    )


def _check_iterations(max_iterations) -> None:
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or max_iterations < 1:
        raise ValueError(f"max_iterations: expected an integer >= 1, got {max_iterations!r}")


def smooth(
    imu: Sequence[ImuSample],
    frames: Sequence[BearingFrame],
    *,
    t0: float,
    x0: np.ndarray,
    P0: np.ndarray,
    imu_density: np.ndarray,
    sigma_bearing: float,
    initial_states: np.ndarray | None = None,
    initial_landmarks: dict[int, np.ndarray] | None = None,
    max_iterations: int = 30,
    covariances: bool = False,
) -> SmootherResult:
    """The maximum a posteriori trajectory and map given all the data.

    ``x0``, ``P0``: the prior on the state at ``t0``. ``imu``: time-sorted samples, each holding
    over the interval ending at its timestamp; those at or before ``t0`` are ignored, and they must
    reach the last frame. ``frames``: time-sorted, after ``t0``. ``imu_density``: white-noise
    densities ``[gyro (rad/s/sqrt(Hz)), accel x, accel y (m/s^2/sqrt(Hz))]``. ``sigma_bearing``
    (rad) unless a frame sets its own. ``initial_states`` ``(K+1, 5)`` at ``t0`` and the frame
    times, else dead reckoning from ``x0``; landmarks missing from ``initial_landmarks`` are
    triangulated from the initial trajectory. Landmarks seen from fewer than two keyframes, or
    that cannot be triangulated, are left out and listed in ``dropped``; those solved without the
    parallax to place them are listed in ``unplaced``. Check ``ok`` before using the result.
    ``covariances``: also each solved landmark's marginal covariance (``landmark_covariances``).
    """
    _check_iterations(max_iterations)
    problem, x_init, dropped = build_problem(
        imu,
        frames,
        t0=t0,
        x0=x0,
        P0=P0,
        imu_density=imu_density,
        sigma_bearing=sigma_bearing,
        initial_states=initial_states,
        initial_landmarks=initial_landmarks,
    )
    return _solve(problem, x_init, dropped, max_iterations, covariances=covariances)


#: Prefix solves stop once an accepted step gains less than this, relative. The last steps of a
#: warm start creep along the flat depth of newly seen landmarks; measured on webmap seed 5000,
#: 1e-6 moves the causal optimum's position RMSE by 0.1% against 1e-9, at 60% of the cost.
PREFIX_FTOL = 1e-6


@dataclass
class PrefixSolution:
    """The smoothing solution on the first ``frames`` frames, read at its last frame."""

    frames: int
    t: float
    state: np.ndarray  # (5,) at t: the causal optimum's estimate
    cost: float
    dof: int
    ok: bool
    failure: str
    iterations: int
    start: str  # "warm" (the previous prefix's solution) or "fallback" (the given trajectory)
    #: The whole solution, kept for the last prefix only (on the whole run it is a full smoother).
    result: SmootherResult | None = None


def smooth_prefixes(
    imu: Sequence[ImuSample],
    frames: Sequence[BearingFrame],
    ends: Sequence[int],
    *,
    t0: float,
    x0: np.ndarray,
    P0: np.ndarray,
    imu_density: np.ndarray,
    sigma_bearing: float,
    fallback_states: np.ndarray | None = None,
    max_iterations: int = 30,
    covariances: bool = False,
) -> list[PrefixSolution]:
    """The causal optimum: the smoothing solution on each prefix ``frames[:k]`` for ``k`` in
    ``ends`` (increasing), read at its last frame, so the estimate at ``t`` uses data up to ``t``.

    Each prefix starts from the previous prefix's solution extended by dead reckoning. When
    ``fallback_states`` ``(K+1, 5)`` is given (e.g. a filter's trajectory), a second start from
    it is solved too when the warm start fails or when it starts below the warm solution's cost,
    and the lower cost is kept. ``covariances``: the last prefix's solution (a full smoother's)
    carries its landmarks' marginal covariances.
    """
    _check_iterations(max_iterations)
    data = _prepare(imu, frames, t0=t0, x0=x0, P0=P0, imu_density=imu_density, sigma_bearing=sigma_bearing)
    ends = [int(k) for k in ends]
    if any(not 1 <= k <= data.n_frames for k in ends) or any(b <= a for a, b in zip(ends, ends[1:])):
        raise ValueError(f"ends: expected increasing frame counts in [1, {data.n_frames}]")
    if fallback_states is not None:
        fallback_states = _as_array("fallback_states", fallback_states, (data.n_frames + 1, 5))
    out: list[PrefixSolution] = []
    prev: SmootherResult | None = None
    prev_k = 0
    for k in ends:
        if prev is None:
            states = data.dead_reckoning(data.x0, 0, k)
            lms: dict = {}
        else:
            states = np.vstack([prev.states, data.dead_reckoning(prev.states[-1], prev_k, k)[1:]])
            lms = prev.landmarks
        cov = covariances and k == ends[-1]
        problem, x_warm, dropped = _assemble(data, k, states, lms)
        res, start = _solve(problem, x_warm, dropped, max_iterations, PREFIX_FTOL, cov), "warm"
        if fallback_states is not None:
            problem, x_fb, dropped = _assemble(data, k, fallback_states[: k + 1], {})
            r0 = problem.evaluate(x_fb)
            if not res.ok or float(r0 @ r0) < res.cost:
                alt = _solve(problem, x_fb, dropped, max_iterations, PREFIX_FTOL, cov)
                if alt.cost < res.cost:
                    res, start = alt, "fallback"
        out.append(PrefixSolution(k, float(res.times[-1]), res.states[-1].copy(), res.cost, res.dof,
                                  res.ok, res.failure, res.iterations, start))
        prev, prev_k = res, k
    out[-1].result = prev
    return out
