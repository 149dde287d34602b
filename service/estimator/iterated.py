"""The iterated mean update of a frame's bearings (``filter.iterations``; docs/estimator.md).

One EKF step is the first Gauss-Newton step on the frame's problem

    min_x  |x - x0|^2_{P^-1} + sum_i |z_i - h_i(x)|^2 / R_i

from the prior ``x0``. When the step moves the estimate so far that the bearings predicted at the
corrected state differ from the step's first-order prediction (a loop closure), further steps
re-linearize at the iterate (``Z_x`` at ``x_i``, the iterated EKF of Bell and Cathey 1993):

    x_{i+1} = x0 + P H_i^T (H_i P H_i^T + R)^-1 (z - h(x_i) + H_i (x_i - x0)).

Only the mean is iterated: the covariance change stays the filter's own (its FEJ or OC rows),
so the consistency properties of its Jacobians are kept. Rows other than a mapped landmark's
bearing (ranges) are linear here: their Jacobian and innovation are taken as the frame gave them.
"""
from __future__ import annotations

import math

import numpy as np

from . import bearing
from .angles import wrap

#: Rows re-linearized at each iterate: a bearing from the vehicle's pose to a landmark.
RELINEARIZED_KINDS = ("landmark",)
#: Iterations stop when no predicted bearing moves by more than this many sigmas.
CONVERGED_SIGMA = 1e-3


def bearing_rows_at(x: np.ndarray, x0: np.ndarray, idx: np.ndarray):
    """For bearing rows over ``idx`` (k, 5) = [psi, x, y] of a pose and [xl, yl] of a landmark:
    ``h(x) - h(x0)`` (k,) (wrapped; the pan cancels) and ``Z_x`` at ``x`` (k, 5)."""
    h = bearing.predict_many(x[idx[:, :3]], x[idx[:, 3:]], np.zeros(len(idx)), jacobians=False)
    h0 = bearing.predict_many(x0[idx[:, :3]], x0[idx[:, 3:]], np.zeros(len(idx)), jacobians=False)
    Z_pose, Z_l = bearing.jacobians_many(x[idx[:, :3]], x[idx[:, 3:]])
    return wrap(h - h0), np.concatenate([Z_pose, Z_l], axis=1)


class FrameProblem:
    """The frame's accepted rows over the touched state columns ``cols``: what an iterate needs.

    ``Pc = P[:, cols]`` (n, c); ``H`` (m, c), ``nu`` (m,) and ``R`` (m,) as the frame linearized
    them; ``kinds`` and ``idx`` (the rows' state indices) say which rows are re-linearized."""

    def __init__(self, x0, cols, Pc, H, nu, R, kinds, idx):
        self.x0 = x0
        self.cols = cols
        self.Pc = Pc
        self.Pcc = Pc[cols, :]
        self.H = H
        self.nu = nu
        self.R = R
        self.sigma = np.sqrt(R)
        self.nonlinear = np.array([k in RELINEARIZED_KINDS and len(i) == 5 for k, i in zip(kinds, idx)], bool)
        rows = [i for i, nl in zip(idx, self.nonlinear) if nl]
        self.idx = np.array(rows, dtype=np.intp).reshape(-1, 5)
        # Where each re-linearized row's five indices sit among cols.
        self.where = np.searchsorted(cols, self.idx)

    def linearized_at(self, dx: np.ndarray):
        """``(H_i, nu_i)`` at ``x0 + dx``: ``nu_i = z - h(x0 + dx)``, ``H_i`` over cols."""
        H, nu = self.H.copy(), self.nu - self.H @ dx[self.cols]
        if self.idx.size:
            change, Z_x = bearing_rows_at(self.x0 + dx, self.x0, self.idx)
            rows = np.flatnonzero(self.nonlinear)
            H[rows] = 0.0
            np.add.at(H, (np.repeat(rows, 5), self.where.ravel()), Z_x.ravel())
            nu[rows] = self.nu[rows] - change
        return H, nu

    def step(self, dx: np.ndarray) -> np.ndarray:
        """The Gauss-Newton step from the iterate ``x0 + dx``: the next ``dx`` (n,)."""
        H, nu = self.linearized_at(dx)
        S = H @ self.Pcc @ H.T
        S.flat[:: len(nu) + 1] += self.R
        g = np.linalg.solve(S, nu + H @ dx[self.cols])
        return self.Pc @ (H.T @ g)

    def moved(self, dx_a: np.ndarray, dx_b: np.ndarray) -> float:
        """The largest change of a predicted bearing between two iterates, in sigmas (first
        order, with the frame's Jacobian)."""
        return float(np.max(np.abs(self.H @ (dx_b - dx_a)[self.cols]) / self.sigma))


