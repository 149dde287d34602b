"""Re-linearizing the past: the filter's own information re-solved as a batch (``filter.relinearize_every``).

An EKF linearizes every measurement once, at the estimate it had when the measurement came, and
keeps that linearization for ever; the causal optimum (``smoother.smooth_prefixes``) re-solves
all of it at the current estimate. This module gives the filter the same re-solve, periodically:
the filter's information so far (its prior, the IMU, and exactly the bearings it fused, with the
initializer's decisions of when and from which rays a landmark entered) is one smoothing problem
over the frame times, solved by Levenberg-Marquardt from the filter's own trajectory (warm: the
last re-solve's states where there was one). The filter's state is then replaced by the
solution's: the vehicle at the last frame, the mapped landmarks, and the pose clones the
initializer holds (at their frame times), with the covariance the marginal of the solution's
inverse Hessian over those unknowns, and the solution as the first estimates (FEJ) from now on.
Candidates are untouched: their sightings stay against the clones they were stored with. A
candidate the initializer marginalized into the poses is a landmark of the batch (its stored
rays), which that marginal covariance takes out of the state again.

What the batch does not see (with the default ``bearings="fused"``): bearings the filter never
fused (a candidate's sightings not stored, bearings rejected by the gate). So between re-solves
the filter is an EKF, and at a re-solve it is the batch optimum on the filter's measurements.

Pure: no I/O; driven by ``EkfSlam`` through ``History``.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..samples import BearingFrame, ImuSample
from .angles import wrap
from .vehicle import N_VEHICLE, POSE

#: Which bearings a re-solve uses: "fused", exactly those the filter fused (its own information,
#: re-linearized); "ungated", also the mapped landmarks' bearings its gate rejected; "all", every
#: bearing of each mapped landmark since its first sighting, also those its initializer did not
#: keep. The last two use more than the filter has: diagnostics of what its gate and its
#: initializer's choice of bearings cost.
BEARINGS = ("fused", "ungated", "all")
#: Levenberg-Marquardt iterations of one re-solve (it starts next to the solution).
MAX_ITERATIONS = 20
#: Columns of the inverse Hessian solved at once for the marginal covariance (bounds the memory
#: to ``n x COLUMN_CHUNK`` doubles).
COLUMN_CHUNK = 256


class RelinearizeError(ValueError):
    """The filter's information cannot be re-solved (say why); the filter keeps its EKF state."""


@dataclass(slots=True)
class Keyframe:
    t: float
    pan: float
    sigma: float
    #: The bearings the filter used from this frame: landmark id -> bearing (rad).
    obs: dict[int, float]
    #: Every bearing the frame had (landmark id -> bearing), used or not (``BEARINGS`` "all").
    seen: dict[int, float]
    #: Bearings of mapped landmarks the gate rejected (``BEARINGS`` "ungated").
    rejected: dict[int, float]
    #: The vehicle here, the start of the next re-solve: the filter's estimate after the frame,
    #: then the last re-solve's.
    x: np.ndarray
    #: When each bearing of ``obs`` entered the filter (landmark id -> frame time): this frame's,
    #: or a later one's for a commit's or a marginalization's rays. A window keeps the bearings
    #: before its start that entered after it.
    entered: dict[int, float] = field(default_factory=dict)


@dataclass
class Anchor:
    """The filter's state where a window starts (``relinearize_window``): the Gaussian prior of
    the re-solves over that window, which hold everything the filter had used by then."""

    t: float
    x: np.ndarray
    P: np.ndarray
    blocks: dict  # key -> Block
    landmarks: dict  # source id -> block key
    clone_times: dict  # clone key -> the frame time it was cloned at


