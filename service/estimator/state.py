"""The EKF state: preallocated mean and covariance with named blocks.

Layout: the vehicle ``[psi, vx, vy, x, y]`` at indices 0-4, then blocks appended in order:
Cartesian landmarks (2), pose clones ``[psi, x, y]`` (3), inverse-depth features (4). The
covariance lives in address space reserved once for ``max_dim`` states, as a ``cap x cap``
matrix with ``cap`` a little above ``n`` (the live part is its leading ``n x n`` view): rows
nearly contiguous, so the resident memory is the live block's and full passes run at the speed
of a tight array. ``cap`` follows ``n`` (a re-layout, O(n^2), every few dozen states).

Prediction changes only the vehicle block and the vehicle-to-map cross block. The cross block
is not touched per IMU sample: the product ``Phi`` of the vehicle transition matrices is
accumulated and applied once, when anything next reads the covariance (exact, because the map
is static and process noise enters only the vehicle block).

The storage holds the covariance as its lower triangle plus the vehicle rows: element (i, j) is
at ``[i, j]`` if ``i < N_VEHICLE`` or ``i >= j``, else at ``[j, i]``; the map's upper triangle is
never read (stale). A correction writes half the matrix, and the upper pages of a row are not
made resident. The vehicle rows are kept whole because the vehicle block itself may be
asymmetric by rounding (``F P F^T`` after a prediction), as the arithmetic always had it; the
rest is exactly symmetric. Readers get symmetric values: ``P`` (a full copy), ``columns``,
``sub_cov``, ``cov``.

A correction's covariance change ``P -= W W^T`` is deferred until something reads what it
would change (``_settle``): the readers a frame's initializer uses (``columns``, ``sub_cov``,
``cov``) subtract ``W W^T`` from the few elements they return, ``augment`` carries ``W``'s rows
to the new block, a later correction appends its ``W``, and a removal applies it to the kept
states in its own pass. The frame that initializes a landmark (its mapped bearings, then the
landmark's rays, then its clones removed) thus rewrites the covariance once, with ``[W1 W2]``
and without the clones, instead of twice: at 500-1000 landmarks the rank-25 pass costs about 1.15-1.2x
the rank-10 one (bench/benchmarks-notes.md). The results differ from two passes by rounding.

Transactions (``begin``/``commit``/``rollback``) make an update all-or-nothing without copying the
covariance: the first O(n^2) rewrite inside a transaction (a correction, a removal) writes its
result into a second buffer, so the one it read stays intact as the rollback point; smaller
in-place changes (the vehicle rows, appended blocks) are journalled.
"""
from __future__ import annotations

import bisect
import functools
import itertools
from dataclasses import dataclass, field
from typing import Hashable

import numpy as np
from scipy.linalg.lapack import dpotrf

from .vehicle import N_VEHICLE


class StateError(RuntimeError):
    """A request the state cannot honour (full, unknown block, unhealthy covariance)."""


