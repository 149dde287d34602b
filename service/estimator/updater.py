"""Measurement updates: sparse rows, gating, one joint EKF correction, a status per row.

A row is one scalar bearing whose Jacobian is non-zero only at a few state indices. The frame's
rows are gated one by one on their marginal innovation variance, then the accepted ones are
fused together: ``PHt = P[:, idx] H^T`` is O(n k) and the covariance change is the rank-m
``P -= W W^T`` with ``W = PHt L^-T`` (``L L^T = S``), applied to the one triangle the state
stores, so a frame costs O(n^2 m), never O(n^3), and touches half the covariance once.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.linalg.lapack import dtrtrs

from .state import State, StateError, cholesky_lower


@dataclass(slots=True)
class Row:
    """One scalar measurement: ``innovation ~ H[idx] dx + noise(R)``."""

    source_id: int  # landmark / track id
    kind: str  # "landmark", "stored", "inverse-depth"
    idx: np.ndarray  # state indices where H is non-zero
    H: np.ndarray  # values at idx
    innovation: float
    R: float
    #: False: not fused (status reason "nonlinear"): the bearing's own landmark is too uncertain
    #: along it for a linearized update (``bearing.linear_enough``).
    linear: bool = True


@dataclass(frozen=True, slots=True)
class MeasurementStatus:
    """What happened to one measurement, as an autopilot's aid-source status record."""

    t: float
    source_id: int
    kind: str
    innovation: float
    innovation_variance: float
    nis: float  # innovation^2 / variance
    test_ratio: float  # nis / gate: > 1 means rejected by the gate
    fused: bool
    reason: str  # "fused", "gate", or why not


#: ``refine(cols, P[:, cols], H, nu, R, rows, dx) -> dx``: a better mean correction than the EKF
#: step ``dx`` of the accepted ``rows`` (``H``, ``nu``, ``R`` theirs; ``iterated.refine``); the
#: covariance change is the step's.
MeanRefiner = Callable[..., np.ndarray]


def fuse(state: State, rows: list[Row], gate: float, t: float,
         refine: MeanRefiner | None = None) -> list[MeasurementStatus]:
    """Gate and fuse ``rows`` jointly; the state is changed only if every check has passed."""
    if not rows:
        return []
    n = state.n
    m = len(rows)
    # Dense-in-columns H restricted to the union of touched indices.
    flat_idx = np.concatenate([r.idx for r in rows])
    # The sorted distinct indices and each one's place among them (np.unique's answer, from a
    # mask over the state: fewer calls for a frame's few rows).
    touched = np.zeros(n, dtype=np.intp)
    touched[flat_idx] = 1
    cols = np.flatnonzero(touched)
    where = (np.cumsum(touched) - 1)[flat_idx]
    row_of = np.repeat(np.arange(m), [len(r.idx) for r in rows])
    # Sums repeated (row, column) entries in order from zero, as np.add.at does, at a fraction
    # of its call overhead.
    H = np.bincount(row_of * cols.size + where, weights=np.concatenate([r.H for r in rows]),
                    minlength=m * cols.size).reshape(m, cols.size)
    row_refine = None
    if refine is not None:
        def row_refine(cols, Pc, H, nu, R, accepted, dx):
            return refine(cols, Pc, H, nu, R, [rows[i] for i in accepted.tolist()], dx)
    linear = None if all(r.linear for r in rows) else np.array([r.linear for r in rows])
    return _fuse(state, cols, H, np.array([r.R for r in rows]), np.array([r.innovation for r in rows]),
                 [(r.source_id, r.kind) for r in rows], gate, t, row_refine, linear)


def fuse_block(state: State, source_id: int, kind: str, idx, H: np.ndarray, innovations: np.ndarray,
               gate: float, t: float) -> list[MeasurementStatus]:
    """``fuse`` of rows of one source with unit noise (whitened), given densely: ``H`` (m, k)
    over the distinct state indices ``idx`` (k,). The same arithmetic as the rows one by one,
    without a ``Row`` each (a committed landmark's rays: 15 rows of 48 entries)."""
    idx = np.asarray(idx, dtype=np.intp)
    m = H.shape[0]
    if m == 0:
        return []
    order = np.argsort(idx)
    cols = idx[order]
    if cols.size > 1 and not (cols[1:] > cols[:-1]).all():
        raise StateError("fuse_block: repeated state indices")
    return _fuse(state, cols, H[:, order], np.ones(m), np.asarray(innovations, dtype=float),
                 [(source_id, kind)] * m, gate, t)


def _fuse(state: State, cols: np.ndarray, H: np.ndarray, R: np.ndarray, nu: np.ndarray, sources: list,
          gate: float, t: float, refine=None, linear: np.ndarray | None = None) -> list[MeasurementStatus]:
    """Gate and fuse the rows ``H`` (m, len(cols)) over the sorted distinct state indices
    ``cols``, with noise variances ``R`` and innovations ``nu``; ``sources``: (source id, kind)
    of each row. ``refine(cols, P[:, cols], H, nu, R, accepted, dx)``: of the accepted rows (their
    indices ``accepted``), a better mean correction than the EKF step ``dx``."""
    n = state.n
    m = H.shape[0]
    Pc = state.columns(cols)
    PHt = Pc @ H.T  # (n, m)
    S = H @ PHt[cols, :]
    S.flat[:: m + 1] += R
    var = S.diagonal().copy()
    if not (np.isfinite(S).all() and (var > 0.0).all() and np.isfinite(nu).all()):
        raise StateError("innovation covariance is not finite and positive")
    nis = nu * nu / var
    accept = nis <= gate
    if linear is None:
        reasons = ["fused" if ok else "gate" for ok in accept.tolist()]
    else:  # rows marked nonlinear are not fused, whatever their NIS
        accept &= linear
        reasons = ["fused" if ok else ("gate" if lin else "nonlinear") for ok, lin in zip(accept.tolist(), linear.tolist())]
    statuses = [
        MeasurementStatus(t, sid, kind, nu_i, var_i, nis_i, ratio_i, ok_i, why)
        for (sid, kind), nu_i, var_i, nis_i, ratio_i, ok_i, why in zip(
            sources, nu.tolist(), var.tolist(), nis.tolist(), (nis / gate).tolist(), accept.tolist(), reasons)
    ]
    if accept.all():
        a = None  # every row: no index (the common case)
    else:
        a = np.flatnonzero(accept)
        if a.size == 0:
            return statuses
        S, PHt, nu = S[np.ix_(a, a)], PHt[:, a], nu[a]
    L = cholesky_lower(S)
    if L is None:
        raise StateError("innovation covariance is not positive definite")
    # K = PHt S^-1 = W L^-1, so K PHt^T = W W^T and K nu = W (L^-1 nu).
    W = _solve_lower(L, PHt.T).T  # (n, m_a)
    dx = W @ _solve_lower(L, nu)
    if refine is not None:
        a = np.arange(m) if a is None else a
        dx = refine(cols, Pc, H[a], nu, R[a], a, dx)
    if not (np.isfinite(W).all() and np.isfinite(dx).all()):
        raise StateError("non-finite Kalman gain")
    assert W.shape[0] == n
    state.apply_correction(dx, W)  # made contiguous there, or joined to a deferred W by one copy
    return statuses


def _solve_lower(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``L^-1 b`` for the lower-triangular ``L``: the LAPACK call
    ``scipy.linalg.solve_triangular`` makes (the same result), without its validation's overhead,
    which cost more than the solve for a frame's few rows."""
    x, info = dtrtrs(L.T, b, lower=0, trans=1)
    if info != 0:
        raise StateError("innovation covariance is singular")
    return x
