"""g2o bearing-only graphs: the parser, the solver, and the Sapienza data set nobody here made."""
import math
from pathlib import Path

import numpy as np
import pytest

from service.estimator import bearing
from service.estimator.angles import wrap
from service.estimator.g2o import (
    BearingEdge,
    G2oError,
    G2oGraph,
    G2oProblem,
    SE2Edge,
    chi2,
    load_g2o,
    parse_g2o,
    solve_g2o,
)

from .numdiff import jacobian

# The project root is two levels up; CI keeps a copy of shared/ next to the clone.
DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "sapienza-bearing-only"


def v2t(p):
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])


def t2v(T):
    return np.array([T[0, 2], T[1, 2], math.atan2(T[1, 0], T[0, 0])])


def synthetic_graph(seed=0, noise=0.0):
    """A curving path of 10 poses among 6 landmarks, FIX in the middle, correlated odometry info."""
    rng = np.random.default_rng(seed)
    poses = {100 + k: np.array([2.0 * k, 0.3 * k * k / 4, 0.15 * k]) for k in range(10)}
    landmarks = {k: np.array([3.0 * k - 1.0, 6.0 + (-1) ** k * 2.0]) for k in range(6)}
    info = np.array([[400.0, 30.0, 10.0], [30.0, 300.0, -20.0], [10.0, -20.0, 2000.0]])
    odo = []
    for k in range(9):
        z = t2v(np.linalg.inv(v2t(poses[100 + k])) @ v2t(poses[101 + k]))
        odo.append(SE2Edge(100 + k, 101 + k, z + noise * rng.normal(size=3), info, 0))
    bear = []
    for p, x in poses.items():
        for lm, xy in landmarks.items():
            z = bearing.predict((x[2], x[0], x[1]), xy, 0.0, jacobians=False)
            bear.append(BearingEdge(p, lm, wrap(z + noise * rng.normal()), 1e4, 0))
    graph = G2oGraph(poses=poses, landmarks={}, odometry=odo, bearings=bear, fixed={104})
    return graph, poses, landmarks


GOOD = """# a comment line
FIX 1
VERTEX_SE2 1 0 0 0
VERTEX_SE2 2 1 0 0.1   # trailing comment
EDGE_SE2 1 2 1 0 0.1 500 0 0 500 0 5000
EDGE_BEARING_SE2_XY 1 10 0.5 100
EDGE_BEARING_SE2_XY 2 10 0.9 100
EDGE_BEARING_SE2_XY 2 11 0.2 100

VERTEX_XY 10 2 1
"""


def test_parse_a_small_graph():
    g = parse_g2o(GOOD.splitlines())
    assert sorted(g.poses) == [1, 2] and list(g.landmarks) == [10] and g.fixed == {1}
    np.testing.assert_allclose(g.poses[2], [1.0, 0.0, 0.1])
    (e,) = g.odometry
    assert (e.i, e.j, e.line) == (1, 2, 5)
    np.testing.assert_allclose(e.information, np.diag([500.0, 500.0, 5000.0]))
    assert [(b.pose, b.landmark, b.line) for b in g.bearings] == [(1, 10, 6), (2, 10, 7), (2, 11, 8)]


V2 = "VERTEX_SE2 1 0 0 0\nVERTEX_SE2 2 0 0 0\n"


@pytest.mark.parametrize(
    "text, line, fragment",
    [
        ("VERTEX_SE2 1 0 0", 1, "expected 4 fields, got 3"),
        ("VERTEX_SE2 1 0 0 nan", 1, "finite"),
        ("VERTEX_SE2 a 0 0 0", 1, "not an integer"),
        ("VERTEX_XY -3 0 0", 1, "negative"),
        ("VERTEX_SE2 1 0 0 x", 1, "expected numbers"),
        ("VERTEX_SE2 1 0 0 0\nVERTEX_XY 1 0 0", 2, "already declared on line 1"),
        ("EDGE_SE3 1 2", 1, "unsupported tag"),
        ("FIX", 1, "at least one id"),
        (V2 + "EDGE_SE2 1 2 1 0 0 500 0 0 -500 0 5000", 3, "not positive definite"),
        (V2 + "EDGE_SE2 1 1 1 0 0 500 0 0 500 0 5000", 3, "itself"),
        (V2 + "EDGE_SE2 1 3 1 0 0 500 0 0 500 0 5000", 3, "3 is not a declared VERTEX_SE2"),
        (V2 + "EDGE_BEARING_SE2_XY 7 10 0.3 10", 3, "7 is not a declared VERTEX_SE2"),
        (V2 + "EDGE_BEARING_SE2_XY 1 2 0.3 10", 3, "is a pose, not a landmark"),
        (V2 + "EDGE_BEARING_SE2_XY 1 10 0.3 0", 3, "information must be > 0"),
        ("FIX 7\n" + V2, 1, "FIX: 7 is not a declared VERTEX_SE2"),
    ],
)
def test_parse_errors_name_the_line(text, line, fragment):
    with pytest.raises(G2oError, match=f"^<g2o>:{line}: .*{fragment}"):
        parse_g2o(text.splitlines())


