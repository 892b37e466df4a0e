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
                                    np.array([[k1]]), np.array([[k2]]), np.zeros((1, 1)))])
    A0 = np.array([[1.0]])
    x, w, x0 = np.array([[x_init]]), np.zeros((1, 1)), np.array([[c]])
    lam, rho = a + k1, 1 - mu
    for k in range(60):
        x_ref = c + lam**k * (x_init - c) - k2 * c * (lam**k - rho**k) / (lam - rho)
        assert abs(x[0, 0] - x_ref) < 1e-12
        assert abs(w[0, 0] - c * (1 - rho**k)) < 1e-12
        out = laws.follower_emit(fb, False, x, x, w)
        wv = laws.consensus_term(w, x0[:, None, :])
        x, _, w = laws.follower_advance(fb, False, A0, mu, x, x, w, out, wv)
        x0 = laws.leader_step(A0, x0)


def test_output_feedback_error_dynamics():
    """x - eta evolves by (A - K3 C) alone (the proof of Theorem 2), whatever the input."""
    rng = np.random.default_rng(3)
    A, B, C = rng.random((3, 3)) * 0.3, rng.random((3, 1)), rng.random((1, 3))
    K1, K2, K3 = -rng.random((1, 3)), rng.random((1, 2)), rng.random((3, 1)) * 0.1
    fb = laws.FollowerBatch.stack([(A, B, C, K1, K2, K3)])
    x, eta, w = rng.random((1, 3)), np.zeros((1, 3)), rng.random((1, 2))
    A0 = np.eye(2)
    for _ in range(30):
        out = laws.follower_emit(fb, True, x, eta, w)
        xn, en, wn = laws.follower_advance(fb, True, A0, 0.1, x, eta, w, out, rng.random((1, 2)))
        assert np.allclose(xn - en, ((A - K3 @ C) @ (x - eta)[0])[None], atol=1e-12)
        x, eta, w = xn, en, wn


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 3), st.integers(1, 3), st.integers(1, 4), st.integers(1, 50),
       st.integers(0, 2**31), st.booleans())
def test_emit_is_y_equals_cx_and_u_equals_k1z_plus_k2w(n, m, q, n0, G, seed, of):
    """The fused product [y; u] = [[C 0 (0)], [(0) K1 K2]] [x; (eta;) w] against the two formulas
    of the paper, slice by slice, and batch independence of the fused product."""
    rng = np.random.default_rng(seed)
    mats = [(rng.normal(size=(n, n)), rng.normal(size=(n, m)), rng.normal(size=(q, n)), rng.normal(size=(m, n)),
             rng.normal(size=(m, n0)), rng.normal(size=(n, q))) for _ in range(G)]
    fb = laws.FollowerBatch.stack(mats)
    x, eta, w = rng.normal(size=(G, n)), rng.normal(size=(G, n)), rng.normal(size=(G, n0))
    out = laws.follower_emit(fb, of, x, eta, w)
    assert out.y.shape == (G, q) and out.u.shape == (G, m)
    for g in {0, G // 2, G - 1}:
        A, B, C, K1, K2, K3 = mats[g]
        z = eta[g] if of else x[g]
        assert np.allclose(out.y[g], C @ x[g], rtol=1e-13, atol=1e-13)
        assert np.allclose(out.u[g], K1 @ z + K2 @ w[g], rtol=1e-13, atol=1e-13)
        one = laws.follower_emit(laws.FollowerBatch.stack([mats[g]]), of, x[g:g + 1], eta[g:g + 1], w[g:g + 1])
        assert one.y.tobytes() == out.y[g].tobytes() and one.u.tobytes() == out.u[g].tobytes()


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 3), st.integers(1, 3), st.integers(1, 50), st.integers(0, 2**31),
       st.booleans())
def test_plant_step_is_ax_plus_bu_and_the_local_observer(n, m, q, G, seed, of):
    """x(k+1) = A x + B u and eta(k+1) = (A - K3 C) eta + B u + K3 y (fused into one product under
    output feedback), against the paper's formulas slice by slice; batch independence."""
    rng = np.random.default_rng(seed)
    mats = [(rng.normal(size=(n, n)), rng.normal(size=(n, m)), rng.normal(size=(q, n)), rng.normal(size=(m, n)),
             rng.normal(size=(m, 2)), rng.normal(size=(n, q))) for _ in range(G)]
    fb = laws.FollowerBatch.stack(mats)
    x, eta, u, y = rng.normal(size=(G, n)), rng.normal(size=(G, n)), rng.normal(size=(G, m)), rng.normal(size=(G, q))
    xn, en = laws.plant_step(fb, of, x, eta, u, y)
    for g in {0, G // 2, G - 1}:
        A, B, C, K1, K2, K3 = mats[g]
        assert np.allclose(xn[g], A @ x[g] + B @ u[g], rtol=1e-13, atol=1e-13)
        want_eta = (A - K3 @ C) @ eta[g] + B @ u[g] + K3 @ y[g] if of else eta[g]
        assert np.allclose(en[g], want_eta, rtol=1e-13, atol=1e-13)
        one = laws.plant_step(laws.FollowerBatch.stack([mats[g]]), of, x[g:g + 1], eta[g:g + 1], u[g:g + 1],
                              y[g:g + 1])
        assert one[0].tobytes() == xn[g].tobytes() and one[1].tobytes() == en[g].tobytes()