class History:
    """What the filter has used since its start, to re-solve it: IMU samples and keyframes."""

    def __init__(self, window_solves: int = 0):
        self.t0: float | None = None  # where the filter's prior holds
        self.imu: list[ImuSample] = []
        self.frames: list[Keyframe] = []
        self._index: dict[float, int] = {}  # frame time -> keyframe
        #: Candidates the initializer marginalized into the poses (never mapped): their stored
        #: bearings are in the batch as landmarks that the reset marginalizes out again.
        self.marginalized: set[int] = set()
        #: Bounded re-solves (``relinearize_window``): a window spans this many re-solve periods
        #: and starts at ``anchors[0]``; what is older is dropped. 0: the whole past (``solve``).
        self.window_solves = int(window_solves)
        self.anchors: deque[Anchor] = deque()
        #: Bearings from before the window's start that entered the filter after it (the rays of
        #: a later commit or marginalization, from clones the start holds):
        #: (landmark id, t, z, pan, sigma, entered).
        self.early: list[tuple[int, float, float, float, float, float]] = []

    @property
    def start(self) -> float | None:
        """Where the window starts (the anchor's time); None: no anchor yet."""
        return self.anchors[0].t if self.anchors else None

    def advance(self, anchor: Anchor) -> None:
        """A re-solve ended (done or failed) with the filter at ``anchor``: a window starts
        there, and the next re-solve's window at the anchor ``window_solves`` re-solves back;
        what is older than that is dropped, so the history stays bounded."""
        self.anchors.append(anchor)
        while len(self.anchors) > self.window_solves:
            self.anchors.popleft()
        ts = self.anchors[0].t
        moved = [(lid, f.t, z, f.pan, f.sigma, f.entered.get(lid, f.t))
                 for f in self.frames if f.t <= ts for lid, z in f.obs.items() if f.entered.get(lid, f.t) > ts]
        self.early = [e for e in self.early if e[5] > ts] + moved
        self.frames = [f for f in self.frames if f.t > ts]
        self._index = {f.t: k for k, f in enumerate(self.frames)}
        self.imu = [s for s in self.imu if s.t > ts]  # a sample holds over the interval ending at its time
        self.t0 = ts
        live = {e[0] for e in self.early} | {lid for f in self.frames for lid in f.obs}
        self.marginalized &= live

    def motion(self, t_start: float, sample: ImuSample) -> None:
        """A prediction from ``t_start`` with ``sample`` (which may be used over two steps, to a
        frame inside its interval and on)."""
        if self.t0 is None:
            self.t0 = float(t_start)
        if not self.imu or sample.t > self.imu[-1].t:
            self.imu.append(sample)

    def frame(self, t: float, pan: float, sigma: float, used: dict[int, float],
              committed: dict[int, list], x_after: np.ndarray, seen: dict[int, float],
              rejected: dict[int, float], marginalized: dict[int, list]) -> None:
        """A frame the filter committed at its time ``t``: ``used``, the bearings of mapped
        landmarks it fused; ``committed``, per landmark mapped by this frame, the sightings
        (``t``, ``z``) its initializer entered it from (this frame's or earlier ones'); ``seen``,
        every bearing of the frame; ``rejected``, the mapped landmarks' bearings it gated out;
        ``marginalized``, per candidate marginalized by this frame, its stored sightings."""
        t = float(t)
        start = self.start
        if self.window_solves and start is None:
            raise RelinearizeError("a frame before the window's first anchor")
        if start is not None and t <= start:
            raise RelinearizeError(f"a frame at {t} s, not after the window's start {start} s")
        k = len(self.frames)
        self.frames.append(Keyframe(t, float(pan), float(sigma), dict(used), dict(seen), dict(rejected),
                                    x_after.copy(), dict.fromkeys(used, t)))
        self._index[t] = k
        self.marginalized.update(marginalized)
        for lid, sightings in (*committed.items(), *marginalized.items()):
            for s in sightings:
                if start is not None and s.t <= start:  # before the window: against the anchor's clone
                    self.early.append((lid, float(s.t), float(s.z), float(s.pan), float(s.sigma), t))
                    continue
                i = self._index.get(float(s.t))
                if i is None:
                    raise RelinearizeError(f"landmark {lid}: a sighting at {s.t} s is not at a frame")
                self.frames[i].obs[lid] = float(s.z)
                self.frames[i].entered[lid] = t

    def keyframe_at(self, t: float) -> int:
        try:
            return self._index[float(t)]
        except KeyError:
            raise RelinearizeError(f"no frame at {t} s") from None


