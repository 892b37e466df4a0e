"""The certified bound on a faulty run and positivity under drops: the closed form against a direct
iteration of the observer error, dense against Lanczos, closed forms on long runs, the observer's
positivity over random plans (and a drop pattern that breaks it above the bound)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from poscon.shared.model.fault_realization import FaultRealization, graph_link_rows, realization_from_arrays, realize
from poscon.shared.model.faults import parse_faults
from poscon.shared.model.scenario import Scenario
from poscon.shared.theory.bounds import (BOUND_RTOL, DENSE_MAX_N, ErrorBound, NotCertified, certify, drop_positivity,
                                         observer_error_norm, phi_dense, within_bound)
from tests.test_faults import PAPER_A0, edges, make_scenario

METHODS_RTOL = 1e-6
"""Dense SVD and Lanczos agree on ||Phi(T)||_2 to this relative accuracy (eigsh asked for 1e-12)."""
EXACT_RTOL = 1e-9
"""Closed forms and products formed two ways agree to rounding (T factors of size ~1)."""


def random_scenario(rng: np.random.Generator, N: int, P: int = 2, A0: np.ndarray = PAPER_A0) -> Scenario:
    """P random graphs on followers 1..N: random edges, a few one-way arcs, >= 1 leader link."""
    graphs = []
    for _ in range(P):
        pairs = [(i, j) for i in range(1, N + 1) for j in range(i + 1, N + 1) if rng.random() < 0.5]
        one_way = [(i, j) for i in range(1, N + 1) for j in range(1, N + 1) if i != j and rng.random() < 0.15]
        lead = [i for i in range(1, N + 1) if rng.random() < 0.4] or [int(rng.integers(1, N + 1))]
        graphs.append((edges(*pairs) + one_way, lead))
    return make_scenario(N, graphs, A0)


def own_h(N: int, used: np.ndarray) -> np.ndarray:
    """H = L + B of the used links (rows [j, i]), built here by hand: H_ii += 1 per link into i,
    H_ij -= 1 per follower link j -> i."""
    H = np.zeros((N, N))
    for j, i in used.tolist():
        H[i - 1, i - 1] += 1
        if j:
            H[i - 1, j - 1] -= 1
    return H


def own_nonneg_bound(sc: Scenario) -> float:
    return 1.0 / max(own_h(sc.N, graph_link_rows(g)).diagonal().max() for g in sc.graphs)


def random_drops(seed: int, N: int, T: int, share: float = 0.4, P: int = 2
                 ) -> tuple[Scenario, FaultRealization, list[np.ndarray], np.random.Generator]:
    """A random scenario, a random drop mask per step (each link lost with probability ``share``),
    the realization made from the mask's record form, and H(k) built by hand from the same mask."""
    rng = np.random.default_rng(seed)
    sc = random_scenario(rng, N, P)
    sigma = rng.integers(0, P, T)
    rows, Hs = [], []
    for k in range(T):
        L = graph_link_rows(sc.graphs[sigma[k]])
        lost = rng.random(len(L)) < share
        rows += [[k, j, i] for j, i in L[lost].tolist()]
        Hs.append(own_h(N, L[~lost]))
    real = realization_from_arrays({"fault_drops": np.array(rows, dtype=np.int64).reshape(-1, 3)}, sc, sigma)
    return sc, real, Hs, rng


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.integers(1, 5), st.integers(1, 30), st.floats(0.05, 1.5))
def test_measured_error_within_the_bound_and_the_closed_form_exact(seed, N, T, mu_frac):
    sc, real, Hs, rng = random_drops(seed, N, T)
    mu = mu_frac * own_nonneg_bound(sc)
    P0, x0 = rng.uniform(0.5, 2.0, 3), rng.uniform(0.0, 5.0, 3)
    w0 = np.tile(x0, N)  # w~(0) = 1 (x) x0(0), w(0) = 0
    wt, Phi = w0, np.eye(N)
    for H in Hs:  # the error recursion, iterated directly
        wt = np.kron(np.eye(N) - mu * H, PAPER_A0) @ wt
        Phi = (np.eye(N) - mu * H) @ Phi
    b = certify(real, sc, mu, P0, x0)
    assert isinstance(b, ErrorBound) and b.method == "dense"
    measured = observer_error_norm(wt.reshape(N, 3), P0)
    assert measured <= b.bound * (1 + BOUND_RTOL) and within_bound(measured, b)
    if b.leader_factor <= 1 + 1e-15:  # Assumption 1 holds for this P0 and T: the coarser bound too
        assert measured <= b.contraction_bound * (1 + BOUND_RTOL)
    # w~(T) = (Phi(T) (x) A0^T) w~(0), with Phi(T) = M_{T-1} ... M_0 formed by the module and here
    scale = max(1.0, float(np.abs(Phi).max()))
    assert_allclose(phi_dense(real, sc, mu), Phi, rtol=0, atol=EXACT_RTOL * scale)
    A0T = np.linalg.matrix_power(PAPER_A0, T)
    assert_allclose(np.kron(phi_dense(real, sc, mu), A0T) @ w0, wt, rtol=0, atol=EXACT_RTOL * scale * x0.max())
    assert b.phi_norm == pytest.approx(np.linalg.norm(Phi, 2), rel=EXACT_RTOL, abs=1e-300)
    s = np.sqrt(P0)
    assert b.leader_factor == pytest.approx(np.linalg.norm(s[:, None] * A0T / s[None, :], 2), rel=EXACT_RTOL)
    assert b.initial_error == pytest.approx(observer_error_norm(w0.reshape(N, 3), P0), rel=EXACT_RTOL)
    # the per-step product can only be larger (submultiplicativity)
    assert b.log10_per_step >= b.log10_phi_norm - 1e-12
    assert b.overstatement >= 1 - 1e-12


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.integers(3, 8), st.integers(1, 40))
def test_dense_and_lanczos_agree(seed, N, T):
    sc, real, _, _ = random_drops(seed, N, T)
    mu = 0.9 * own_nonneg_bound(sc)
    d, lz = (certify(real, sc, mu, np.ones(3), np.ones(3), method=m) for m in ("dense", "lanczos"))
    assert lz.method == "lanczos"
    assert lz.phi_norm == pytest.approx(d.phi_norm, rel=METHODS_RTOL)
    assert lz.log10_per_step == pytest.approx(d.log10_per_step, abs=METHODS_RTOL / math.log(10) * T)


