"""Assumption 1 (diagonal P0) and the common quadratic Lyapunov function's exact decrease factor."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from poscon.shared.theory.generate import generate_scenario
from poscon.shared.model.graphs import h_matrix
from poscon.shared.theory.lyapunov import assumption1, common_quadratic
from poscon.shared.model.load import load_scenario
from poscon.shared.model.scenario import Leader
from poscon.shared.theory.stepsize import mu_bounds
from poscon.shared.theory.tolerances import LYAP_TOL

NORM_TOL = 1e-10
"""Agreement of the Kronecker-factored norm and the dense spectral norm."""


def test_paper_leader_identity():
    r = assumption1(load_scenario("paper").leader.A)
    assert r.holds and r.method == "identity" and np.array_equal(r.P0, np.ones(3)) and abs(r.value) <= LYAP_TOL


def test_needs_a_non_identity_diagonal_P0():
    A0 = np.array([[0.5, 2.0], [0.0, 0.5]])
    assert np.linalg.eigvalsh(A0.T @ A0 - np.eye(2)).max() > 0  # P0 = I fails
    r = assumption1(A0)
    assert r.holds and r.method == "sdp" and r.P0.min() == pytest.approx(1.0)
    P = np.diag(r.P0)
    assert np.linalg.eigvalsh(A0.T @ P @ A0 - P).max() <= LYAP_TOL * r.P0.max()


def test_unstable_leader_fails():
    r = assumption1(np.array([[1.1]]))
    assert not r.holds and r.value > 0


def _dense_factor(sc, mu, P0):
    s = np.sqrt(P0)
    S = np.kron(np.eye(sc.N), np.diag(s))
    Si = np.kron(np.eye(sc.N), np.diag(1 / s))
    out = 0.0
    for g in sc.graphs:
        M = np.kron(np.eye(sc.N) - mu * h_matrix(g, sc.ids), sc.leader.A)
        out = max(out, np.linalg.norm(S @ M @ Si, 2) ** 2)
    return out


@pytest.mark.parametrize("name,mu", [("paper", 0.3), ("paper", 0.15), ("paper-copositive", 0.5)])
def test_quadratic_factor_matches_dense_and_paper_bound(name, mu):
    sc = load_scenario(name)
    b = mu_bounds(sc)
    P0 = assumption1(sc.leader.A).P0
    q = common_quadratic(sc, mu, P0, b)
    assert abs(q.factor - _dense_factor(sc, mu, P0)) <= NORM_TOL
    assert q.factor <= q.paper_bound + NORM_TOL and q.factor < 1


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 500), st.floats(0.1, 1.0))
def test_quadratic_factor_with_a_non_identity_P0(seed, frac):
    """A leader needing P0 != I: the factored norm equals the dense one and is <= max|1 - mu lambda|^2."""
    sc = generate_scenario(5, seed=seed, sizes=(1,))
    A0 = np.array([[0.5, 2.0], [0.0, 0.5]])
    sc = sc.with_changes(leader=Leader(A=A0, C=np.array([[1.0, 0.0]])))
    b = mu_bounds(sc)
    P0 = assumption1(A0).P0
    mu = frac * b.nonnegativity_bound
    q = common_quadratic(sc, mu, P0, b)
    assert abs(q.factor - _dense_factor(sc, mu, P0)) <= NORM_TOL * max(1, q.factor)
    assert q.factor <= q.paper_bound + NORM_TOL