def _bearings(f: Keyframe, which: str) -> dict[int, float]:
    if which == "fused":
        return f.obs
    if which == "ungated":
        return {**f.obs, **f.rejected}
    return f.seen


@dataclass
class Solution:
    """The re-solved filter state, in the filter's layout."""

    x: np.ndarray
    P: np.ndarray
    first: dict
    states: np.ndarray  # (K, 5) the vehicle at every frame: the next re-solve's start
    unknowns: np.ndarray  # the batch solution, as ``smoother.SmootherProblem`` lays it out
    cost: float
    initial_cost: float
    iterations: int
    dof: int


def solve(history: History, t: float, x: np.ndarray, blocks: dict, landmarks: dict, clone_times: dict, *,
          x0, P0, imu_density, sigma_bearing, bearings: str = "fused",
          max_iterations: int = MAX_ITERATIONS) -> Solution:
    """The batch optimum on ``history`` and the filter state built from it, at the filter's
    time ``t`` (the last frame's, or later: the IMU since then is one more interval).

    ``x`` and ``blocks``: the filter's mean and block layout (key -> ``Block``); ``landmarks``:
    source id -> block key of the mapped landmarks; ``clone_times``: clone key -> the frame time
    it was cloned at. Every block must be one or the other. ``bearings``: see ``BEARINGS``."""
    if bearings not in BEARINGS:
        raise ValueError(f"bearings: must be one of {', '.join(BEARINGS)}, got {bearings!r}")
    # Imported here: the smoother brings scipy.stats (30 MB resident), which a service that
    # never re-solves must not pay for (tests/estimator/test_marginalize.py).
    from . import smoother

    if not history.frames or history.t0 is None:
        raise RelinearizeError("no frame yet")
    key_of = {key: lid for lid, key in landmarks.items()}
    for key in blocks:
        if key not in key_of and key not in clone_times:
            raise RelinearizeError(f"block {key!r} is neither a mapped landmark nor a held clone")
    mapped = set(landmarks)
    used = mapped | history.marginalized
    frames = [BearingFrame(f.t, f.pan, tuple((lid, z) for lid, z in _bearings(f, bearings).items() if lid in used),
                           f.sigma)
              for f in history.frames]
    starts = [np.asarray(x0, dtype=float)] + [f.x for f in history.frames]
    if t > history.frames[-1].t:  # predicted past the last frame: the vehicle at t, seeing nothing
        frames.append(BearingFrame(t, 0.0, ()))
        starts.append(x[:N_VEHICLE])
    elif t < history.frames[-1].t:
        raise RelinearizeError(f"the filter at {t} s is before its last frame")
    K = len(frames)
    states = np.vstack(starts)
    problem, x_init, dropped = smoother.build_problem(
        history.imu, frames, t0=history.t0, x0=x0, P0=P0, imu_density=imu_density, sigma_bearing=sigma_bearing,
        initial_states=states,
        initial_landmarks={lid: x[blocks[key].offset : blocks[key].offset + 2] for lid, key in landmarks.items()})
    lost = sorted(mapped - set(problem.landmark_ids))
    if lost:
        why = dropped.get(lost[0], "no bearing of it was fused")
        raise RelinearizeError(f"landmarks {lost[:5]} cannot be re-solved: {why}")
    sol = smoother.levenberg_marquardt(problem.evaluate, x_init, max_iterations=max_iterations,
                                       ftol=smoother.PREFIX_FTOL)
    if not np.all(np.isfinite(sol.x)):
        raise RelinearizeError("the re-solve is not finite")
    X, L = problem.split(sol.x)
    lm_pos = {lid: n for n, lid in enumerate(problem.landmark_ids)}

    # The unknowns the filter keeps, in its layout: vehicle at the last frame, then each block.
    n = len(x)
    where = np.empty(n, dtype=np.intp)
    where[:N_VEHICLE] = 5 * K + np.arange(N_VEHICLE)
    for key, b in blocks.items():
        if key in key_of:
            c = 5 * (K + 1) + 2 * lm_pos[key_of[key]]
            where[b.offset : b.offset + 2] = (c, c + 1)
        else:
            k = history.keyframe_at(clone_times[key]) + 1  # state 0 is t0
            where[b.offset : b.offset + 3] = 5 * k + np.array(POSE)
    x_new, P, first = _filter_state(problem.evaluate, None, sol.x, problem.n, where, x, blocks, set(key_of))
    if not math.isfinite(sol.cost):
        raise RelinearizeError("the re-solve's cost is not finite")
    return Solution(x_new, P, first, X[1 : len(history.frames) + 1].copy(), sol.x, sol.cost, sol.initial_cost,
                    sol.iterations, problem.m - problem.n)


