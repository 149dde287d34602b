"""State bookkeeping against plain dense algebra."""
import numpy as np
import pytest

from service.estimator.state import State, StateError


def random_state(rng, blocks=(2, 3, 2)):
    n = 5 + sum(blocks)
    A = rng.normal(size=(n, n))
    P = A @ A.T + n * np.eye(n)
    x = rng.normal(size=n)
    st = State(64, x[:5], P[:5, :5])
    o = 5
    for i, size in enumerate(blocks):
        # Insert with the right cross-covariances by augmenting from nothing, then overwrite.
        st.augment(("b", i), x[o : o + size], [], np.zeros((size, 0)), np.eye(size))
        o += size
    st._P[:n, :n] = P
    return st, x.copy(), P.copy()


def test_augment_matches_dense_formula():
    rng = np.random.default_rng(1)
    st, x, P = random_state(rng)
    n = x.size
    idx = [0, 3, 4, 8]
    G = rng.normal(size=(2, 4))
    noise = np.diag([0.3, 0.2])
    st.augment("new", [1.0, 2.0], idx, G, noise)
    A = np.zeros((n + 2, n))
    A[:n] = np.eye(n)
    A[n:, idx] = G
    expected = A @ P @ A.T
    expected[n:, n:] += noise
    np.testing.assert_allclose(st.P, expected, atol=1e-12)
    np.testing.assert_array_equal(st.mean("new"), [1.0, 2.0])


def test_remove_matches_deleting_rows_and_columns():
    rng = np.random.default_rng(2)
    st, x, P = random_state(rng)
    blk = st.block(("b", 1))
    keep = np.setdiff1d(np.arange(x.size), blk.indices)
    st.remove(("b", 1))
    np.testing.assert_array_equal(st.x, x[keep])
    np.testing.assert_array_equal(st.P, P[np.ix_(keep, keep)])
    # Later blocks moved down; their means followed.
    np.testing.assert_array_equal(st.mean(("b", 2)), x[10:12])
    with pytest.raises(StateError):
        st.block(("b", 1))


def test_deferred_cross_block_equals_immediate_propagation():
    rng = np.random.default_rng(3)
    st, x, P = random_state(rng)
    full = P.copy()
    for _ in range(7):
        F = np.eye(5) + 0.05 * rng.normal(size=(5, 5))
        Q = np.diag(rng.uniform(0.01, 0.1, 5))
        st.propagate_vehicle(x[:5], F, Q)
        Ff = np.eye(x.size)
        Ff[:5, :5] = F
        full = Ff @ full @ Ff.T
        full[:5, :5] += Q
    np.testing.assert_allclose(st.P, full, atol=1e-10)


def test_full_state_refuses_to_grow():
    st = State(8, np.zeros(5), np.eye(5))
    st.augment("a", [0.0, 0.0], [3, 4], np.eye(2))
    with pytest.raises(StateError, match="state full"):
        st.augment("b", [0.0, 0.0], [3, 4], np.eye(2))
    assert st.n == 7
