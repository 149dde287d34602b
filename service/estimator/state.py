"""The EKF state: preallocated mean and covariance with named blocks.

Layout: the vehicle ``[psi, vx, vy, x, y]`` at indices 0-4, then blocks appended in order:
Cartesian landmarks (2), pose clones ``[psi, x, y]`` (3), inverse-depth features (4). Storage is
allocated once for ``max_dim`` states; the live part is the leading ``n x n`` view.

Prediction changes only the vehicle block and the vehicle-to-map cross block. The cross block
is not touched per IMU sample: the product ``Phi`` of the vehicle transition matrices is
accumulated and applied once, when anything next reads the covariance (exact, because the map
is static and process noise enters only the vehicle block).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable

import numpy as np

from .vehicle import N_VEHICLE


class StateError(RuntimeError):
    """A request the state cannot honour (full, unknown block, unhealthy covariance)."""


@dataclass(slots=True)
class Block:
    offset: int
    size: int

    @property
    def indices(self) -> np.ndarray:
        return np.arange(self.offset, self.offset + self.size)


class State:
    def __init__(self, max_dim: int, x0, P0):
        x0 = np.asarray(x0, dtype=float)
        P0 = np.asarray(P0, dtype=float)
        if x0.shape != (N_VEHICLE,) or P0.shape != (N_VEHICLE, N_VEHICLE):
            raise ValueError(f"initial state must be ({N_VEHICLE},) and ({N_VEHICLE},{N_VEHICLE})")
        if max_dim < N_VEHICLE:
            raise ValueError(f"max_dim must be at least {N_VEHICLE}")
        self.max_dim = int(max_dim)
        self._x = np.zeros(self.max_dim)
        self._P = np.zeros((self.max_dim, self.max_dim))
        self._x[:N_VEHICLE] = x0
        self._P[:N_VEHICLE, :N_VEHICLE] = P0
        self.n = N_VEHICLE
        self._blocks: dict[Hashable, Block] = {}
        self._first: dict[Hashable, np.ndarray] = {}
        self._phi: np.ndarray | None = None

    # --- views -------------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        return self._x[: self.n]

    @property
    def P(self) -> np.ndarray:
        """The live covariance (a view); pending prediction is applied first."""
        self.flush()
        return self._P[: self.n, : self.n]

    @property
    def P_vehicle(self) -> np.ndarray:
        """The vehicle block alone: always current, no flush needed."""
        return self._P[:N_VEHICLE, :N_VEHICLE]

    def block(self, key: Hashable) -> Block:
        try:
            return self._blocks[key]
        except KeyError:
            raise StateError(f"no block {key!r} in the state") from None

    def has(self, key: Hashable) -> bool:
        return key in self._blocks

    def keys(self):
        return self._blocks.keys()

    def mean(self, key: Hashable) -> np.ndarray:
        b = self.block(key)
        return self._x[b.offset : b.offset + b.size]

    def first_estimate(self, key: Hashable) -> np.ndarray:
        """The block's estimate when it was appended (for first-estimates Jacobians)."""
        self.block(key)
        return self._first[key]

    def cov(self, key: Hashable) -> np.ndarray:
        """A non-vehicle block's own covariance (a view). Prediction does not touch it, so
        reading it applies nothing: reads never change the filter's arithmetic."""
        b = self.block(key)
        return self._P[b.offset : b.offset + b.size, b.offset : b.offset + b.size]

    def sub_cov(self, idx) -> np.ndarray:
        """The joint covariance of the states ``idx`` (a copy); applies pending prediction only
        if a vehicle state is among them."""
        idx = np.asarray(idx, dtype=np.intp)
        if idx.size and idx.min() < N_VEHICLE:
            self.flush()
        return self._P[np.ix_(idx, idx)]

    # --- prediction --------------------------------------------------------------------------
    def propagate_vehicle(self, xv_next: np.ndarray, F_x: np.ndarray, Q: np.ndarray) -> None:
        """``P_vv <- F P_vv F^T + Q``; the cross block waits in ``Phi``."""
        Pvv = self._P[:N_VEHICLE, :N_VEHICLE]
        Pvv[...] = F_x @ Pvv @ F_x.T + Q
        self._x[:N_VEHICLE] = xv_next
        if self.n > N_VEHICLE:
            self._phi = F_x if self._phi is None else F_x @ self._phi

    def flush(self) -> None:
        if self._phi is None:
            return
        n = self.n
        cross = self._P[:N_VEHICLE, N_VEHICLE:n]
        cross[...] = self._phi @ cross
        self._P[N_VEHICLE:n, :N_VEHICLE] = cross.T
        self._phi = None

    # --- structure ---------------------------------------------------------------------------
    def augment(self, key: Hashable, mean, idx, G_x, noise_cov=None, first=None) -> Block:
        """Append a block ``g(x[idx], w)`` linearized as ``G_x`` (size x len(idx)) plus noise.

        Cross-covariances with every existing state follow exactly: ``P_new,all = G_x P[idx, :]``.
        ``first`` is the block's first estimate if not its mean.
        """
        if key in self._blocks:
            raise StateError(f"block {key!r} already exists")
        mean = np.asarray(mean, dtype=float).reshape(-1)
        size = mean.size
        G_x = np.asarray(G_x, dtype=float).reshape(size, len(idx))
        if self.n + size > self.max_dim:
            raise StateError(f"state full: {self.n} + {size} > max_dim {self.max_dim}")
        if not np.all(np.isfinite(mean)) or not np.all(np.isfinite(G_x)):
            raise StateError(f"block {key!r}: non-finite mean or Jacobian")
        P = self.P
        n = self.n
        idx = np.asarray(idx, dtype=np.intp)
        cross = G_x @ P[idx, :]  # (size, n)
        new = cross[:, idx] @ G_x.T
        if noise_cov is not None:
            new = new + noise_cov
        o = n
        self._P[o : o + size, :n] = cross
        self._P[:n, o : o + size] = cross.T
        self._P[o : o + size, o : o + size] = 0.5 * (new + new.T)
        self._x[o : o + size] = mean
        self.n = n + size
        blk = Block(o, size)
        self._blocks[key] = blk
        self._first[key] = mean.copy() if first is None else np.array(first, dtype=float)
        return blk

    def remove(self, key: Hashable) -> None:
        """Drop a block (marginalize it out) and close the gap."""
        b = self.block(key)
        self.flush()
        n, o, s = self.n, b.offset, b.size
        tail = slice(o + s, n)
        if o + s < n:
            # numpy copes with the overlapping source and destination.
            self._x[o : n - s] = self._x[tail]
            self._P[o : n - s, :n] = self._P[tail, :n]
            self._P[:n, o : n - s] = self._P[:n, tail]
        self.n = n - s
        del self._blocks[key]
        del self._first[key]
        for other in self._blocks.values():
            if other.offset > o:
                other.offset -= s

    def apply_correction(self, dx: np.ndarray, K: np.ndarray, PHt: np.ndarray) -> None:
        """``x += dx``; ``P -= K PHt^T`` (the rank-m EKF covariance change), kept symmetric."""
        n = self.n
        self._x[:n] += dx
        P = self._P[:n, :n]
        P -= K @ PHt.T
        P += P.T
        P *= 0.5

    # --- transactions ------------------------------------------------------------------------
    def snapshot(self) -> "StateSnapshot":
        """A copy of the live state, to restore if an update turns out unhealthy."""
        n = self.n
        return StateSnapshot(
            n,
            self._x[:n].copy(),
            self._P[:n, :n].copy(),
            {k: Block(b.offset, b.size) for k, b in self._blocks.items()},
            dict(self._first),  # first estimates are replaced, never changed in place
            None if self._phi is None else self._phi.copy(),
        )

    def restore(self, snap: "StateSnapshot") -> None:
        n = snap.n
        self._x[:n] = snap.x
        self._P[:n, :n] = snap.P
        self.n = n
        self._blocks = {k: Block(b.offset, b.size) for k, b in snap.blocks.items()}
        self._first = dict(snap.first)
        self._phi = None if snap.phi is None else snap.phi.copy()

    # --- health ------------------------------------------------------------------------------
    def check_health(self) -> None:
        """Cheap checks, O(n): a finite mean, finite and positive variances, and every 2x2
        landmark block and the vehicle block positive definite (a full Cholesky of P would cost
        O(n^3) per frame; see docs/reliability.md). Applies no pending prediction (reads never
        change the arithmetic): the cross block and ``Phi`` are checked as they stand."""
        n = self.n
        P = self._P[:n, :n]
        d = np.diag(P)
        if not (np.all(np.isfinite(self.x)) and np.all(np.isfinite(d))):
            raise StateError("non-finite state or covariance")
        if np.any(d <= 0.0):
            raise StateError(f"non-positive variance at index {int(np.argmin(d))}")
        try:
            np.linalg.cholesky(P[:N_VEHICLE, :N_VEHICLE])
        except np.linalg.LinAlgError:
            raise StateError("vehicle covariance is not positive definite") from None
        if not np.all(np.isfinite(P[:N_VEHICLE, :])) or (self._phi is not None and not np.all(np.isfinite(self._phi))):
            raise StateError("non-finite vehicle cross-covariance")
        offs = np.array([b.offset for b in self._blocks.values() if b.size == 2], dtype=np.intp)
        if offs.size:
            det = d[offs] * d[offs + 1] - P[offs, offs + 1] * P[offs + 1, offs]
            if np.any(~(det > 0.0)):
                raise StateError("a landmark covariance is not positive definite")

    def is_healthy(self) -> bool:
        try:
            self.check_health()
        except StateError:
            return False
        return True

    def inflate_vehicle(self, sigmas) -> None:
        """Add independent noise of standard deviations ``sigmas`` to the vehicle states: the
        covariance stays positive definite and the map and its correlations are kept."""
        self.flush()
        v = np.square(np.asarray(sigmas, dtype=float))
        self._P[np.arange(N_VEHICLE), np.arange(N_VEHICLE)] += v


@dataclass(slots=True)
class StateSnapshot:
    n: int
    x: np.ndarray
    P: np.ndarray
    blocks: dict
    first: dict
    phi: np.ndarray | None