def _filter_state(evaluate, normal, u: np.ndarray, n_unknowns: int, where: np.ndarray, x: np.ndarray, blocks: dict,
                  landmark_keys: set):
    """The filter's state from a batch solution ``u``: the mean (``where``: the unknown of each
    filter index), the marginal of the inverse Hessian over those unknowns, the first estimates.
    ``normal``: as ``smoother.levenberg_marquardt``'s."""
    from scipy.sparse.linalg import splu

    from . import smoother

    n = len(x)
    x_new = u[where].copy()
    # Headings as the filter had them, moved by the (wrapped) correction: the filter's angles
    # are continuous, the batch's are not.
    psi = np.zeros(n, dtype=bool)
    psi[0] = True
    for key, b in blocks.items():
        if key not in landmark_keys:
            psi[b.offset] = True
    x_new[psi] = x[psi] + wrap(x_new[psi] - x[psi])

    _, J = evaluate(u, True)
    H = (J.T @ J).tocsc() if normal is None else normal(J)
    try:
        lu = splu(H, **smoother._SPD_LU)
    except RuntimeError as e:
        raise RelinearizeError(f"the re-solve's Hessian is singular: {e}") from None
    P: np.ndarray = np.empty((n, n))
    for c0 in range(0, n, COLUMN_CHUNK):
        cols = where[c0 : c0 + COLUMN_CHUNK]
        E = np.zeros((n_unknowns, len(cols)))
        E[cols, np.arange(len(cols))] = 1.0
        P[:, c0 : c0 + len(cols)] = lu.solve(E)[where]
    P = 0.5 * (P + P.T)
    if not np.all(np.isfinite(P)):
        raise RelinearizeError("the re-solve's covariance is not finite")
    first = {key: x_new[b.offset : b.offset + b.size].copy() for key, b in blocks.items()}
    return x_new, P, first


# --- the bounded re-solve (``relinearize_window``) ----------------------------------------------


