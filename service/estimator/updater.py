"""Measurement updates: sparse rows, gating, one joint EKF correction, a status per row.

A row is one scalar bearing whose Jacobian is non-zero only at a few state indices. The frame's
rows are gated one by one on their marginal innovation variance, then the accepted ones are
fused together: ``PHt = P[:, idx] H^T`` is O(n k) and the covariance change is the rank-m
``P -= W W^T`` with ``W = PHt L^-T`` (``L L^T = S``), applied to the one triangle the state
stores, so a frame costs O(n^2 m), never O(n^3), and touches half the covariance once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular

from .state import State, StateError


@dataclass(slots=True)
class Row:
    """One scalar measurement: ``innovation ~ H[idx] dx + noise(R)``."""

    source_id: int  # landmark / track id
    kind: str  # "landmark", "stored", "inverse-depth"
    idx: np.ndarray  # state indices where H is non-zero
    H: np.ndarray  # values at idx
    innovation: float
    R: float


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


def fuse(state: State, rows: list[Row], gate: float, t: float) -> list[MeasurementStatus]:
    """Gate and fuse ``rows`` jointly; the state is changed only if every check has passed."""
    if not rows:
        return []
    n = state.n
    m = len(rows)
    # Dense-in-columns H restricted to the union of touched indices.
    flat_idx = np.concatenate([r.idx for r in rows])
    cols, where = np.unique(flat_idx, return_inverse=True)
    row_of = np.repeat(np.arange(m), [len(r.idx) for r in rows])
    H = np.zeros((m, cols.size))
    np.add.at(H, (row_of, where.reshape(-1)), np.concatenate([r.H for r in rows]))
    PHt = state.columns(cols) @ H.T  # (n, m)
    S = H @ PHt[cols, :]
    S[np.diag_indices(m)] += [r.R for r in rows]
    var = np.diag(S).copy()
    nu = np.array([r.innovation for r in rows])
    if not (np.all(np.isfinite(S)) and np.all(var > 0.0) and np.all(np.isfinite(nu))):
        raise StateError("innovation covariance is not finite and positive")
    nis = nu * nu / var
    accept = nis <= gate
    statuses = [
        MeasurementStatus(
            t=t,
            source_id=r.source_id,
            kind=r.kind,
            innovation=float(nu[i]),
            innovation_variance=float(var[i]),
            nis=float(nis[i]),
            test_ratio=float(nis[i] / gate),
            fused=bool(accept[i]),
            reason="fused" if accept[i] else "gate",
        )
        for i, r in enumerate(rows)
    ]
    a = np.flatnonzero(accept)
    if a.size == 0:
        return statuses
    S_a = S[np.ix_(a, a)]
    try:
        L = np.linalg.cholesky(S_a)
    except np.linalg.LinAlgError:
        raise StateError("innovation covariance is not positive definite") from None
    # K = PHt S^-1 = W L^-1, so K PHt^T = W W^T and K nu = W (L^-1 nu).
    W = solve_triangular(L, PHt[:, a].T, lower=True, check_finite=False).T  # (n, m_a)
    dx = W @ solve_triangular(L, nu[a], lower=True, check_finite=False)
    if not (np.all(np.isfinite(W)) and np.all(np.isfinite(dx))):
        raise StateError("non-finite Kalman gain")
    assert W.shape[0] == n
    state.apply_correction(dx, np.ascontiguousarray(W))
    return statuses