@pytest.mark.parametrize("N", [60, DENSE_MAX_N + 50])
def test_dense_and_lanczos_agree_beyond_a_full_krylov_space(N):
    """N > eigsh's default 20 Lanczos vectors: the iteration really iterates; beyond DENSE_MAX_N
    the automatic choice is Lanczos."""
    sc, real, _, _ = random_drops(7, N, 12, share=0.3)
    mu = own_nonneg_bound(sc)
    auto = certify(real, sc, mu, np.ones(3), np.ones(3), per_step=False)
    dense = certify(real, sc, mu, np.ones(3), np.ones(3), method="dense", per_step=False)
    assert auto.method == ("dense" if N <= DENSE_MAX_N else "lanczos")
    lz = certify(real, sc, mu, np.ones(3), np.ones(3), method="lanczos", per_step=False)
    assert lz.phi_norm == pytest.approx(dense.phi_norm, rel=METHODS_RTOL)
    assert auto.log10_per_step is None and auto.per_step_bound is None


@pytest.mark.parametrize("method", ["dense", "lanczos"])
def test_closed_form_on_a_long_run_below_the_float_range(method):
    """Followers that hear only the leader: H(k) = diag(kept leader links), so Phi(T) =
    diag((1 - mu)^{c_i}) with c_i the steps link 0 -> i was kept; at T = 4000, mu = 0.5 that is
    ~1e-600, below the float range, and the log must still be exact."""
    sc = make_scenario(3, [([], [1, 2, 3])])
    T, mu = 4000, 0.5
    p = parse_faults([{"kind": "bernoulli", "links": "all", "p": 0.3}], "p.toml", sc)
    real = realize(p, sc, np.zeros(T, np.int64), seed=2)
    kept = np.array([T - np.sum(real.drops[:, 2] == i) for i in (1, 2, 3)])
    b = certify(real, sc, mu, np.ones(3), np.ones(3), method=method)
    assert b.log10_phi_norm == pytest.approx(kept.min() * math.log10(1 - mu), rel=EXACT_RTOL)
    assert b.phi_norm == 0.0 and b.bound == 0.0  # honest about the float range: the log carries it
    # ||M_k||_2 = max_i |1 - mu H(k)_ii|: 1 - mu when every link is kept, else 1
    whole = T - len(np.unique(real.drops[:, 0]))
    assert b.log10_per_step == pytest.approx(whole * math.log10(1 - mu), rel=EXACT_RTOL)