class WindowProblem:
    """The re-solve of a window: the anchor's Gaussian (the filter's mean and covariance at the
    window's start, over its vehicle, landmarks and clones) as a prior, and the window's
    factors: IMU between the frames, their bearings, and the early bearings (before the start,
    entered after it) seen from the anchor's clones.

    Unknowns: the smoother's (``chain``: the ``K+1`` states, state 0 the vehicle at the start,
    then the landmarks), then the anchor's poses ``[psi, x, y]``, one per clone time before the
    start. Residual rows: the prior, the chain's IMU and bearings, the early bearings."""

    def __init__(self, chain, n_poses: int, prior_cols, prior_mean, prior_psi, W_prior, early_pose, early_lm,
                 early_z, early_pan, early_w):
        import scipy.sparse as sp

        self.chain = chain
        self.n = chain.n + 3 * n_poses
        self.n_poses = n_poses
        self._prior_cols, self._prior_mean, self._prior_psi = prior_cols, prior_mean, prior_psi
        self._W = W_prior
        self._e_pose, self._e_lm = early_pose, early_lm  # (m, 3) and (m, 2) unknown indices
        self._e_z, self._e_pan, self._e_w = early_z, early_pan, early_w
        n_p = self._n_prior = len(prior_cols)
        rows, cols = np.repeat(np.arange(n_p), n_p), np.tile(prior_cols, n_p)
        self._J_prior = sp.csr_matrix((W_prior.ravel(), (rows, cols)), shape=(n_p, self.n))
        # Its share of J^T J, the anchor's information: dense and constant, so formed once (as a
        # sparse product it is most of a re-solve's time at a few hundred landmarks).
        self._H_prior = sp.csc_matrix(((W_prior.T @ W_prior).ravel(), (prior_cols[rows], cols)),
                                      shape=(self.n, self.n))
        ne = len(early_z)
        self._e_rows = np.repeat(np.arange(ne), 5)
        self._e_cols = np.column_stack([early_pose, early_lm]).ravel()
        self.m = n_p + (chain.m - 5) + ne

    def normal(self, J):
        """``J^T J`` of ``evaluate``'s Jacobian: the prior's part formed once, the rest's here."""
        rest = J[self._n_prior :]
        return (self._H_prior + (rest.T @ rest)).tocsc()

    def split(self, u: np.ndarray):
        """``u`` as ``(states (K+1, 5), landmarks (N, 2), poses (C, 3))`` views."""
        X, L = self.chain.split(u[: self.chain.n])
        return X, L, u[self.chain.n :].reshape(-1, 3)

    def evaluate(self, u: np.ndarray, jacobian: bool = False):
        import scipy.sparse as sp

        from . import smoother

        e = u[self._prior_cols] - self._prior_mean
        e[self._prior_psi] = wrap(e[self._prior_psi])
        r_p = self._W @ e
        # The chain's own prior rows (its first 5) are zero: the anchor's prior replaces them.
        chain = self.chain.evaluate(u[: self.chain.n], jacobian)
        r_c = (chain[0] if jacobian else chain)[5:]
        pose = u[self._e_pose]
        r_e, e_vals = smoother.bearing_residuals(pose[:, 0], pose[:, 1], pose[:, 2], u[self._e_lm], self._e_z,
                                                 self._e_pan, self._e_w, jacobian)
        r = np.concatenate([r_p, r_c, r_e])
        if not jacobian:
            return r
        Jc = chain[1][5:]
        Jc.resize((Jc.shape[0], self.n))  # the poses' columns, none in the chain's rows
        # All CSR: stacked without a re-sort of the prior's dense rows.
        J = sp.vstack([self._J_prior, Jc,
                       sp.csr_matrix((e_vals, (self._e_rows, self._e_cols)), shape=(len(r_e), self.n))],
                      format="csr")
        return r, J


