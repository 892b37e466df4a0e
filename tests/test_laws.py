"""The update laws: batch independence (what makes distributed == simulated) and closed forms."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from poscon.shared.sim import laws


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 12), st.integers(1, 12), st.integers(2, 300), st.integers(0, 2**31))
def test_matvec_slices_do_not_depend_on_batch_size(r, c, G, seed):
    rng = np.random.default_rng(seed)
    M, x, A = rng.normal(size=(G, r, c)), rng.normal(size=(G, c)), rng.normal(size=(r, c))
    full, shared = laws.matvec(M, x), laws.matvec(A, x)
    for g in {0, G // 2, G - 1}:
        assert np.array_equal(laws.matvec(M[g:g + 1], x[g:g + 1])[0], full[g])
        assert np.array_equal(laws.matvec(A, x[g:g + 1])[0], shared[g])
        assert np.allclose(full[g], M[g] @ x[g], rtol=1e-14, atol=1e-14)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.integers(1, 40), st.integers(0, 2**31), st.booleans())
def test_consensus_slots_equal_each_agents_own_sum(n0, G, seed, signed_zeros):
    """The simulator's slot layout gives every follower the bits its agent computes alone (signs
    of zeros included), and the sum is the plain one in neighbour order."""
    rng = np.random.default_rng(seed)
    if signed_zeros:  # differences of exactly +-0 and rows with no neighbour at all
        pick = lambda *shape: rng.choice([0.0, -0.0, 1.0, -1.0], size=shape)  # noqa: E731
    else:
        pick = lambda *shape: rng.normal(size=shape)  # noqa: E731
    w = pick(G, n0)
    deg = np.sort(rng.integers(0, 6, G))[::-1]  # non-increasing, as the layout requires
    nbrs = [pick(d, n0) for d in deg]
    slots = [np.array([nbrs[r][s] for r in range(G) if deg[r] > s]).reshape(-1, n0) for s in range(int(deg[0]))]
    got = laws.consensus_term(w, slots)
    for r in range(G):
        alone = laws.consensus_term(w[r:r + 1], nbrs[r][None])  # the agent's call, (1, D, n0)
        as_rows = laws.consensus_term(w[r:r + 1], [v[None] for v in nbrs[r]])  # the follower's list
        assert alone[0].tobytes() == got[r].tobytes() == as_rows[0].tobytes()
        ref = np.zeros(n0)
        for v in nbrs[r]:
            ref = ref + (v - w[r])
        assert np.array_equal(got[r], ref)


def test_scalar_closed_form():
    """One scalar follower hearing a constant leader: w~(k) = (1-mu)^k c and
    x(k) = c + lam^k (x(0) - c) - K2 c (lam^k - rho^k) / (lam - rho) with lam = a + K1, rho = 1 - mu."""
    a, b, k1, mu, c, x_init = 0.7, 1.0, -0.3, 0.25, 2.0, 5.0
    X, U = 1.0, (1 - a) / b
    k2 = U - k1 * X
    fb = laws.FollowerBatch.stack([(np.array([[a]]), np.array([[b]]), np.array([[1.0]]),
                                    np.array([[k1]]), np.array([[k2]]), np.zeros((1, 1)))], False)
    A0 = np.array([[1.0]])
    row, x0 = np.array([[0.0, x_init, 0.0, 0.0]]), np.array([[c]])  # [w | x | y | u]
    laws.follower_emit(fb, row[:, :2], out=row[:, 2:])
    lam, rho = a + k1, 1 - mu
    for k in range(60):
        w, x, y, u = row[0]
        x_ref = c + lam**k * (x_init - c) - k2 * c * (lam**k - rho**k) / (lam - rho)
        assert abs(x - x_ref) < 1e-12
        assert abs(w - c * (1 - rho**k)) < 1e-12
        assert y == x and abs(u - (k1 * x + k2 * w)) < 1e-12
        wv = laws.consensus_term(row[:, :1], x0[:, None, :])
        row = laws.follower_step(fb, A0, mu, row, wv)
        x0 = laws.leader_step(A0, x0)


def test_output_feedback_error_dynamics():
    """x - eta evolves by (A - K3 C) alone (the proof of Theorem 2), whatever the input."""
    rng = np.random.default_rng(3)
    A, B, C = rng.random((3, 3)) * 0.3, rng.random((3, 1)), rng.random((1, 3))
    K1, K2, K3 = -rng.random((1, 3)), rng.random((1, 2)), rng.random((3, 1)) * 0.1
    fb = laws.FollowerBatch.stack([(A, B, C, K1, K2, K3)], True)
    row = np.concatenate((rng.random((1, 2)), rng.random((1, 3)), np.zeros((1, 3)), np.zeros((1, 2))), axis=1)
    laws.follower_emit(fb, row[:, :fb.head], out=row[:, fb.head:])
    A0 = np.eye(2)
    for _ in range(30):
        nxt = laws.follower_step(fb, A0, 0.1, row, rng.random((1, 2)))
        err, err_next = row[0, 2:5] - row[0, 5:8], nxt[0, 2:5] - nxt[0, 5:8]
        assert np.allclose(err_next, (A - K3 @ C) @ err, atol=1e-12)
        row = nxt


def _models(rng, G, n, m, q, n0):
    return [(rng.normal(size=(n, n)), rng.normal(size=(n, m)), rng.normal(size=(q, n)), rng.normal(size=(m, n)),
             rng.normal(size=(m, n0)), rng.normal(size=(n, q))) for _ in range(G)]


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 3), st.integers(1, 3), st.integers(1, 4), st.integers(1, 50),
       st.integers(0, 2**31), st.booleans())
def test_emit_is_y_equals_cx_and_u_equals_k1z_plus_k2w(n, m, q, n0, G, seed, of):
    """The fused product [y | u] = EMIT [w | x | eta] against the two formulas of the paper, slice
    by slice, and batch independence of the fused product."""
    rng = np.random.default_rng(seed)
    mats = _models(rng, G, n, m, q, n0)
    fb = laws.FollowerBatch.stack(mats, of)
    x, eta, w = rng.normal(size=(G, n)), rng.normal(size=(G, n)), rng.normal(size=(G, n0))
    head = np.concatenate((w, x, eta) if of else (w, x), axis=1)
    assert fb.head == head.shape[1] and fb.n0 == n0
    yu = laws.follower_emit(fb, head)
    assert yu.shape == (G, q + m)
    for g in {0, G // 2, G - 1}:
        A, B, C, K1, K2, K3 = mats[g]
        z = eta[g] if of else x[g]
        assert np.allclose(yu[g, :q], C @ x[g], rtol=1e-13, atol=1e-13)
        assert np.allclose(yu[g, q:], K1 @ z + K2 @ w[g], rtol=1e-13, atol=1e-13)
        one = laws.follower_emit(laws.FollowerBatch.stack([mats[g]], of), head[g:g + 1])
        assert one.tobytes() == yu[g].tobytes()


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 3), st.integers(1, 3), st.integers(1, 50), st.integers(0, 2**31),
       st.booleans())
def test_plant_step_is_ax_plus_bu_and_the_local_observer(n, m, q, G, seed, of):
    """x(k+1) = A x + B u and eta(k+1) = (A - K3 C) eta + B u + K3 y (one product with PLANT from
    the row's tail [x | eta | y | u]), against the paper's formulas slice by slice; batch independence."""
    rng = np.random.default_rng(seed)
    mats = _models(rng, G, n, m, q, 2)
    fb = laws.FollowerBatch.stack(mats, of)
    x, eta, u, y = rng.normal(size=(G, n)), rng.normal(size=(G, n)), rng.normal(size=(G, m)), rng.normal(size=(G, q))
    tail = np.concatenate((x, eta, y, u) if of else (x, y, u), axis=1)
    xe = laws.plant_step(fb, tail)
    assert xe.shape == (G, 2 * n if of else n)
    for g in {0, G // 2, G - 1}:
        A, B, C, K1, K2, K3 = mats[g]
        assert np.allclose(xe[g, :n], A @ x[g] + B @ u[g], rtol=1e-13, atol=1e-13)
        if of:
            assert np.allclose(xe[g, n:], (A - K3 @ C) @ eta[g] + B @ u[g] + K3 @ y[g], rtol=1e-13, atol=1e-13)
        one = laws.plant_step(laws.FollowerBatch.stack([mats[g]], of), tail[g:g + 1])
        assert one.tobytes() == xe[g].tobytes()


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 3), st.integers(1, 3), st.integers(1, 4), st.integers(1, 30),
       st.integers(0, 2**31), st.booleans(), st.integers(1, 12))
def test_an_agent_stepping_its_row_in_place_gets_the_batch_bits(n, m, q, n0, G, seed, of, steps):
    """What an agent does (the laws into ``out=`` views of two rows taking turns, G = 1) gives,
    step after step, the bits of ``follower_step`` on all G followers at once and of the
    simulator's way (the inputs assembled by concatenation): the same products of the same numbers."""
    rng = np.random.default_rng(seed)
    mats = _models(rng, G, n, m, q, n0)
    fb = laws.FollowerBatch.stack(mats, of)
    A0, mu = rng.normal(size=(n0, n0)), 0.3
    width = fb.head + q + m
    rows = rng.normal(size=(G, width))
    laws.follower_emit(fb, rows[:, :fb.head], out=rows[:, fb.head:])
    mine = []
    for g in range(G):
        one = laws.FollowerBatch.stack([mats[g]], of)
        state = np.zeros((2, width))
        state[0] = rows[g]
        mine.append((one, state))
    for _ in range(steps):
        wv = rng.normal(size=(G, n0))
        batch = laws.follower_step(fb, A0, mu, rows, wv)
        # the simulator's way: each law on inputs assembled from separate arrays
        w, x, eta = rows[:, :n0], rows[:, n0:n0 + n], rows[:, n0 + n:fb.head]
        yu = rows[:, fb.head:]
        w_sim = laws.distributed_observer_step(A0, mu, np.ascontiguousarray(w), wv)
        xe_sim = laws.plant_step(fb, np.concatenate((x, eta, yu) if of else (x, yu), axis=1))
        yu_sim = laws.follower_emit(fb, np.concatenate((w_sim, xe_sim), axis=1))
        assert np.array_equal(np.concatenate((w_sim, xe_sim, yu_sim), axis=1), batch, equal_nan=True)
        for g, (one, state) in enumerate(mine):
            r, o = state[0:1], state[1:2]
            laws.distributed_observer_step(A0, mu, r[:, :n0], wv[g:g + 1], out=o[:, :n0])
            laws.plant_step(one, r[:, n0:], out=o[:, n0:one.head])
            laws.follower_emit(one, o[:, :one.head], out=o[:, one.head:])
            assert o[0].tobytes() == batch[g].tobytes()
            state[[0, 1]] = state[[1, 0]]
        rows = batch