def test_se2_error_follows_g2o_convention():
    # With identity information the residual is t2v(Z^-1 Xi^-1 Xj), computed here by matrices.
    rng = np.random.default_rng(1)
    Xi, Xj, Z = (rng.normal(size=3) * [3, 3, 2] for _ in range(3))
    g = G2oGraph(poses={0: Xi, 1: Xj, 2: np.zeros(3)}, odometry=[SE2Edge(0, 1, Z, np.eye(3), 0)], fixed={2})
    p = G2oProblem(g, g.poses, {})
    expected = t2v(np.linalg.inv(v2t(Z)) @ np.linalg.inv(v2t(Xi)) @ v2t(Xj))
    np.testing.assert_allclose(p.evaluate(p.x_init), expected, atol=1e-12)


def test_jacobian_matches_finite_differences():
    graph, poses, landmarks = synthetic_graph(noise=0.01)
    p = G2oProblem(graph, poses, landmarks)
    x = p.x_init + np.random.default_rng(2).normal(scale=0.05, size=p.n)
    _, J = p.evaluate(x, True)
    J_num = jacobian(p.evaluate, x)
    scale = np.abs(J_num).max(axis=0, keepdims=True) + 1.0
    np.testing.assert_allclose(J.toarray() / scale, J_num / scale, atol=1e-6)


def test_noiseless_graph_is_solved_exactly_from_a_perturbed_start():
    graph, poses, landmarks = synthetic_graph()
    rng = np.random.default_rng(3)
    jolt = {i: rng.normal(scale=[0.3, 0.3, 0.05]) for i in poses if i not in graph.fixed}
    graph.poses = {i: x + jolt.get(i, 0.0) for i, x in poses.items()}
    sol = solve_g2o(graph)  # landmarks triangulated from the perturbed poses
    assert sol.converged and sol.chi2 < 1e-15 and not sol.dropped
    for i, x in poses.items():
        np.testing.assert_allclose(sol.poses[i][:2], x[:2], atol=1e-8)
        assert abs(wrap(sol.poses[i][2] - x[2])) < 1e-9
    for lm, xy in landmarks.items():
        np.testing.assert_allclose(sol.landmarks[lm], xy, atol=1e-8)


def test_solve_refuses_a_free_gauge():
    graph, _, _ = synthetic_graph()
    graph.fixed = set()
    with pytest.raises(ValueError, match="FIX"):
        solve_g2o(graph)


def rms(a, b, ids, n=2):
    return float(np.sqrt(np.mean([np.sum((a[i][:n] - b[i][:n]) ** 2) for i in ids])))


@pytest.mark.skipif(not DATA.is_dir(), reason=f"data set not found at {DATA} (shared/ next to the clone)")
def test_sapienza_from_initial_guess_reaches_ground_truth():
    """``gt.g2o`` turns out to be the least-squares optimum of its own edges, not a noise-free truth.

    Evidence: its chi2 (1862) is what an optimum should give (3032 residuals - 1182 unknowns =
    1850 +- 61), and solving from it moves nothing by more than the file's 6-digit rounding. So
    "reaching gt within the noise" is made strict: every pose and landmark of the solution from
    ``ig.g2o`` lies within 1% of its own posterior standard deviation of gt; the chi2 is no
    higher than gt's (gt is a feasible point); and the error is a tiny fraction of ig's.
    """
    gt, ig = load_g2o(DATA / "gt.g2o"), load_g2o(DATA / "ig.g2o")
    assert (len(gt.poses), len(gt.landmarks), len(ig.landmarks)) == (301, 141, 0)
    sol = solve_g2o(ig)
    assert sol.converged
    # Landmarks with a single bearing have no determined position: the only ones left out.
    assert set(sol.dropped) == {69, 112, 114}
    assert all("fewer than 2" in why for why in sol.dropped.values())

    kept = {lm: gt.landmarks[lm] for lm in sol.landmarks}
    at_gt = G2oProblem(gt, gt.poses, kept)
    chi2_gt = float(np.sum(at_gt.evaluate(at_gt.x_init) ** 2))
    assert sol.chi2 <= chi2_gt * (1 + 1e-9), (sol.chi2, chi2_gt)
    assert chi2_gt - sol.chi2 < 0.1  # and equal to rounding: gt is the optimum
    assert chi2(gt, gt.poses, gt.landmarks) == pytest.approx(chi2_gt, abs=1e-3)

    # Posterior standard deviations at the solution (Gauss-Newton information, dense: n = 1176).
    at_sol = G2oProblem(gt, sol.poses, sol.landmarks)
    _, J = at_sol.evaluate(at_sol.x_init, True)
    var = np.diag(np.linalg.inv((J.T @ J).toarray()))
    e = at_sol.x_init - at_gt.x_init
    nf = 3 * len(at_sol.free_ids)
    e[2:nf:3] = wrap(e[2:nf:3])
    assert np.all(np.abs(e) < 0.01 * np.sqrt(var))

    ids = sorted(gt.poses)
    ig_err, sol_err = rms(ig.poses, gt.poses, ids), rms(sol.poses, gt.poses, ids)
    assert sol_err < 1e-4 * ig_err, (sol_err, ig_err)
    assert rms(sol.landmarks, gt.landmarks, sorted(sol.landmarks)) < 1e-4