def refine(problem: FrameProblem, dx: np.ndarray, iterations: int, threshold: float):
    """The frame's mean correction after the EKF step ``dx``: kept if the first re-linearized
    step moves no predicted bearing by more than ``threshold`` sigmas, else iterated (up to
    ``iterations`` re-linearizations) to the Gauss-Newton solution. Returns ``(dx, steps)``,
    ``steps`` 0 when the EKF step was kept."""
    nxt = problem.step(dx)
    if not problem.moved(dx, nxt) > threshold:
        return dx, 0
    steps = 1
    while steps < iterations:
        dx, nxt = nxt, problem.step(nxt)
        steps += 1
        if problem.moved(dx, nxt) < CONVERGED_SIGMA:
            break
    if not np.all(np.isfinite(nxt)):
        raise ArithmeticError("iterated update diverged")
    return nxt, steps


def frame_cost(problem: FrameProblem, dx: np.ndarray, P_inv_cc: np.ndarray | None = None) -> float:
    """The frame's cost at ``x0 + dx`` over the touched columns (for tests and diagnostics)."""
    _, nu = problem.linearized_at(dx)
    d = dx[problem.cols]
    P_inv_cc = np.linalg.inv(problem.Pcc) if P_inv_cc is None else P_inv_cc
    return float(d @ P_inv_cc @ d + np.sum(nu * nu / problem.R)) if math.isfinite(d.sum()) else math.inf


def iterated_rows(x0: np.ndarray, Pcc: np.ndarray, innovations: np.ndarray, R: np.ndarray, rows_at,
                  iterations: int, threshold: float):
    """The iterated EKF (Bell and Cathey 1993) of a few rows over a few state columns, mean and
    covariance: the rows re-linearized at the Gauss-Newton solution of the prior ``x0``
    (``Pcc``, the columns' covariance) plus their measurements (``innovations`` at ``x0``, noise
    variances ``R``), so that fusing them gives the iterated posterior. ``rows_at(x) -> (z_hat,
    H)``: the predictions (wrapped angles) and Jacobians (m, c) at columns' values ``x``.

    Returns ``(H, nu, steps)`` with the innovations ``nu = z - h(x_i) + H_i (x_i - x0)``; or
    ``None`` when one EKF step already predicts every bearing at its result to within
    ``threshold`` sigmas (nearly linear: the rows as they are). Raises ``ArithmeticError`` when
    the iterate is not finite (and ``rows_at``'s or the solve's errors as they come).
    Unlike ``refine``, the covariance follows the iterate too: for rows linearized at the
    latest estimate (a ray feature's), whose Jacobians carry no first-estimate property to keep.
    """
    sigma = np.sqrt(R)
    z_hat0, H0 = rows_at(x0)
    z = z_hat0 + innovations  # each measurement next to its prediction

    def step(x):
        z_hat, H = (z_hat0, H0) if x is x0 else rows_at(x)
        nu = wrap(z - z_hat) + H @ (x - x0)
        S = H @ Pcc @ H.T
        S.flat[:: len(z) + 1] += R
        return x0 + Pcc @ (H.T @ np.linalg.solve(S, nu)), H, nu

    x, _, _ = step(x0)
    z_hat1, _ = rows_at(x)
    if not np.max(np.abs(wrap(z_hat1 - z_hat0 - H0 @ (x - x0))) / sigma) > threshold:
        return None
    steps = 0
    while steps < iterations:  # re-linearized steps, as ``refine`` counts them
        nxt, _, _ = step(x)
        steps += 1
        done = np.max(np.abs(H0 @ (nxt - x)) / sigma) < CONVERGED_SIGMA
        x = nxt
        if done:
            break
    if not np.all(np.isfinite(x)):
        raise ArithmeticError("iterated feature update diverged")
    z_hat, H = rows_at(x)
    return H, wrap(z - z_hat) + H @ (x - x0), steps
