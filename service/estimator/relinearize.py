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
from dataclasses import dataclass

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


class History:
    """What the filter has used since its start, to re-solve it: IMU samples and keyframes."""

    def __init__(self):
        self.t0: float | None = None  # where the filter's prior holds
        self.imu: list[ImuSample] = []
        self.frames: list[Keyframe] = []
        self._index: dict[float, int] = {}  # frame time -> keyframe
        #: Candidates the initializer marginalized into the poses (never mapped): their stored
        #: bearings are in the batch as landmarks that the reset marginalizes out again.
        self.marginalized: set[int] = set()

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
        k = len(self.frames)
        self.frames.append(Keyframe(float(t), float(pan), float(sigma), dict(used), dict(seen), dict(rejected),
                                    x_after.copy()))
        self._index[float(t)] = k
        self.marginalized.update(marginalized)
        for lid, sightings in (*committed.items(), *marginalized.items()):
            for s in sightings:
                i = self._index.get(float(s.t))
                if i is None:
                    raise RelinearizeError(f"landmark {lid}: a sighting at {s.t} s is not at a frame")
                self.frames[i].obs[lid] = float(s.z)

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
    from scipy.sparse.linalg import splu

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
    x_new = sol.x[where].copy()
    # Headings as the filter had them, moved by the (wrapped) correction: the filter's angles
    # are continuous, the batch's are not.
    psi = np.zeros(n, dtype=bool)
    psi[0] = True
    for key, b in blocks.items():
        if key not in key_of:
            psi[b.offset] = True
    x_new[psi] = x[psi] + wrap(x_new[psi] - x[psi])

    _, J = problem.evaluate(sol.x, True)
    H = (J.T @ J).tocsc()
    try:
        lu = splu(H, **smoother._SPD_LU)
    except RuntimeError as e:
        raise RelinearizeError(f"the re-solve's Hessian is singular: {e}") from None
    P: np.ndarray = np.empty((n, n))
    for c0 in range(0, n, COLUMN_CHUNK):
        cols = where[c0 : c0 + COLUMN_CHUNK]
        E = np.zeros((problem.n, len(cols)))
        E[cols, np.arange(len(cols))] = 1.0
        P[:, c0 : c0 + len(cols)] = lu.solve(E)[where]
    P = 0.5 * (P + P.T)
    first = {key: x_new[b.offset : b.offset + b.size].copy() for key, b in blocks.items()}
    dof = problem.m - problem.n
    if not (math.isfinite(sol.cost) and np.all(np.isfinite(P))):
        raise RelinearizeError("the re-solve's covariance is not finite")
    return Solution(x_new, P, first, X[1 : len(history.frames) + 1].copy(), sol.x, sol.cost, sol.initial_cost, sol.iterations, dof)
