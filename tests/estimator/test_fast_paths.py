"""The fast paths of issue 9 against their plain definitions: the symmetric rank-m downdate, the
state's transactions (rollback is exact, with no copy of P), removing several blocks at once,
the pairs of sightings scored together, and pending() deciding again only on a change."""
import copy
import itertools

import numpy as np
import pytest

from service.estimator import state as state_mod
from service.estimator.filter import EkfSlam, FilterConfig
from service.estimator.initializers import delayed, make_initializer
from service.estimator.state import State, StateError, lower_downdate
from service.estimator.triangulation import intersect
from service.estimator.vehicle import N_VEHICLE, POSE
from service.samples import BearingFrame, ImuSample


def random_state(n_blocks=12, size=2, seed=0, max_dim=200):
    rng = np.random.default_rng(seed)
    st = State(max_dim, rng.standard_normal(N_VEHICLE), np.eye(N_VEHICLE) * 0.1)
    for i in range(n_blocks):
        st.augment(("b", i), rng.standard_normal(size), list(POSE), rng.standard_normal((size, 3)),
                   np.eye(size) * (0.5 + i))
    return st


@pytest.mark.parametrize("n", [7, 128, 300])
@pytest.mark.parametrize("in_place", [True, False])
def test_lower_downdate_is_the_rank_m_update_on_the_lower_triangle_and_reads_nothing_above(n, in_place):
    rng = np.random.default_rng(n)
    A = rng.standard_normal((n, n))
    P = A @ A.T + n * np.eye(n)
    W = rng.standard_normal((n, 9))
    expected = P - W @ W.T
    src = np.tril(P) + np.triu(np.full((n, n), np.nan), 1)  # the upper triangle is stale
    dst = src if in_place else np.full((n, n), np.nan)
    lower_downdate(src, W, dst)
    low = np.tril_indices(n)
    np.testing.assert_allclose(dst[low], expected[low], rtol=0, atol=1e-12 * np.abs(P).max())
    for r0 in range(0, n, state_mod.UPDATE_BLOCK):  # each diagonal block whole and symmetric
        d = np.tril(dst[r0 : r0 + state_mod.UPDATE_BLOCK, r0 : r0 + state_mod.UPDATE_BLOCK])
        assert np.all(np.isfinite(d))