def observer_run(sc: Scenario, real: FaultRealization, mu: float, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x0(k), w(k)) for k = 0..T, by the paper's observer written out follower by follower, under
    the realization's effective graphs, delays (w_j(k - d)) and absences (state held):
    w_i(k+1) = A0 [(1 - mu (sum_j a_ij(k) + b_i(k))) w_i(k) + mu sum_j a_ij(k) w_j(k - d_ij)]."""
    A0, T = np.asarray(sc.leader.A), real.T
    X0 = [np.asarray(x0, dtype=float)]
    W = [np.zeros((sc.N, len(x0)))]
    for k in range(T):
        links = real.links[real.sigma[k]][real.kept(k)].tolist()
        delay = {(j, i): d for j, i, d in real.delayed(k).tolist()}
        absent = set(real.absent_at(k).tolist())
        nxt = W[k].copy()
        for i in sc.ids:
            if i in absent:
                continue
            heard = [(j, k - delay.get((j, i), 0)) for j, r in links if r == i]
            acc = (1 - mu * len(heard)) * W[k][i - 1]
            for j, when in heard:
                acc = acc + mu * (X0[when] if j == 0 else W[when][j - 1])
            nxt[i - 1] = A0 @ acc
        W.append(nxt)
        X0.append(A0 @ X0[k])
    return np.array(X0), np.array(W)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.integers(1, 5), st.floats(0.0, 1.0), st.floats(0.01, 1.0),
       st.integers(1, 16), st.booleans())
def test_positivity_under_random_plans_within_the_bound(seed, N, p, mu_frac, d, crash):
    rng = np.random.default_rng(seed)
    sc = random_scenario(rng, N)
    tables = [{"kind": "bernoulli", "links": "all", "p": p},
              {"kind": "delay", "links": "all", "d": d, "from": 5, "to": 25}]
    if crash:
        tables.append({"kind": "crash", "agent": int(rng.integers(1, N + 1)), "step": 3, "restart_after": 9})
    real = realize(parse_faults(tables, "p.toml", sc), sc, rng.integers(0, 2, 40), seed=seed)
    mu = mu_frac * own_nonneg_bound(sc)
    verdict = drop_positivity(sc, mu)
    assert verdict.holds and verdict.bound == own_nonneg_bound(sc)
    _, W = observer_run(sc, real, mu, rng.uniform(0.0, 5.0, 3))
    assert W.min() >= 0.0  # exact: every coefficient is a nonnegative number


def star() -> Scenario:
    """Follower 1 hears the leader and followers 2, 3, 4 (and they hear 1): (H)_11 = 4, bound 1/4."""
    return make_scenario(4, [(edges((1, 2), (1, 3), (1, 4)), [1])])


def test_above_the_bound_a_drop_pattern_makes_the_observer_negative():
    """The same check as above fails with mu above the bound: 1 first hears only the leader
    (w_1 -> x0) while 2, 3, 4 hear nothing (w = 0); then every link returns, and w_1(K+1) =
    A0 [(1 - 4 mu) w_1 + mu x0] ~ (1 - 3 mu) A0 x0 < 0 for mu = 0.45."""
    sc, K = star(), 60
    witness = parse_faults([{"kind": "drop", "links": [[2, 1], [3, 1], [4, 1]], "both": True, "to": K}], "p.toml", sc)
    real = realize(witness, sc, np.zeros(K + 1, np.int64))
    x0 = np.array([1.0, 2.0, 3.0])
    verdict = drop_positivity(sc, 0.45)
    assert not verdict.holds and verdict.bound == 0.25 and verdict.follower == 1 and verdict.graph == "G1"
    H = own_h(4, real.links[0][real.kept(K)])
    assert (np.eye(4) - 0.45 * H).min() < 0  # the coefficient 1 - mu (H)_11
    _, W = observer_run(sc, real, 0.45, x0)
    assert W[K + 1, 0].min() < -0.3 * x0.min()
    _, W = observer_run(sc, real, verdict.bound, x0)  # at the bound the same pattern stays >= 0
    assert W.min() >= 0.0


def test_delays_and_absences_are_not_certified_but_say_what_is():
    sc = star()
    sigma = np.zeros(30, np.int64)
    for tables, reason in (([{"kind": "delay", "links": "all", "d": 2}], "delays"),
                           ([{"kind": "crash", "agent": 2, "step": 4, "restart_after": 5}], "absent followers")):
        real = realize(parse_faults(tables, "p.toml", sc), sc, sigma)
        b = certify(real, sc, 0.2, np.ones(3), np.ones(3))
        assert isinstance(b, NotCertified) and b.reasons == (reason,)
        assert b.detail.startswith("not certified: " + reason) and "Still certified: positivity" in b.detail


@pytest.mark.parametrize("A0, crash", [(np.eye(3), True), (PAPER_A0, False)])
def test_the_simulated_observer_stays_within_the_bound(A0, crash):
    """The measured error of the observer itself (w~ = x0 - w, with rounding), drops only, or with
    a crash when A0 = I (a held state is then the drop of every link of the follower)."""
    rng = np.random.default_rng(3)
    sc = random_scenario(rng, 5, A0=A0)
    tables = [{"kind": "bernoulli", "links": "all", "p": 0.4}]
    if crash:
        tables.append({"kind": "crash", "agent": 2, "step": 10, "restart_after": 30})
    real = realize(parse_faults(tables, "p.toml", sc), sc, rng.integers(0, 2, 200), seed=1)
    assert real.has_absence == crash
    mu, x0 = own_nonneg_bound(sc), rng.uniform(0.0, 5.0, 3)
    X0, W = observer_run(sc, real, mu, x0)
    b = certify(real, sc, mu, np.ones(3), x0)
    measured = observer_error_norm(X0[-1] - W[-1], np.ones(3))
    assert isinstance(b, ErrorBound) and within_bound(measured, b)
    assert measured >= 0.5 * b.bound  # the bound is tight, not merely true (FAULTS-THEORY.md: within a few %)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.integers(1, 6), st.integers(1, 60), st.sampled_from([10 ** 6, 40]))
def test_batched_product_equals_the_step_by_step_one(seed, N, T, floats):
    """The batched tree product (small N) against one sparse step at a time, over random drops and
    a crash, in one block or in blocks of a few steps (BATCH_FLOATS lowered)."""
    import poscon.shared.theory.bounds as bounds

    sc, real, _, rng = random_drops(seed, N, T)
    arrays = dict(real.arrays())
    i, a = int(rng.integers(1, N + 1)), int(rng.integers(0, T))
    arrays["fault_absent"] = np.array([[i, a, min(T, a + int(rng.integers(1, 10)))]])
    keep = ~np.isin(arrays["fault_drops"][:, 1], [i]) & ~np.isin(arrays["fault_drops"][:, 2], [i])
    arrays["fault_drops"] = arrays["fault_drops"][keep]  # as recorded: no drop rows for an absent follower
    real = realization_from_arrays(arrays, sc, real.sigma)
    f = bounds._Factors(real, sc, float(rng.uniform(0.1, 1.0)) * own_nonneg_bound(sc))
    saved, bounds.BATCH_FLOATS = bounds.BATCH_FLOATS, floats
    try:
        log_phi, log_ps = bounds._log_norms_batched(f, per_step=True)
    finally:
        bounds.BATCH_FLOATS = saved
    want = bounds._log_norm_dense(f, range(T))
    want_ps = sum(bounds._log_norm_dense(f, range(k, k + 1)) for k in range(T))
    assert log_phi == pytest.approx(want, rel=EXACT_RTOL, abs=1e-9) or log_phi == want == -math.inf
    assert log_ps == pytest.approx(want_ps, rel=EXACT_RTOL, abs=1e-9) or log_ps == want_ps == -math.inf
    assert bounds._log_norms_batched(f, per_step=False)[1] is None
