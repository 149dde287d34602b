"""2-D bearing-only pose graphs in g2o text format: parse, and solve by nonlinear least squares.

This is the check of the batch solver on data nobody here generated (the Sapienza data set,
docs/method.md#data-sets). Supported lines: ``VERTEX_SE2 id x y theta``, ``VERTEX_XY id x y``,
``EDGE_SE2 i j dx dy dtheta`` followed by the upper triangle of its 3x3 information,
``EDGE_BEARING_SE2_XY pose landmark bearing information``, ``FIX id [id ...]``; ``#`` comments.

g2o conventions: an SE2 edge measures the pose of ``j`` in the frame of ``i``, with error
``t2v(Z^-1 (Xi^-1 Xj))``; a bearing is ``atan2`` of the landmark in the pose frame, i.e.
``bearing.predict`` with no pan. Poses are ``[x, y, theta]`` here, as in the file.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, NamedTuple

import numpy as np
import scipy.sparse as sp

from . import bearing
from .angles import wrap
from .smoother import levenberg_marquardt, triangulate


class G2oError(ValueError):
    """A malformed g2o file; the message names the source and the line."""


class SE2Edge(NamedTuple):
    i: int
    j: int
    measurement: np.ndarray  # [dx, dy, dtheta]: pose j in the frame of pose i
    information: np.ndarray  # 3x3
    line: int


class BearingEdge(NamedTuple):
    pose: int
    landmark: int
    bearing: float  # rad, counter-clockwise from the pose's x axis
    information: float
    line: int


@dataclass
class G2oGraph:
    poses: dict[int, np.ndarray] = field(default_factory=dict)  # id -> [x, y, theta]
    landmarks: dict[int, np.ndarray] = field(default_factory=dict)  # id -> [x, y]; may be partial
    odometry: list[SE2Edge] = field(default_factory=list)
    bearings: list[BearingEdge] = field(default_factory=list)
    fixed: set[int] = field(default_factory=set)


_ARITY = {"VERTEX_SE2": 5, "VERTEX_XY": 4, "EDGE_SE2": 12, "EDGE_BEARING_SE2_XY": 5}


def parse_g2o(lines: Iterable[str], source: str = "<g2o>") -> G2oGraph:
    """Parse g2o text; every error names ``source:line``."""
    graph = G2oGraph()
    vertex_line: dict[int, int] = {}
    fix_lines: list[tuple[int, int]] = []
    for n, raw in enumerate(lines, start=1):
        tokens = raw.split("#", 1)[0].split()
        if not tokens:
            continue
        where = f"{source}:{n}"
        tag = tokens[0]

        def ident(tok):
            try:
                v = int(tok)
            except ValueError:
                raise G2oError(f"{where}: {tag}: id {tok!r} is not an integer") from None
            if v < 0:
                raise G2oError(f"{where}: {tag}: id {v} is negative")
            return v

        def numbers(toks):
            try:
                v = np.array([float(t) for t in toks])
            except ValueError:
                raise G2oError(f"{where}: {tag}: expected numbers, got {' '.join(toks)!r}") from None
            if not np.all(np.isfinite(v)):
                raise G2oError(f"{where}: {tag}: values must be finite")
            return v

        if tag == "FIX":
            if len(tokens) < 2:
                raise G2oError(f"{where}: FIX: expected at least one id")
            fix_lines += [(ident(t), n) for t in tokens[1:]]
            continue
        if tag not in _ARITY:
            raise G2oError(f"{where}: unsupported tag {tag!r}")
        if len(tokens) != _ARITY[tag]:
            raise G2oError(f"{where}: {tag}: expected {_ARITY[tag] - 1} fields, got {len(tokens) - 1}")
        if tag.startswith("VERTEX"):
            vid = ident(tokens[1])
            if vid in vertex_line:
                raise G2oError(f"{where}: {tag}: id {vid} already declared on line {vertex_line[vid]}")
            vertex_line[vid] = n
            (graph.poses if tag == "VERTEX_SE2" else graph.landmarks)[vid] = numbers(tokens[2:])
        elif tag == "EDGE_SE2":
            i, j = ident(tokens[1]), ident(tokens[2])
            if i == j:
                raise G2oError(f"{where}: EDGE_SE2: connects pose {i} to itself")
            values = numbers(tokens[3:])
            info = np.zeros((3, 3))
            info[np.triu_indices(3)] = values[3:]
            info += np.triu(info, 1).T
            if np.any(np.linalg.eigvalsh(info) <= 0.0):
                raise G2oError(f"{where}: EDGE_SE2: information matrix is not positive definite")
            graph.odometry.append(SE2Edge(i, j, values[:3], info, n))
        else:
            p, lm = ident(tokens[1]), ident(tokens[2])
            z, info = numbers(tokens[3:])
            if not info > 0.0:
                raise G2oError(f"{where}: EDGE_BEARING_SE2_XY: information must be > 0, got {info}")
            graph.bearings.append(BearingEdge(p, lm, float(z), float(info), n))

    # Edges and FIX may precede the vertices they name: check references once all are read.
    for e in graph.odometry:
        for v in (e.i, e.j):
            if v not in graph.poses:
                raise G2oError(f"{source}:{e.line}: EDGE_SE2: {v} is not a declared VERTEX_SE2")
    for b in graph.bearings:
        if b.pose not in graph.poses:
            raise G2oError(f"{source}:{b.line}: EDGE_BEARING_SE2_XY: {b.pose} is not a declared VERTEX_SE2")
        if b.landmark in graph.poses:  # undeclared landmarks are fine: they get triangulated
            raise G2oError(f"{source}:{b.line}: EDGE_BEARING_SE2_XY: {b.landmark} is a pose, not a landmark")
    for vid, n in fix_lines:
        if vid not in graph.poses:
            raise G2oError(f"{source}:{n}: FIX: {vid} is not a declared VERTEX_SE2")
        graph.fixed.add(vid)
    return graph


def load_g2o(path: str | Path) -> G2oGraph:
    path = Path(path)
    with path.open() as f:
        return parse_g2o(f, source=str(path))


class G2oProblem:
    """Residuals and analytic Jacobian of a graph; unknowns are the poses not fixed, then landmarks.

    Residual rows: 3 per SE2 edge (whitened by ``chol(information)^T``), then one per bearing to
    a landmark in ``landmarks`` (bearings to the others are left out).
    """

    def __init__(self, graph: G2oGraph, poses: dict[int, np.ndarray], landmarks: dict[int, np.ndarray]):
        self.pose_ids = sorted(poses)
        self.free_ids = [p for p in self.pose_ids if p not in graph.fixed]
        self.landmark_ids = sorted(landmarks)
        self._fixed = {p: np.asarray(poses[p], float) for p in graph.fixed}
        pcol = {p: 3 * k for k, p in enumerate(self.free_ids)}
        lcol = {lm: 3 * len(self.free_ids) + 2 * k for k, lm in enumerate(self.landmark_ids)}
        self.n = 3 * len(self.free_ids) + 2 * len(self.landmark_ids)
        self.x_init = np.concatenate(
            [np.asarray(poses[p], float) for p in self.free_ids]
            + [np.asarray(landmarks[lm], float) for lm in self.landmark_ids]
            + [np.zeros(0)]
        )
        odo = graph.odometry
        bear = [e for e in graph.bearings if e.landmark in lcol]
        self._oi = [e.i for e in odo]
        self._oj = [e.j for e in odo]
        self._Z = np.array([e.measurement for e in odo]).reshape(-1, 3)
        self._W = np.array([np.linalg.cholesky(e.information).T for e in odo]).reshape(-1, 3, 3)
        self._bp = [e.pose for e in bear]
        self._bl = [e.landmark for e in bear]
        self._bz = np.array([e.bearing for e in bear])
        self._bw = np.sqrt([e.information for e in bear])
        no, nb = len(odo), len(bear)
        self.m = 3 * no + nb
        # Sparsity pattern; columns of fixed poses are -1 and get masked out.
        def col3(p):
            return np.arange(3) + pcol[p] if p in pcol else np.full(3, -1)

        oc = np.array([np.concatenate([col3(i), col3(j)]) for i, j in zip(self._oi, self._oj)]).reshape(-1, 6)
        orow = 3 * np.arange(no)[:, None] + np.arange(3)[None, :]
        o_rows = np.broadcast_to(orow[:, :, None], (no, 3, 6)).ravel()
        o_cols = np.broadcast_to(oc[:, None, :], (no, 3, 6)).ravel()
        bc = np.array([np.concatenate([col3(p), [lcol[lm], lcol[lm] + 1]]) for p, lm in zip(self._bp, self._bl)])
        b_rows = np.repeat(3 * no + np.arange(nb), 5)
        b_cols = bc.reshape(-1)
        rows = np.concatenate([o_rows, b_rows]).astype(int)
        cols = np.concatenate([o_cols, b_cols]).astype(int)
        self._keep = cols >= 0
        self._rows, self._cols = rows[self._keep], cols[self._keep]

    def values(self, x: np.ndarray):
        """``x`` as ``(poses, landmarks)`` dicts, fixed poses included."""
        poses = dict(self._fixed)
        for k, p in enumerate(self.free_ids):
            poses[p] = x[3 * k : 3 * k + 3].copy()
        off = 3 * len(self.free_ids)
        landmarks = {lm: x[off + 2 * k : off + 2 * k + 2].copy() for k, lm in enumerate(self.landmark_ids)}
        return poses, landmarks

    def evaluate(self, x: np.ndarray, jacobian: bool = False):
        poses, landmarks = self.values(x)
        # SE2 edges: e = [Q (tj - ti) - Rz^T tz, theta_j - theta_i - theta_z], Q = R(theta_i + theta_z)^T.
        Pi = np.array([poses[i] for i in self._oi]).reshape(-1, 3)
        Pj = np.array([poses[j] for j in self._oj]).reshape(-1, 3)
        Z = self._Z
        d = Pj[:, :2] - Pi[:, :2]
        a = Pi[:, 2] + Z[:, 2]
        ca, sa, cz, sz = np.cos(a), np.sin(a), np.cos(Z[:, 2]), np.sin(Z[:, 2])
        q = np.column_stack([ca * d[:, 0] + sa * d[:, 1], -sa * d[:, 0] + ca * d[:, 1]])
        tz = np.column_stack([cz * Z[:, 0] + sz * Z[:, 1], -sz * Z[:, 0] + cz * Z[:, 1]])
        e = np.column_stack([q - tz, wrap(Pj[:, 2] - Pi[:, 2] - Z[:, 2])])
        r_odo = np.einsum("kab,kb->ka", self._W, e).ravel()
        # Bearings: r = sqrt(info) wrap(z - h), h from the shared camera model with no pan.
        nb = len(self._bz)
        h = np.empty(nb)
        B = np.empty((nb if jacobian else 0, 5))  # dh/d[x, y, theta, xl, yl]
        for n, (p, lm) in enumerate(zip(self._bp, self._bl)):
            px, py, th = poses[p]
            if jacobian:
                h[n], Z_pose, Z_l = bearing.predict((th, px, py), landmarks[lm], 0.0)
                B[n] = Z_pose[1], Z_pose[2], Z_pose[0], Z_l[0], Z_l[1]
            else:
                h[n] = bearing.predict((th, px, py), landmarks[lm], 0.0, jacobians=False)
        r = np.concatenate([r_odo, self._bw * wrap(self._bz - h)])
        if not jacobian:
            return r
        no = len(Z)
        E_i = np.zeros((no, 3, 6))  # de/d[pose i, pose j]
        E_i[:, 0, 0], E_i[:, 0, 1], E_i[:, 1, 0], E_i[:, 1, 1] = -ca, -sa, sa, -ca
        E_i[:, 0, 2], E_i[:, 1, 2] = q[:, 1], -q[:, 0]  # d(Q d)/dtheta_i = -J Q d
        E_i[:, 0, 3], E_i[:, 0, 4], E_i[:, 1, 3], E_i[:, 1, 4] = ca, sa, -sa, ca
        E_i[:, 2, 2], E_i[:, 2, 5] = -1.0, 1.0
        vals = np.concatenate([(self._W @ E_i).ravel(), (-self._bw[:, None] * B).ravel()])
        J = sp.csr_matrix((vals[self._keep], (self._rows, self._cols)), shape=(self.m, self.n))
        return r, J


def chi2(graph: G2oGraph, poses: dict[int, np.ndarray], landmarks: dict[int, np.ndarray]) -> float:
    """Sum of squared whitened errors of every edge at the given values (all must be present)."""
    missing = {e.landmark for e in graph.bearings} - set(landmarks)
    if missing:
        raise ValueError(f"chi2: no value for landmarks {sorted(missing)}")
    problem = G2oProblem(graph, poses, landmarks)
    r = problem.evaluate(problem.x_init)
    return float(r @ r)


@dataclass
class G2oSolution:
    poses: dict[int, np.ndarray]  # id -> [x, y, theta], theta wrapped
    landmarks: dict[int, np.ndarray]
    chi2: float  # over the edges kept (all of them unless landmarks were dropped)
    initial_chi2: float
    iterations: int
    converged: bool
    dropped: dict[int, str] = field(default_factory=dict)  # landmark id -> why it was left out


def solve_g2o(graph: G2oGraph, max_iterations: int = 50) -> G2oSolution:
    """Least-squares poses and landmarks, starting from the graph's vertices.

    Landmarks without a vertex are triangulated from their bearings at the initial poses; those
    seen from fewer than two poses, or that cannot be triangulated, are dropped and reported.
    The FIX'ed poses anchor the gauge; without one the problem is singular, so it is refused.
    """
    if not graph.fixed:
        raise ValueError("solve_g2o: no FIX: the gauge (a rigid motion of everything) is free")
    landmarks = dict(graph.landmarks)
    dropped: dict[int, str] = {}
    rays: dict[int, list[BearingEdge]] = {}
    for e in graph.bearings:
        rays.setdefault(e.landmark, []).append(e)
    for lm, edges in sorted(rays.items()):
        if lm in landmarks:
            continue
        if len({e.pose for e in edges}) < 2:
            dropped[lm] = "seen from fewer than 2 poses"
            continue
        P = np.array([graph.poses[e.pose] for e in edges])
        point, reason = triangulate(P[:, :2], P[:, 2] + np.array([e.bearing for e in edges]))
        if point is None:
            dropped[lm] = reason
        else:
            landmarks[lm] = point
    problem = G2oProblem(graph, graph.poses, landmarks)
    sol = levenberg_marquardt(problem.evaluate, problem.x_init, max_iterations=max_iterations)
    poses, lms = problem.values(sol.x)
    for p in poses.values():
        p[2] = wrap(p[2])
    return G2oSolution(poses, lms, sol.cost, sol.initial_cost, sol.iterations, sol.converged, dropped)