def reserved_zeros(size: int) -> np.ndarray:
    """``size`` zeroed doubles whose memory becomes resident only where written (anonymous
    memory, no file): the covariance's storage for ``max_dim`` states costs only what the live
    block uses. Without transparent huge pages: a 2 MB page would make resident what a few
    rows touch."""
    try:
        import mmap

        mm = mmap.mmap(-1, max(8 * size, 8), flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        if hasattr(mmap, "MADV_NOHUGEPAGE"):
            mm.madvise(mmap.MADV_NOHUGEPAGE)
        return np.frombuffer(mm, dtype=float, count=size)
    except (ImportError, OSError, ValueError, AttributeError):
        return np.zeros(size)


def release_beyond(flat: np.ndarray, used: int) -> None:
    """Give back to the system the pages of ``flat`` past its first ``used`` doubles (they read
    as zeros afterwards); nothing if the storage is not anonymous memory."""
    import mmap

    mm = flat.base.obj if isinstance(flat.base, memoryview) else flat.base
    if not isinstance(mm, mmap.mmap) or not hasattr(mmap, "MADV_DONTNEED"):
        return
    start = -(-8 * used // mmap.PAGESIZE) * mmap.PAGESIZE
    if start < len(mm):
        mm.madvise(mmap.MADV_DONTNEED, start, len(mm) - start)


def capacity(n: int, max_dim: int) -> int:
    """The covariance's row stride for ``n`` states: room to grow by a few dozen states (or 3%)
    before a re-layout, a resident overhead of as much."""
    return min(max_dim, n + max(64, n // 32))


def cholesky_lower(S: np.ndarray) -> np.ndarray | None:
    """The lower Cholesky factor of ``S`` (from its lower triangle), ``None`` if ``S`` is not
    positive definite: the LAPACK call ``np.linalg.cholesky`` makes (the same factor, bit for
    bit on every matrix tried), at a sixth of its wrapper's cost (10 us a call)."""
    L, info = dpotrf(S, lower=1, clean=1)
    return L if info == 0 else None


#: Rows per block of the downdate: a block's strip of P and of W stay in cache.
UPDATE_BLOCK = 128


def lower_downdate(src: np.ndarray, W: np.ndarray, dst: np.ndarray) -> None:
    """The lower triangle of ``dst = src - W W^T`` from that of ``src`` (``dst`` may be
    ``src``), by row blocks: a strip by gemm, the diagonal block whole by numpy's syrk (which is
    symmetric). Each element of the triangle is read and written once; the upper triangle
    outside the diagonal blocks is not touched."""
    n = src.shape[0]
    for r0 in range(0, n, UPDATE_BLOCK):
        r1 = min(n, r0 + UPDATE_BLOCK)
        Wb = W[r0:r1]
        if r0:
            np.subtract(src[r0:r1, :r0], Wb @ W[:r0].T, out=dst[r0:r1, :r0])
        np.subtract(src[r0:r1, r0:r1], Wb @ Wb.T, out=dst[r0:r1, r0:r1])


#: Elements of the whole rows that ``remove_many`` gathers by two takes, at most (faster than
#: ``np.ix_`` on a few rows, slower on many).
TAKE_MAX = 4096

#: Rows per block of a packed lower triangle: its diagonal blocks (kept whole) cost 16 rows' worth.
PACK_BLOCK = 32


def lower_blocks(n: int):
    """The row blocks of the lower triangle: ``(r0, r1)``; block ``r0:r1`` holds rows
    ``r0:r1`` up to column ``r1`` (its diagonal block whole)."""
    return [(r0, min(n, r0 + PACK_BLOCK)) for r0 in range(0, n, PACK_BLOCK)]


def packed_lower_size(n: int) -> int:
    return sum((r1 - r0) * r1 for r0, r1 in lower_blocks(n))


def pack_lower(P: np.ndarray, out: np.ndarray) -> None:
    """The lower triangle of ``P`` (n x n) by row blocks into ``out`` (``packed_lower_size``)."""
    o = 0
    for r0, r1 in lower_blocks(P.shape[0]):
        k = (r1 - r0) * r1
        out[o : o + k].reshape(r1 - r0, r1)[...] = P[r0:r1, :r1]
        o += k


def unpack_lower(packed: np.ndarray, P: np.ndarray) -> None:
    """The lower triangle of ``P`` (n x n) from its packed form."""
    o = 0
    for r0, r1 in lower_blocks(P.shape[0]):
        k = (r1 - r0) * r1
        P[r0:r1, :r1] = packed[o : o + k].reshape(r1 - r0, r1)
        o += k


def fill_upper(P: np.ndarray, vehicle_rows: np.ndarray) -> None:
    """A full covariance from the state's storage form in ``P`` (n x n): the lower triangle
    mirrored into the upper one, then the vehicle rows as they are."""
    for r0, r1 in lower_blocks(P.shape[0]):
        d = P[r0:r1, r0:r1]
        iu = np.triu_indices(r1 - r0, 1)
        d[iu] = d.T[iu]
        P[:r0, r0:r1] = P[r0:r1, :r0].T
    P[:N_VEHICLE] = vehicle_rows


#: Runs of at least this many consecutive indices are read from the stored triangle as one
#: block (a few numpy calls) instead of one copy per index (which costs less for short runs).
RUN_BLOCK = 8


def _runs(idx: list[int]) -> list[tuple[int, int, int]]:
    """The runs of consecutive indices in ``idx`` at or beyond the vehicle's:
    ``(position in idx, first index, length)``."""
    runs: list[tuple[int, int, int]] = []
    k0 = i0 = prev = -2
    for k, i in enumerate(idx):
        if i != prev + 1:
            if prev >= N_VEHICLE:
                runs.append(_run(k0, i0, prev))
            k0, i0 = k, i
        prev = i
    if prev >= N_VEHICLE:
        runs.append(_run(k0, i0, prev))
    return runs


def _long_runs(idx: np.ndarray) -> list[tuple[int, int, int]]:
    """``_runs`` of at least ``RUN_BLOCK`` indices, in order."""
    if idx.size < RUN_BLOCK:
        return []
    return [r for r in _runs(idx.tolist()) if r[2] >= RUN_BLOCK]


def _tail_run(idx: list[int]) -> tuple[int, int, int]:
    """The run of consecutive indices (beyond the vehicle's) that ends ``idx``, if at least
    ``RUN_BLOCK`` long: ``(position, first index, length)``, else ``(len(idx), 0, 0)``. O(1)
    when there is none."""
    K, L = len(idx), RUN_BLOCK
    last = idx[-1] if K else 0
    if K < L or last - idx[K - L] != L - 1 or idx[K - L] < N_VEHICLE:
        return K, 0, 0
    # Sorted distinct indices (every caller's): idx[k:] is a run exactly when its ends are
    # K - 1 - k apart, which holds from some k on, so the run's start is found by bisection
    # (a candidate's 48 clone columns: 6 probes instead of 48 steps), then checked whole.
    lo, hi = 0, K - L
    while lo < hi:
        mid = (lo + hi) // 2
        if idx[mid] >= N_VEHICLE and last - idx[mid] == K - 1 - mid:
            hi = mid
        else:
            lo = mid + 1
    k = lo
    if idx[k:] != list(range(idx[k], last + 1)):  # the ends only looked like a run (unsorted)
        k = K - 1
    while k > 0 and idx[k - 1] == idx[k] - 1 and idx[k - 1] >= N_VEHICLE:
        k -= 1
    if K - k < L:
        return K, 0, 0
    return k, idx[k], K - k


def _run(k0: int, i0: int, last: int) -> tuple[int, int, int]:
    """The run of indices ``i0..last`` at positions from ``k0``, without its vehicle indices."""
    skip = max(0, N_VEHICLE - i0)
    return k0 + skip, i0 + skip, last - i0 - skip + 1


@functools.lru_cache(maxsize=64)
def _upper_mask(size: int) -> np.ndarray:
    """``i < j`` over a ``size x size`` block: where a diagonal block's element is read from
    its transposed place in the stored lower triangle."""
    return ~np.tri(size, dtype=bool)


@dataclass(slots=True)
class _Transaction:
    n: int
    x: np.ndarray
    blocks: dict
    first: dict
    phi: np.ndarray | None
    base: tuple  # the covariance storage and its stride at begin(): left intact until commit
    moved: bool = False  # the live covariance has moved to the other buffer
    vehicle: tuple | None = field(default=None)  # journalled vehicle rows and columns of base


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
        # The covariance: _P, a (cap x cap) view of the storage _flat (reserved for max_dim).
        self._use(reserved_zeros(self.max_dim * self.max_dim), capacity(N_VEHICLE, self.max_dim))
        self._spare: np.ndarray | None = None  # the second storage (allocated on first use)
        self._txn: _Transaction | None = None
        self._x[:N_VEHICLE] = x0
        self._P[:N_VEHICLE, :N_VEHICLE] = P0
        self.n = N_VEHICLE
        self._blocks: dict[Hashable, Block] = {}
        self._first: dict[Hashable, np.ndarray] = {}
        self._phi: np.ndarray | None = None
        #: The deferred covariance change: P is ``stored - W W^T`` (n x m); never with a pending Phi.
        self._pending: np.ndarray | None = None

    # --- views -------------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        return self._x[: self.n]

    @property
    def P(self) -> np.ndarray:
        """The covariance, a full symmetric copy (O(n^2): for tests and tools, not per frame);
        pending prediction is applied first."""
        self.flush()
        return self.covariance()

    def covariance(self, out: np.ndarray | None = None) -> np.ndarray:
        """The covariance as it stands (no pending prediction applied), written into ``out``
        (n x n) or a new array."""
        self._settle()
        n = self.n
        out = np.empty((n, n)) if out is None else out
        for r0, r1 in lower_blocks(n):
            out[r0:r1, :r1] = self._P[r0:r1, :r1]
        fill_upper(out, self._P[:N_VEHICLE, :n])
        return out

    def columns(self, cols) -> np.ndarray:
        """``P[:, cols]`` (n x k, a copy); pending prediction is applied first, the deferred
        correction is subtracted from these columns."""
        self.flush()
        n = self.n
        cols = np.asarray(cols, dtype=np.intp)
        P = self._P
        out = P[:n, cols]  # right at the vehicle rows and at and below each column's diagonal
        # Above the diagonal, from the stored rows: one copy per column, but one block for a run
        # of consecutive columns at the end (a candidate's clones, the newest blocks, in the
        # sorted columns of its rays: 48 of 51). Looking for runs elsewhere cost more than it
        # saved on a frame's landmarks.
        lst = cols.tolist()
        k_run, c_run, size = _tail_run(lst)
        for k in range(k_run):
            c = lst[k]
            if c > N_VEHICLE:
                out[N_VEHICLE:c, k] = P[c, N_VEHICLE:c]
        if size:
            e = c_run + size
            out[N_VEHICLE:c_run, k_run:] = P[c_run:e, N_VEHICLE:c_run].T
            np.copyto(out[c_run:e, k_run:], P[c_run:e, c_run:e].T, where=_upper_mask(size))
        W = self._pending
        if W is not None:
            # (W W[cols]^T) formed transposed: in the Fortran order of ``out`` (a gather of
            # columns), whose subtraction then runs along memory; the same products and sums.
            out -= (W[cols] @ W.T).T
        return out

    def _rows(self, idx: np.ndarray) -> np.ndarray:
        """``P[idx, :]`` (k x n, a copy) of the stored triangle, as it stands."""
        n = self.n
        P = self._P
        out = P[idx, :n]  # right at the vehicle rows and at and left of each row's diagonal
        # Right of the diagonal, from the stored columns: one block per long run of consecutive
        # indices (a candidate's clones: 48 rows), one copy per other row.
        runs = _long_runs(idx)
        lst = idx.tolist()
        k = 0
        while k < len(lst):
            if runs and k == runs[0][0]:
                _, i, size = runs.pop(0)
                e = i + size
                out[k : k + size, e:n] = P[e:n, i:e].T
                np.copyto(out[k : k + size, i:e], P[i:e, i:e].T, where=_upper_mask(size))
                k += size
                continue
            i = lst[k]
            if i >= N_VEHICLE:
                out[k, i + 1 : n] = P[i + 1 : n, i]
            k += 1
        return out

    def _sub_blocks(self, idx: np.ndarray) -> np.ndarray:
        """The joint covariance of each row of indices ``idx`` (..., m): (..., m, m), the
        storage's, less the deferred change's (``W[idx] W[idx]^T``, by matmul as in ``cov``: a
        sum of products per element cost a pair scoring more than its arithmetic)."""
        I, J = idx[..., :, None], idx[..., None, :]
        row = np.where(I < N_VEHICLE, I, np.maximum(I, J))
        out = self._P[row, I + J - row]
        W = self._pending
        if W is not None:
            Wi = W[idx]
            out -= Wi @ np.swapaxes(Wi, -1, -2)
        return out

    @property
    def P_vehicle(self) -> np.ndarray:
        """The vehicle block alone: always current, no flush needed."""
        self._settle()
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
        """A non-vehicle block's own covariance (a copy). Prediction does not touch it, so
        reading it applies nothing: reads never change the filter's arithmetic."""
        b = self.block(key)
        o, k = b.offset, b.size
        c = self._P[o : o + k, o : o + k].copy()
        for i in range(k - 1):  # a few elements: cheaper than any vectorized mirror
            c[i, i + 1 :] = c[i + 1 :, i]
        if self._pending is not None:
            Wb = self._pending[o : o + k]
            c -= Wb @ Wb.T
        return c

    def means_covs(self, keys) -> tuple[np.ndarray, np.ndarray]:
        """The means (k, s) and own covariances (k, s, s) of the non-vehicle blocks ``keys``,
        all of one size s, as copies: ``mean`` and ``cov`` of each, at once."""
        blocks = [self.block(k) for k in keys]
        size = blocks[0].size if blocks else 0
        if any(b.size != size for b in blocks):
            raise StateError("means_covs: blocks of different sizes")
        idx = np.array([b.offset for b in blocks], dtype=np.intp).reshape(-1, 1) + np.arange(size)
        return self._x[idx], self._sub_blocks(idx)

    def sub_cov(self, idx) -> np.ndarray:
        """The joint covariance of the states ``idx`` (a copy); applies pending prediction only
        if a vehicle state is among them."""
        idx = np.asarray(idx, dtype=np.intp)
        if idx.size and idx.min() < N_VEHICLE:
            self.flush()
        return self._sub_blocks(idx)

    def sub_covs(self, idx) -> np.ndarray:
        """``sub_cov`` of each row of ``idx`` (k, m), as one (k, m, m) array of copies."""
        idx = np.asarray(idx, dtype=np.intp)
        if idx.size and idx.min() < N_VEHICLE:
            self.flush()
        return self._sub_blocks(idx)

    # --- prediction --------------------------------------------------------------------------
    def propagate_vehicle(self, xv_next: np.ndarray, F_x: np.ndarray, Q: np.ndarray) -> None:
        """``P_vv <- F P_vv F^T + Q``; the cross block waits in ``Phi``."""
        self._settle()
        self._journal_vehicle()
        Pvv = self._P[:N_VEHICLE, :N_VEHICLE]
        Pvv[...] = F_x @ Pvv @ F_x.T + Q
        self._x[:N_VEHICLE] = xv_next
        if self.n > N_VEHICLE:
            self._phi = F_x if self._phi is None else F_x @ self._phi

    def flush(self) -> None:
        if self._phi is None:
            return
        self._journal_vehicle()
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
        if not (np.isfinite(mean).all() and np.isfinite(G_x).all()):
            raise StateError(f"block {key!r}: non-finite mean or Jacobian")
        self._reserve(self.n + size)
        self.flush()
        n = self.n
        idx = np.asarray(idx, dtype=np.intp)
        cross = G_x @ self._rows(idx)  # (size, n), of the stored covariance
        new = cross[:, idx] @ G_x.T
        if noise_cov is not None:
            new = new + noise_cov
        o = n
        self._P[o : o + size, :n] = cross
        self._P[:N_VEHICLE, o : o + size] = cross[:, :N_VEHICLE].T
        self._P[o : o + size, o : o + size] = 0.5 * (new + new.T)
        if self._pending is not None:  # the deferred change reaches the new rows through W's
            self._pending = np.concatenate([self._pending, G_x @ self._pending[idx]])
        self._x[o : o + size] = mean
        self.n = n + size
        blk = Block(o, size)
        self._blocks[key] = blk
        self._first[key] = mean.copy() if first is None else np.array(first, dtype=float)
        return blk

    def remove(self, key: Hashable) -> None:
        """Drop a block (marginalize it out) and close the gap."""
        self.remove_many([key])

    def remove_many(self, keys) -> None:
        """Drop several blocks at once: the kept states move once, in order (one pass)."""
        blocks = self._blocks
        try:
            gone = sorted({k: blocks[k] for k in keys}.items(), key=lambda kv: kv[1].offset)
        except KeyError as missing:
            raise StateError(f"no block {missing.args[0]!r} in the state") from None
        if not gone:
            return
        self.flush()
        n = self.n
        # The kept index ranges, in order.
        keep, start = [], 0
        for _, b in gone:
            if b.offset > start:
                keep.append((start, b.offset))
            start = b.offset + b.size
        if start < n:
            keep.append((start, n))
        m = sum(e - s for s, e in keep)
        cap = self._cap if self._cap - m <= 2 * (capacity(m, self.max_dim) - m) else capacity(m, self.max_dim)
        src, dst = self._rewrite_buffers(cap)
        x = self._x
        d = 0
        for s, e in keep:
            if d != s:
                x[d : d + e - s] = x[s:e]
            d += e - s
        kept = np.concatenate([np.arange(s, e) for s, e in keep])
        # Row blocks of the stored triangle gathered in order: a new row is never below its old
        # one, and each block's source is copied out before it is written, so this holds in
        # place too, where the rows before the first removed block stay as they are.
        first = gone[0][1].offset
        W, self._pending = self._pending, None
        if W is None:
            start = first if src is dst else 0
        else:
            # The deferred change is applied in the same pass, to the kept states only: the
            # rows before the first removed block downdated where they are (into the other
            # storage if this is the transaction's first rewrite), the rows after it as they
            # are gathered. A delayed landmark's clones are near the end: at 25 landmarks the
            # downdate then covers 57 of 105 states.
            lower_downdate(src[:first, :first], W[:first], dst[:first, :first])
            W = W[kept]
            start = first
        for r0 in range(start, m, PACK_BLOCK):
            r1 = min(m, r0 + PACK_BLOCK)
            # Two takes: a quarter of np.ix_'s cost on a few rows (a landmark's two), not on many.
            rows = kept[r0:r1]
            block = (src.take(rows, axis=0).take(kept[:r1], axis=1) if rows.size * src.shape[1] <= TAKE_MAX
                     else src[np.ix_(rows, kept[:r1])])
            if W is not None:
                block -= W[r0:r1] @ W[:r1].T
            dst[r0:r1, :r1] = block
        if W is None:
            dst[:N_VEHICLE, :m] = src[:N_VEHICLE, kept]
        else:  # the vehicle rows from their columns, as _settle makes them
            dst[:N_VEHICLE, N_VEHICLE:m] = dst[N_VEHICLE:m, :N_VEHICLE].T
        if src is dst and cap != self._cap:
            self.n = m
            self._relayout(cap)
        self.n = m
        for k, _ in gone:
            del self._blocks[k]
            del self._first[k]
        # Blocks are replaced, never changed in place: a transaction keeps the old ones. They
        # are kept in offset order (appended at the end, never reordered), so only the last ones,
        # after the lowest removed, move: O(blocks moved), not O(map).
        offsets = [g.offset for _, g in gone]
        shifts = list(itertools.accumulate(g.size for _, g in gone))
        lowest = offsets[0]
        moved = []
        for k in reversed(self._blocks):
            b = self._blocks[k]
            if b.offset < lowest:
                break
            moved.append((k, Block(b.offset - shifts[bisect.bisect_left(offsets, b.offset) - 1], b.size)))
        for k, b in reversed(moved):
            self._blocks[k] = b

    def apply_correction(self, dx: np.ndarray, W: np.ndarray) -> None:
        """``x += dx``; ``P -= W W^T`` (the rank-m EKF covariance change, ``W = P H^T L^-T`` with
        ``L L^T = S``, n x m), deferred (see the module's docstring) and joined to any change
        still deferred."""
        n = self.n
        if W.shape[0] != n:
            raise StateError(f"correction of {W.shape[0]} rows for {n} states")
        self.flush()
        self._x[:n] += dx
        W = np.asarray(W, dtype=float)
        self._pending = np.ascontiguousarray(W) if self._pending is None else np.concatenate([self._pending, W], axis=1)

    def _settle(self) -> None:
        """Apply the deferred covariance change: its lower triangle in one pass, and the
        vehicle rows from their columns."""
        W = self._pending
        if W is None:
            return
        self._pending = None
        n = self.n
        src, dst = self._rewrite_buffers()
        lower_downdate(src[:n, :n], W, dst[:n, :n])
        dst[:N_VEHICLE, N_VEHICLE:n] = dst[N_VEHICLE:n, :N_VEHICLE].T

    # --- transactions ------------------------------------------------------------------------
    def begin(self) -> None:
        """Start an all-or-nothing change: ``rollback`` returns to this point exactly."""
        if self._txn is not None:
            raise StateError("a transaction is already open")
        self._settle()
        n = self.n
        self._txn = _Transaction(n, self._x[:n].copy(), dict(self._blocks), dict(self._first),
                                 None if self._phi is None else self._phi.copy(), (self._flat, self._cap))

    def commit(self) -> None:
        self._settle()
        txn, self._txn = self._txn, None
        if txn is not None and txn.moved:
            self._spare = txn.base[0]  # the next transaction's second storage

    def rollback(self) -> None:
        txn, self._txn = self._txn, None
        if txn is None:
            raise StateError("no transaction to roll back")
        self._pending = None
        if txn.moved:
            self._spare = self._flat
            self._use(*txn.base)
        if txn.vehicle is not None:
            rows, cols = txn.vehicle
            self._P[:N_VEHICLE, : txn.n] = rows
            self._P[: txn.n, :N_VEHICLE] = cols
        self.n = txn.n
        self._x[: txn.n] = txn.x
        self._blocks = txn.blocks
        self._first = txn.first
        self._phi = txn.phi

    def _journal_vehicle(self) -> None:
        """Before the vehicle rows and columns change in place inside a transaction."""
        txn = self._txn
        if txn is not None and not txn.moved and txn.vehicle is None:
            txn.vehicle = (self._P[:N_VEHICLE, : txn.n].copy(), self._P[: txn.n, :N_VEHICLE].copy())

    def _rewrite_buffers(self, cap: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(source, destination) of an O(n^2) rewrite of the live covariance: in place, except
        for the first one inside a transaction, which writes to the other storage (with row
        stride ``cap``, default the current one; in place the stride is left to the caller)."""
        txn = self._txn
        if txn is None or txn.moved:
            return self._P, self._P
        if self._spare is None:
            self._spare = reserved_zeros(self.max_dim * self.max_dim)
        src = self._P
        self._use(self._spare, self._cap if cap is None else cap)
        self._spare = None
        txn.moved = True
        # The vehicle rows may have been journalled and changed in place in the old storage:
        # that is the source, and its journal restores it on a rollback.
        return src, self._P

    def _use(self, flat: np.ndarray, cap: int) -> None:
        self._flat, self._cap = flat, cap
        self._P = flat[: cap * cap].reshape(cap, cap)

    def _reserve(self, m: int, keep: bool = True) -> None:
        """Room for ``m`` states in the covariance's row stride; ``keep``: move the live block
        if the stride changes (else its content is about to be overwritten)."""
        if m <= self._cap:
            return
        cap = capacity(m, self.max_dim)
        if keep:
            self._relayout(cap)
        else:
            self._use(self._flat, cap)

    def _relayout(self, cap: int) -> None:
        """The live block at row stride ``cap``: in place, or into the other storage if the
        current one is a transaction's rollback point."""
        n, old, flat = self.n, self._cap, self._flat
        txn = self._txn
        if txn is not None and not txn.moved:
            src, dst = self._rewrite_buffers(cap)
            for r0, r1 in lower_blocks(n):
                dst[r0:r1, :r1] = src[r0:r1, :r1]
            dst[:N_VEHICLE, :n] = src[:N_VEHICLE, :n]
            return
        # Rows (their stored part) move towards their new place from the side that cannot
        # overwrite a row not yet moved; numpy copes with a row that overlaps its old place.
        for i in (range(n - 1, -1, -1) if cap > old else range(n)):
            k = n if i < N_VEHICLE else i + 1
            flat[i * cap : i * cap + k] = flat[i * old : i * old + k]
        self._use(flat, cap)
        if cap < old:
            release_beyond(flat, n * cap)

    def snapshot(self, reuse: "StateSnapshot | None" = None) -> "StateSnapshot":
        """A copy of the live state (a known-good point to ``restore``, whatever happens since),
        the covariance as it is stored (its lower triangle and the vehicle rows): half a copy.
        ``reuse``: an older snapshot whose storage is overwritten (it is invalid afterwards), so
        that a periodic copy never holds two copies of P while it is replaced."""
        self._settle()
        n = self.n
        size = packed_lower_size(n)
        buf = None if reuse is None else reuse.buffer
        if buf is None or buf.size < size:
            # Room for the map to grow between copies; anonymous memory of its own, returned
            # to the system when it is replaced (a heap block would stay resident).
            buf = reserved_zeros(packed_lower_size(n + 64))
        pack_lower(self._P[:n, :n], buf)
        return StateSnapshot(
            n,
            self._x[:n].copy(),
            buf[:size],
            self._P[:N_VEHICLE, :n].copy(),
            dict(self._blocks),  # blocks are replaced, never changed in place
            dict(self._first),  # first estimates are replaced, never changed in place
            None if self._phi is None else self._phi.copy(),
            buf,
        )

    def restore(self, snap: "StateSnapshot") -> None:
        if self._txn is not None:
            raise StateError("cannot restore a snapshot inside a transaction")
        self._pending = None
        n = snap.n
        self._reserve(n, keep=False)
        self._x[:n] = snap.x
        unpack_lower(snap.lower, self._P[:n, :n])
        self._P[:N_VEHICLE, :n] = snap.vehicle_rows
        self.n = n
        self._blocks = dict(snap.blocks)
        self._first = dict(snap.first)
        self._phi = None if snap.phi is None else snap.phi.copy()

    def load(self, x, P, blocks: dict, first: dict, phi) -> None:
        """Replace the whole state (a checkpoint's, checked by the caller: a symmetric ``P``
        whose blocks tile ``x``): its lower triangle and its vehicle rows (see the module's
        docstring)."""
        if self._txn is not None:
            raise StateError("cannot load a state inside a transaction")
        self._pending = None
        n = len(x)
        if n > self.max_dim:
            raise StateError(f"state of {n} exceeds max_dim {self.max_dim}")
        self._reserve(n, keep=False)
        self._x[:n] = x
        live = self._P[:n, :n]
        for r0, r1 in lower_blocks(n):
            live[r0:r1, :r1] = P[r0:r1, :r1]
        live[:N_VEHICLE] = P[:N_VEHICLE]
        self.n = n
        self._blocks = dict(blocks)
        self._first = dict(first)
        self._phi = None if phi is None else np.array(phi, dtype=float)

    # --- health ------------------------------------------------------------------------------
    def check_health(self) -> None:
        """Cheap checks, O(n): a finite mean, finite and positive variances, and every 2x2
        landmark block and the vehicle block positive definite (a full Cholesky of P would cost
        O(n^3) per frame; see docs/reliability.md). Applies no pending prediction (reads never
        change the arithmetic): the cross block and ``Phi`` are checked as they stand; a deferred
        correction is applied."""
        self._settle()
        n = self.n
        P = self._P[:n, :n]
        d = np.diag(P)
        if not (np.all(np.isfinite(self.x)) and np.all(np.isfinite(d))):
            raise StateError("non-finite state or covariance")
        if np.any(d <= 0.0):
            raise StateError(f"non-positive variance at index {int(np.argmin(d))}")
        if cholesky_lower(P[:N_VEHICLE, :N_VEHICLE]) is None:
            raise StateError("vehicle covariance is not positive definite")
        if not np.all(np.isfinite(P[:N_VEHICLE, :])) or (self._phi is not None and not np.all(np.isfinite(self._phi))):
            raise StateError("non-finite vehicle cross-covariance")
        offs = np.array([b.offset for b in self._blocks.values() if b.size == 2], dtype=np.intp)
        if offs.size:
            det = d[offs] * d[offs + 1] - P[offs + 1, offs] * P[offs + 1, offs]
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
        self._settle()
        self._journal_vehicle()
        v = np.square(np.asarray(sigmas, dtype=float))
        self._P[np.arange(N_VEHICLE), np.arange(N_VEHICLE)] += v


@dataclass(slots=True)
class StateSnapshot:
    n: int
    x: np.ndarray
    lower: np.ndarray  # the covariance's lower triangle (``pack_lower``)
    vehicle_rows: np.ndarray  # its first N_VEHICLE rows, whole (the vehicle block may be asymmetric)
    blocks: dict
    first: dict
    phi: np.ndarray | None
    buffer: np.ndarray | None = None  # the storage ``lower`` is a view of (for reuse)

    @property
    def P(self) -> np.ndarray:
        """The covariance (a new array)."""
        P = np.empty((self.n, self.n))
        unpack_lower(self.lower, P)
        fill_upper(P, self.vehicle_rows)
        return P

    def row_blocks(self):
        """The covariance's rows, whole, a block of rows at a time: ``(r0, r1, rows)`` with
        ``rows`` (r1 - r0, n) a buffer reused for the next block (to write out, not to keep)."""
        n = self.n
        blocks, o = [], 0
        for r0, r1 in lower_blocks(n):
            blocks.append((r0, r1, self.lower[o : o + (r1 - r0) * r1].reshape(r1 - r0, r1)))
            o += (r1 - r0) * r1
        buf = np.empty((PACK_BLOCK, n))
        for i, (r0, r1, low) in enumerate(blocks):
            rows = buf[: r1 - r0]
            rows[:, :r1] = low
            d = rows[:, r0:r1]
            iu = np.triu_indices(r1 - r0, 1)
            d[iu] = d.T[iu]
            for b0, b1, later in blocks[i + 1 :]:
                rows[:, b0:b1] = later[:, r0:r1].T
            if r0 < N_VEHICLE:
                rows[: N_VEHICLE - r0] = self.vehicle_rows[r0:]
            yield r0, r1, rows