def solve_window(history: History, t: float, x: np.ndarray, blocks: dict, landmarks: dict, clone_times: dict, *,
                 imu_density, sigma_bearing, bearings: str = "fused",
                 max_iterations: int = MAX_ITERATIONS) -> Solution:
    """The bounded re-solve: the optimum of ``WindowProblem`` over the window that starts at
    ``history.anchors[0]``, and the filter state built from it (as ``solve``; the arguments are
    its, the prior is the anchor's). With the anchor at the filter's start (its prior, nothing
    mapped) this is ``solve``'s problem."""
    if bearings not in BEARINGS:
        raise ValueError(f"bearings: must be one of {', '.join(BEARINGS)}, got {bearings!r}")
    from scipy.linalg import solve_triangular

    from . import smoother

    if not history.anchors:
        raise RelinearizeError("no window start yet")
    a = history.anchors[0]
    key_of = {key: lid for lid, key in landmarks.items()}
    for key in blocks:
        if key not in key_of and key not in clone_times:
            raise RelinearizeError(f"block {key!r} is neither a mapped landmark nor a held clone")
    last = history.frames[-1].t if history.frames else a.t
    if t < last:
        raise RelinearizeError(f"the filter at {t} s is before its last frame")

    # The anchor's poses: one per clone time before the start (the initializer clones a pose
    # once per stored sighting, so clones of one frame are copies, and a copy would make the
    # prior singular); a clone of the start's own frame is the vehicle there, state 0.
    pose_of: dict[float, int] = {}
    pose_key: list = []
    for key, tc in sorted(a.clone_times.items(), key=lambda kv: kv[1]):
        if tc < a.t and tc not in pose_of:
            pose_of[tc] = len(pose_key)
            pose_key.append(key)

    mapped = set(landmarks)
    used = mapped | history.marginalized | set(a.landmarks)
    frames = [BearingFrame(f.t, f.pan, tuple((lid, z) for lid, z in _bearings(f, bearings).items() if lid in used),
                           f.sigma)
              for f in history.frames]
    starts = [a.x[:N_VEHICLE]] + [f.x for f in history.frames]
    if t > last:  # predicted past the last frame: the vehicle at t, seeing nothing
        frames.append(BearingFrame(t, 0.0, ()))
        starts.append(x[:N_VEHICLE])
    K = len(frames)
    states = np.vstack(starts)
    if K:
        Pv = a.P[:N_VEHICLE, :N_VEHICLE]
        data = smoother._prepare(history.imu, frames, t0=a.t, x0=a.x[:N_VEHICLE], P0=0.5 * (Pv + Pv.T),
                                 imu_density=imu_density, sigma_bearing=sigma_bearing)
        deltas, Ts, W_imu = data.deltas, data.Ts, data.W_imu
        s_key, s_lid, s_z, s_pan, s_w = data.s_key, data.s_lid, data.s_z, data.s_pan, data.s_w
    else:
        deltas, Ts, W_imu = np.zeros((0, 5)), np.zeros(0), np.zeros((0, 5, 5))
        s_key, s_lid = np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        s_z = s_pan = s_w = np.zeros(0)
    early = [e for e in history.early if e[0] in used]
    for lid, te, *_ in early:
        if te < a.t and te not in pose_of:
            raise RelinearizeError(f"landmark {lid}: a sighting at {te} s before the window has no clone at its start")

    # Landmarks: the anchor's (in the prior), the mapped ones, and the marginalized candidates
    # with rays here (placed from them; one that cannot be is left out, as the smoother does).
    def pose_start(te):
        return states[0][list(POSE)] if te >= a.t else a.x[a.blocks[pose_key[pose_of[te]]].offset :][:3]

    initial: dict[int, np.ndarray] = {}
    for lid, key in a.landmarks.items():
        initial[lid] = a.x[a.blocks[key].offset : a.blocks[key].offset + 2]
    for lid, key in landmarks.items():
        initial[lid] = x[blocks[key].offset : blocks[key].offset + 2]
    rays: dict[int, list] = {}
    for k, lid, z, pan in zip(s_key.tolist(), s_lid.tolist(), s_z, s_pan):
        if lid not in initial:
            rays.setdefault(lid, []).append((states[k][list(POSE)], pan + z))
    for lid, te, z, pan, *_ in early:
        if lid not in initial:
            rays.setdefault(lid, []).append((pose_start(te), pan + z))
    for lid, rs in rays.items():
        if len(rs) < 2:
            continue
        poses = np.array([p for p, _ in rs])
        point, _ = smoother.triangulate(poses[:, 1:], wrap(poses[:, 0] + np.array([d for _, d in rs])))
        if point is not None:
            initial[lid] = point
    ids = sorted(initial)
    lm_pos = {lid: n for n, lid in enumerate(ids)}
    keep = np.isin(s_lid, ids)
    chain = smoother.SmootherProblem(
        times=np.concatenate([[a.t], [f.t for f in frames]]), x0=np.zeros(5), W0=np.zeros((5, 5)), deltas=deltas,
        Ts=Ts, W_imu=W_imu, b_key=s_key[keep], b_lm=np.searchsorted(np.array(ids, dtype=int), s_lid[keep]),
        b_z=s_z[keep], b_pan=s_pan[keep], b_w=s_w[keep], landmark_ids=ids)
    lm0 = 5 * (K + 1)
    p0 = chain.n

    def pose_cols(te):
        return np.array(POSE) if te >= a.t else p0 + 3 * pose_of[te] + np.arange(3)

    early = [e for e in early if e[0] in lm_pos]
    e_pose = np.array([pose_cols(te) for _, te, *_ in early], dtype=np.intp).reshape(-1, 3)
    e_lm = np.array([lm0 + 2 * lm_pos[lid] + np.arange(2) for lid, *_ in early], dtype=np.intp).reshape(-1, 2)
    e_z = np.array([e[2] for e in early], dtype=float)
    e_pan = np.array([e[3] for e in early], dtype=float)
    e_w = np.array([1.0 / e[4] for e in early], dtype=float)

    # The prior: the anchor's mean and covariance over its vehicle, landmarks and poses.
    col_parts, idx_parts, psi = [np.arange(N_VEHICLE)], [np.arange(N_VEHICLE)], [True] + [False] * (N_VEHICLE - 1)
    for lid, key in a.landmarks.items():
        col_parts.append(lm0 + 2 * lm_pos[lid] + np.arange(2))
        idx_parts.append(a.blocks[key].offset + np.arange(2))
        psi += [False, False]
    for c, key in enumerate(pose_key):
        col_parts.append(p0 + 3 * c + np.arange(3))
        idx_parts.append(a.blocks[key].offset + np.arange(3))
        psi += [True, False, False]
    cols, idx = np.concatenate(col_parts), np.concatenate(idx_parts)
    Pp = a.P[np.ix_(idx, idx)]
    try:
        W_prior = solve_triangular(np.linalg.cholesky(0.5 * (Pp + Pp.T)), np.eye(len(idx)), lower=True)
    except np.linalg.LinAlgError:
        raise RelinearizeError("the anchor's covariance is not positive definite") from None
    problem = WindowProblem(chain, len(pose_key), cols, a.x[idx].copy(), np.array(psi), W_prior, e_pose, e_lm,
                            e_z, e_pan, e_w)

    lost = sorted(mapped - set(ids))
    if lost:
        raise RelinearizeError(f"landmarks {lost[:5]} cannot be re-solved: no bearing of them was fused")
    u0 = np.concatenate([states.ravel(), np.array([initial[i] for i in ids]).reshape(-1),
                         np.array([a.x[a.blocks[k].offset : a.blocks[k].offset + 3] for k in pose_key]).reshape(-1)])
    sol = smoother.levenberg_marquardt(problem.evaluate, u0, max_iterations=max_iterations, ftol=smoother.PREFIX_FTOL,
                                       normal=problem.normal)
    if not (np.all(np.isfinite(sol.x)) and math.isfinite(sol.cost)):
        raise RelinearizeError("the re-solve is not finite")

    where = np.empty(len(x), dtype=np.intp)
    where[:N_VEHICLE] = 5 * K + np.arange(N_VEHICLE)
    for key, b in blocks.items():
        if key in key_of:
            where[b.offset : b.offset + 2] = lm0 + 2 * lm_pos[key_of[key]] + np.arange(2)
        else:
            tc = clone_times[key]
            if tc > a.t:
                where[b.offset : b.offset + 3] = 5 * (history.keyframe_at(tc) + 1) + np.array(POSE)
            elif tc == a.t or tc in pose_of:
                where[b.offset : b.offset + 3] = pose_cols(tc)
            else:
                raise RelinearizeError(f"clone {key!r} at {tc} s: not held at the window's start")
    x_new, P, first = _filter_state(problem.evaluate, problem.normal, sol.x, problem.n, where, x, blocks, set(key_of))
    X, _, _ = problem.split(sol.x)
    return Solution(x_new, P, first, X[1 : len(history.frames) + 1].copy(), sol.x, sol.cost, sol.initial_cost,
                    sol.iterations, problem.m - problem.n)