def test_every_reader_sees_the_symmetric_covariance_the_upper_triangle_is_never_read():
    st = random_state(n_blocks=80, seed=13, max_dim=400)  # 165 states: two update blocks
    F = np.eye(N_VEHICLE) + np.random.default_rng(1).standard_normal((N_VEHICLE, N_VEHICLE)) * 0.2
    st.propagate_vehicle(st.x[:N_VEHICLE], F, np.eye(N_VEHICLE) * 1e-3)
    st.flush()
    P = st.P
    n = st.n
    iu = np.triu_indices(n, 1)
    poison = iu[0] >= N_VEHICLE  # the map's upper triangle: stale storage
    st._P[iu[0][poison], iu[1][poison]] = np.nan
    np.testing.assert_array_equal(st.P, P)
    runs = ([0, 3, 40, 41, 160], [3, 4, 5, 6, 7, 90, *range(100, 112), 164], [0, 3, 4, *range(116, 165)],
            [*range(2, 30), 0, 3, 4], [70, *range(150, 165), 3, *range(20, 40)], [*range(60, 70), 64, 65, 66])
    for cols in runs:  # runs of columns (read as blocks), at the end, the start, unsorted
        np.testing.assert_array_equal(st.columns(cols), P[:, cols])
        np.testing.assert_array_equal(st._rows(np.array(cols)), P[cols])  # augment's rows
    idx = np.array([[1, 7, 8, 100], [150, 3, 20, 21]])
    np.testing.assert_array_equal(st.sub_covs(idx), np.stack([P[np.ix_(i, i)] for i in idx]))
    np.testing.assert_array_equal(st.cov(("b", 30)), P[65:67, 65:67])
    means, covs = st.means_covs([("b", 30), ("b", 2)])
    np.testing.assert_array_equal(covs, [P[65:67, 65:67], P[9:11, 9:11]])
    np.testing.assert_array_equal(means, [st.x[65:67], st.x[9:11]])
    st.check_health()
    rng = np.random.default_rng(2)
    G = rng.standard_normal((2, 6))
    ref = dense_augment(P, [3, 4, 60, 61, 62, 140], G, np.eye(2))
    st.augment("new", [0.0, 0.0], [3, 4, 60, 61, 62, 140], G, np.eye(2))
    np.testing.assert_allclose(st.P, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    W = rng.standard_normal((st.n, 4)) * 0.01
    st.apply_correction(np.zeros(st.n), W)
    ref = ref - W @ W.T
    tol = 1e-12 * np.abs(ref).max()
    # Read before the deferred correction is applied: each reader subtracts it itself.
    np.testing.assert_allclose(st.sub_covs(idx), np.stack([ref[np.ix_(i, i)] for i in idx]), rtol=0, atol=tol)
    np.testing.assert_allclose(st.sub_cov(idx[1]), ref[np.ix_(idx[1], idx[1])], rtol=0, atol=tol)
    np.testing.assert_allclose(st.means_covs([("b", 30)])[1][0], ref[65:67, 65:67], rtol=0, atol=tol)
    np.testing.assert_allclose(st.cov(("b", 30)), ref[65:67, 65:67], rtol=0, atol=tol)
    np.testing.assert_allclose(st.columns([3, 70]), ref[:, [3, 70]], rtol=0, atol=tol)
    assert st._pending is not None  # none of them applied it
    np.testing.assert_allclose(st.P, ref, rtol=0, atol=tol)
    st.remove_many([("b", 2), ("b", 50)])
    keep = np.r_[0:9, 11:105, 107:st.n + 4]
    Pr = st.P
    np.testing.assert_array_equal(Pr[N_VEHICLE:], Pr[:, N_VEHICLE:].T)  # all but the vehicle block
    np.testing.assert_allclose(Pr, ref[np.ix_(keep, keep)], rtol=0, atol=1e-12 * np.abs(ref).max())


def test_a_rollback_restores_every_bit_after_flush_update_augment_and_removal():
    st = random_state()
    F = np.eye(N_VEHICLE)
    F[3, 1] = 0.1
    st.propagate_vehicle(st.x[:N_VEHICLE] + 0.1, F, np.eye(N_VEHICLE) * 1e-3)  # a pending Phi
    n, x, P_raw, phi = st.n, st.x.copy(), st._P[: st.n, : st.n].copy(), st._phi.copy()
    blocks = {k: (b.offset, b.size) for k, b in st._blocks.items()}
    rng = np.random.default_rng(1)
    st.begin()
    st.augment(("new", 0), [1.0, 2.0], [0, 3, 4], rng.standard_normal((2, 3)), np.eye(2))  # flushes Phi
    st.apply_correction(rng.standard_normal(st.n) * 0.01, rng.standard_normal((st.n, 3)) * 0.01)
    st.remove_many([("b", 2), ("b", 7), ("new", 0)])
    st.apply_correction(rng.standard_normal(st.n) * 0.01, rng.standard_normal((st.n, 2)) * 0.01)
    st.rollback()
    assert st.n == n and {k: (b.offset, b.size) for k, b in st._blocks.items()} == blocks
    np.testing.assert_array_equal(st.x, x)
    np.testing.assert_array_equal(st._P[:n, :n], P_raw)
    np.testing.assert_array_equal(st._phi, phi)


def test_a_committed_transaction_is_the_same_as_no_transaction():
    a, b = random_state(seed=4), random_state(seed=4)
    rng = np.random.default_rng(2)
    W, dx = rng.standard_normal((a.n, 4)) * 0.01, rng.standard_normal(a.n) * 0.01
    a.begin()
    a.apply_correction(dx, W)
    a.remove_many([("b", 3)])
    a.commit()
    b.apply_correction(dx, W)
    b.remove_many([("b", 3)])
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)
    # The second buffer is reused: a later transaction still rolls back exactly.
    P = a.P.copy()
    a.begin()
    a.apply_correction(dx[: a.n], W[: a.n])
    a.rollback()
    np.testing.assert_array_equal(a.P, P)
    with pytest.raises(StateError):
        a.rollback()


