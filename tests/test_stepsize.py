"""mu bounds: exact nonnegativity bound, 2/lambda_bar, the auto choice, sparse vs dense spectra."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from poscon.shared.theory.generate import generate_scenario
from poscon.shared.model.graphs import h_matrix
from poscon.shared.model.load import load_scenario
from poscon.shared.theory.stepsize import auto_mu, contraction_factor, graph_spectrum, mu_bounds
from poscon.shared.theory.tolerances import EIGSH_MIN_N

EIG_TOL = 1e-7
"""Agreement of eigsh and dense eigvalsh (EIG_REL_TOL 1e-8, relative)."""


def test_paper_bounds():
    sc = load_scenario("paper")
    b = mu_bounds(sc)
    assert b.paper_bound == pytest.approx(1 / 6)
    assert b.nonnegativity_bound == pytest.approx(1 / 3)  # max (H_p)_ii = 3 (follower 5 in G1, 3 in G2)
    ev = [np.linalg.eigvalsh(h_matrix(g, sc.ids)) for g in sc.graphs]
    lam_hi = max(e[-1] for e in ev)
    lam_lo = min(e[0] for e in ev)
    assert b.convergence_bound == pytest.approx(2 / lam_hi)
    assert b.auto == pytest.approx(min(2 / (lam_lo + lam_hi), 1 / 3))
    # mu = 0.3 violates the paper's own bound 1/6 but satisfies the exact one
    assert 0.3 > b.paper_bound and 0.3 <= b.nonnegativity_bound


def test_nonnegativity_bound_is_exact():
    sc = load_scenario("paper")
    nb = mu_bounds(sc).nonnegativity_bound
    Hs = [h_matrix(g, sc.ids) for g in sc.graphs]
    assert all(np.all(np.eye(sc.N) - nb * H >= 0) for H in Hs)
    assert any(np.any(np.eye(sc.N) - nb * (1 + 1e-9) * H < 0) for H in Hs)


@pytest.mark.parametrize("name", ["paper", "paper-copositive", "paper-repaired"])
def test_auto_minimises_the_contraction(name):
    sc = load_scenario(name)
    b = mu_bounds(sc)
    best = contraction_factor(b.auto, b.lambda_min, b.lambda_max)
    grid = np.linspace(1e-4, b.nonnegativity_bound, 2001)
    # brute force over every eigenvalue of every graph
    lams = np.concatenate([np.linalg.eigvalsh(h_matrix(g, sc.ids)) for g in sc.graphs])
    brute = np.array([np.max(np.abs(1 - m * lams)) for m in grid])
    assert best <= brute.min() + 1e-12
    assert abs(np.max(np.abs(1 - b.auto * lams)) - best) < 1e-12
    assert auto_mu(sc) == b.auto <= b.nonnegativity_bound


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 1000), st.integers(2, 12), st.floats(0.0, 1.0))
def test_observer_matrix_nonnegative_for_every_admissible_mu(seed, n, frac):
    """(I - mu H_p) (x) A0 >= 0 for every mu in (0, nonnegativity bound], every graph."""
    sc = generate_scenario(n, seed=seed, sizes=(1, 2))
    b = mu_bounds(sc)
    mu = max(frac, 1e-6) * b.nonnegativity_bound
    for g in sc.graphs:
        M = np.kron(np.eye(sc.N) - mu * h_matrix(g, sc.ids), sc.leader.A)
        assert M.min() >= 0


def test_sparse_eigsh_matches_dense():
    sc = generate_scenario(EIGSH_MIN_N + 50, seed=1, sizes=(1,))
    for g in sc.graphs:
        s = graph_spectrum(g, sc.ids)
        ev = np.linalg.eigvalsh(h_matrix(g, sc.ids))
        assert abs(s.lambda_min - ev[0]) <= EIG_TOL * ev[-1] and abs(s.lambda_max - ev[-1]) <= EIG_TOL * ev[-1]


def test_ten_thousand_followers():
    sc = generate_scenario(10_000, seed=2, sizes=(1,), pool_size=4)
    b = mu_bounds(sc)
    assert 0 < b.lambda_min < b.lambda_max and b.auto <= b.nonnegativity_bound