@pytest.mark.parametrize("in_transaction", [False, True])
def test_a_removal_applies_a_deferred_correction_to_the_kept_states(in_transaction):
    # The initializing frame's order: a correction deferred, then the clones removed; the
    # removal's pass applies W to the kept rows only (before and after the removed blocks).
    st = random_state(n_blocks=80, seed=21, max_dim=400)
    P, n = st.P, st.n
    W = np.random.default_rng(3).standard_normal((n, 25)) * 0.01
    if in_transaction:
        st.begin()
    st.apply_correction(np.zeros(n), W)
    gone = [("b", 40), ("b", 41), ("b", 75)]
    drop = np.concatenate([st.block(k).indices for k in gone])
    keep = np.setdiff1d(np.arange(n), drop)
    st.remove_many(gone)
    assert st._pending is None
    ref = (P - W @ W.T)[np.ix_(keep, keep)]
    Pr = st.P
    np.testing.assert_allclose(Pr, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
    np.testing.assert_array_equal(Pr[:N_VEHICLE, N_VEHICLE:], Pr[N_VEHICLE:, :N_VEHICLE].T)
    if in_transaction:
        st.rollback()
        np.testing.assert_array_equal(st.P, P)


def test_removing_several_blocks_at_once_equals_removing_them_one_by_one():
    for keys in ([("b", 0), ("b", 5), ("b", 11)], [("b", 11)], [("b", 3), ("b", 4)]):
        for txn in (False, True):
            a, b = random_state(seed=7), random_state(seed=7)
            if txn:
                a.begin()  # out of place, into the second buffer
            a.remove_many(keys)
            for k in keys:
                b.remove(k)
            np.testing.assert_array_equal(a.x, b.x)
            np.testing.assert_array_equal(a.P, b.P)
            assert {k: (v.offset, v.size) for k, v in a._blocks.items()} == {k: (v.offset, v.size) for k, v in b._blocks.items()}


def driven_filter(name="constrained", seconds=6.0, **params):
    """A filter whose candidates hold several clones: a vehicle on a circle seeing 5 unmapped points."""
    filt = EkfSlam(FilterConfig(max_landmarks=50), make_initializer(name, **params), t0=0.0)
    filt.state.x[:] = [np.pi / 2, 0.0, 1.0, 5.0, 0.0]
    pts = {100 + i: np.array(p) for i, p in enumerate([(0, 0), (20, 5), (-15, 10), (3, -25), (30, 30)])}
    w = 0.2
    for k in range(1, int(seconds * 200) + 1):
        t = k / 200
        filt.predict(ImuSample(t, w, 0.0, 0.2))
        if k % 10 == 0:
            phi = w * t
            x, y, psi = 5 * np.cos(phi), 5 * np.sin(phi), phi + np.pi / 2
            obs = tuple((i, float(np.arctan2(p[1] - y, p[0] - x) - psi)) for i, p in pts.items())
            obs = tuple((i, (z + np.pi) % (2 * np.pi) - np.pi) for i, z in obs)
            filt.update(BearingFrame(t, 0.0, obs))
    return filt


def test_pairs_scored_together_equal_the_per_pair_definition():
    filt = driven_filter(seconds=1.5)
    init = filt.initializer
    cands = [c for c in init.candidates.values() if len(c.stored) >= 3]
    assert cands
    x = filt.state.x
    for cand in cands:
        pairs = list(itertools.combinations(cand.stored, 2))
        for (a, b), p in zip(pairs, init._pairs(filt.port, pairs)):
            ia, ib = init._pose_idx(filt.port, a), init._pose_idx(filt.port, b)
            ix = intersect(x[list(ia[1:])], x[ia[0]] + a.pan + a.z, x[list(ib[1:])], x[ib[0]] + b.pan + b.z)
            G = np.column_stack([ix.L_th1, ix.L_p1, ix.L_th2, ix.L_p2])
            P6 = filt.state.sub_cov(np.array(ia + ib))
            noise = a.sigma**2 * np.outer(ix.L_th1, ix.L_th1) + b.sigma**2 * np.outer(ix.L_th2, ix.L_th2)
            np.testing.assert_allclose(p.ix.point, ix.point, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose([p.ix.r1, p.ix.r2, p.ix.parallax], [ix.r1, ix.r2, ix.parallax], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(p.G_x, G, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(p.cov, G @ P6 @ G.T + noise, rtol=1e-10, atol=1e-14)
            G_rel = G - np.hstack([np.zeros((2, 4)), np.eye(2)])  # d(L - p_b)
            cov_relative = G_rel @ P6 @ G_rel.T + noise
            np.testing.assert_allclose(p.cov_relative, cov_relative, rtol=1e-10, atol=1e-14)
            # The score, in closed form, is the trace of that covariance.
            assert p.score == pytest.approx(np.trace(cov_relative), rel=1e-9)
            np.testing.assert_array_equal(p.point, p.ix.point)
            assert p.in_front == ix.in_front


def test_pending_decides_again_only_for_a_changed_candidate():
    # Never initialized by quality, and the forced bound loose: every candidate has a best pair.
    filt = driven_filter(seconds=1.5, rel_sigma_max=1e-9, rel_sigma_max_forced=10.0, max_sightings=40)
    init = filt.initializer
    fresh = copy.deepcopy(init)
    fresh._pending_choice = {}
    first = init.pending(filt.port)
    calls = []
    real = init._pairs

    def counting(f, pairs):
        calls.append(len(pairs))
        return real(f, pairs)

    init._pairs = counting
    again = init.pending(filt.port)
    assert calls and all(c <= 1 for c in calls)  # one pair per candidate, not every stored pair
    reference = fresh.pending(filt.port)
    assert sum(p.point is not None for p in first) >= 2
    for a, b, c in zip(first, again, reference):
        assert a.source_id == b.source_id == c.source_id
        for u, v in ((a, b), (b, c)):
            assert (u.point is None) == (v.point is None)
            if u.point is not None:
                np.testing.assert_array_equal(u.point, v.point)
                np.testing.assert_array_equal(u.cov, v.cov)


def test_the_initializer_copy_is_independent():
    filt = driven_filter(seconds=1.0)
    init = filt.initializer
    dup = copy.deepcopy(init)
    lid, cand = next(iter(init.candidates.items()))
    dup.candidates[lid].stored[0].t += 100.0
    dup.candidates[lid].stored.pop()
    dup.counters["x"] += 1
    assert init.candidates[lid].stored[0].t != dup.candidates[lid].stored[0].t
    assert len(init.candidates[lid].stored) == len(dup.candidates[lid].stored) + 1
    assert "x" not in init.counters and dup.params is init.params


def test_block_size_does_not_change_the_update():
    st = random_state(n_blocks=90, seed=9, max_dim=400)
    rng = np.random.default_rng(3)
    W = rng.standard_normal((st.n, 5))
    out = []
    for block in (16, 128):
        old, state_mod.UPDATE_BLOCK = state_mod.UPDATE_BLOCK, block
        try:
            P = st.P.copy()
            lower_downdate(P, W, P)
            P = np.tril(P) + np.tril(P, -1).T
        finally:
            state_mod.UPDATE_BLOCK = old
        out.append(P)
    np.testing.assert_allclose(out[0], out[1], rtol=0, atol=1e-12 * np.abs(out[0]).max())


def test_a_snapshot_reuses_the_storage_of_the_one_it_replaces():
    st = random_state(seed=5)
    old = st.snapshot()
    st.apply_correction(np.zeros(st.n), np.random.default_rng(0).standard_normal((st.n, 2)) * 0.01)
    x, P = st.x.copy(), st.P.copy()
    new = st.snapshot(reuse=old)
    assert new.buffer is old.buffer and np.shares_memory(new.lower, old.buffer)
    st.remove_many([("b", 0)])
    st.restore(new)
    np.testing.assert_array_equal(st.x, x)
    np.testing.assert_array_equal(st.P, P)
    big = random_state(n_blocks=60, seed=5)
    assert big.snapshot(reuse=new).buffer is not new.buffer  # too small: new storage


def test_a_snapshot_is_half_a_copy_and_restores_every_bit_with_an_asymmetric_vehicle_block():
    st = random_state(n_blocks=150, seed=11, max_dim=400)  # 305 states: several row blocks
    F = np.eye(N_VEHICLE) + np.random.default_rng(3).standard_normal((N_VEHICLE, N_VEHICLE)) * 0.3
    st.propagate_vehicle(st.x[:N_VEHICLE], F, np.eye(N_VEHICLE) * 1e-3)
    st.flush()
    P = st.P.copy()
    assert not np.array_equal(P[:N_VEHICLE, :N_VEHICLE], P[:N_VEHICLE, :N_VEHICLE].T)  # F P F^T rounds
    snap = st.snapshot()
    assert snap.lower.size + snap.vehicle_rows.size < 0.6 * P.size
    np.testing.assert_array_equal(snap.P, P)
    st.apply_correction(np.zeros(st.n), np.random.default_rng(4).standard_normal((st.n, 3)) * 0.01)
    st.remove_many([("b", k) for k in range(0, 150, 2)])
    st.restore(snap)
    assert st.P.tobytes() == P.tobytes()


def dense_augment(P, idx, G, noise):
    """``A P A^T + [0, 0; 0, noise]`` with ``A = [I; G at idx]``, written out."""
    n, k = P.shape[0], G.shape[0]
    out = np.zeros((n + k, n + k))
    out[:n, :n] = P
    out[n:, :n] = G @ P[idx, :]
    out[:n, n:] = out[n:, :n].T
    out[n:, n:] = G @ P[np.ix_(idx, idx)] @ G.T + noise
    return out


def test_the_covariance_follows_the_state_size_across_re_layouts_in_and_out_of_transactions():
    """The row stride grows with the state (a re-layout every few dozen states) and shrinks
    after large removals; inside a transaction a re-layout must leave the rollback point intact."""
    rng = np.random.default_rng(12)
    st = State(1000, rng.standard_normal(N_VEHICLE), np.eye(N_VEHICLE) * 0.1)
    caps = {st._cap}
    grown_in_txn = 0
    for i in range(220):
        grows = st.n + 2 > st._cap
        txn = grows or i % 3 == 1  # every growth inside a transaction, every other one rolled back
        before = (st.n, st.P.copy(), st._cap)
        if txn:
            st.begin()
        G = rng.standard_normal((2, 3))
        expected = dense_augment(st.P, list(POSE), G, np.eye(2))
        st.augment(("b", i), rng.standard_normal(2), list(POSE), G, np.eye(2))
        np.testing.assert_allclose(st.P, expected, rtol=0, atol=1e-9)
        grown_in_txn += grows
        if txn and (grown_in_txn % 2 if grows else i % 2):
            st.rollback()
            assert st.n == before[0] and st.P.tobytes() == before[1].tobytes()
            st.augment(("b", i), rng.standard_normal(2), list(POSE), G, np.eye(2))
        elif txn:
            st.commit()
        caps.add(st._cap)
        assert st.n <= st._cap <= state_mod.capacity(st.n, st.max_dim)
    assert len(caps) > 4  # it did re-lay out, up
    big = st._cap
    for txn in (False, True):
        keep = [k for k in st.keys()][: (st.n - N_VEHICLE) // 8]
        gone = [k for k in st.keys() if k not in keep]
        idx = np.r_[np.arange(N_VEHICLE), np.concatenate([st.block(k).indices for k in keep])]
        expected = st.P[np.ix_(idx, idx)]
        if txn:
            st.begin()
        st.remove_many(gone)
        if txn:
            st.commit()
        np.testing.assert_array_equal(st.P, expected)
        assert st._cap < big  # and down
        for k in keep[:3]:
            np.testing.assert_array_equal(st.cov(k), expected[st.block(k).offset:][:2, st.block(k).offset:][:, :2])
        # grow back for the second round
        for i in range(220, 400):
            st.augment(("c", txn, i), rng.standard_normal(2), list(POSE), rng.standard_normal((2, 3)), np.eye(2))
        big = st._cap


def test_storage_past_the_live_block_is_given_back():
    flat = state_mod.reserved_zeros(1 << 20)
    flat[:] = 1.0
    state_mod.release_beyond(flat, 1000)
    assert flat[:1000].min() == 1.0
    import mmap

    first = -(-8 * 1000 // mmap.PAGESIZE) * mmap.PAGESIZE // 8  # the first whole page past them
    assert flat[first - 1] == 1.0 and flat[first] == 0.0 and flat[-1] == 0.0  # released: zeros again


def test_blocks_stay_in_offset_order_and_tile_the_state_through_removals_and_appends():
    # remove_many shifts only the blocks after the lowest one removed, found from the end of
    # the block table: that needs the table in offset order.
    st = random_state(n_blocks=10, seed=5)
    rng = np.random.default_rng(3)
    for step in range(6):
        keys = list(st.keys())
        st.remove_many([keys[i] for i in rng.choice(len(keys), size=2, replace=False)])
        st.augment(("new", step), [0.0, 0.0, 0.0], list(POSE), np.eye(3))
        offset = N_VEHICLE
        for key in st.keys():
            assert st.block(key).offset == offset, (step, key)
            offset += st.block(key).size
        assert offset == st.n


def test_the_direct_lapack_qr_and_inverse_give_numpys_digits():
    rng = np.random.default_rng(5)
    for m in (2, 3, 5, 17, 33):
        for scale in (1e-3, 1.0, 1e3):
            A = rng.standard_normal((m, 2)) * scale
            Q, R = np.linalg.qr(A, mode="complete")
            Qd, Rd = delayed.qr_complete(A)
            np.testing.assert_array_equal(Qd, Q)
            assert Qd.flags.c_contiguous  # as numpy's: the products of Q take the same BLAS paths
            np.testing.assert_array_equal(Rd, R[:2])
            np.testing.assert_array_equal(delayed.inverse(Rd), np.linalg.inv(R[:2]))
    with pytest.raises(np.linalg.LinAlgError):
        delayed.inverse(np.zeros((2, 2)))


def test_the_tail_run_found_by_bisection_is_the_plain_scans():
    def scan(idx):  # the definition: walk back from the end while consecutive, past the vehicle
        k = len(idx) - 1
        while k > 0 and idx[k - 1] == idx[k] - 1 and idx[k - 1] >= N_VEHICLE:
            k -= 1
        ok = len(idx) >= state_mod.RUN_BLOCK and idx[-1] >= N_VEHICLE and len(idx) - k >= state_mod.RUN_BLOCK
        return (k, idx[k], len(idx) - k) if ok else (len(idx), 0, 0)

    rng = np.random.default_rng(4)
    for _ in range(3000):
        head = sorted(rng.choice(40, rng.integers(0, 20), replace=False).tolist())
        if rng.random() < 0.3:  # unsorted heads too: the ends may only look like a run
            head = rng.integers(0, 40, len(head)).tolist()
        s = int(rng.integers(0, 40))
        idx = head + list(range(s, s + int(rng.integers(0, 20))))
        assert state_mod._tail_run(idx) == scan(idx), idx
