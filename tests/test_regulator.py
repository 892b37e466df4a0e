"""Regulator equations (Assumption 3): the paper's X_i, U_i, residuals, closed forms, the LP branch."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from poscon.shared.theory.generate import PAPER_A0, PAPER_C0, _model
from poscon.shared.theory.regulator import residual, solve_regulator
from poscon.shared.model.load import load_scenario
from poscon.shared.theory.tolerances import REGULATOR_TOL

PAPER_X12 = np.array([[0.2939, 0.2456, 0.1952], [0.2873, 0.2486, 0.1823], [0.3531, 0.3772, 0.1524]])
PAPER_U12 = np.array([[0.1011, 0.0078, 0.1439]])
PAPER_X34 = np.array([[1.0, 1.0, 0.5], [1.0, 0.5, 1.0]])
PAPER_U34 = np.zeros((1, 3))
PAPER_X5 = np.array([[1.0, 1.0, 0.5]])
PAPER_U5 = np.array([[0.5, 0.0, 0.75]])


@pytest.mark.parametrize("fid,X,U", [(1, PAPER_X12, PAPER_U12), (2, PAPER_X12, PAPER_U12), (3, PAPER_X34, PAPER_U34),
                                     (4, PAPER_X34, PAPER_U34), (5, PAPER_X5, PAPER_U5)])
def test_paper_solutions_to_4_decimals(fid, X, U):
    sc = load_scenario("paper")
    f = sc.follower(fid)
    r = solve_regulator(f.A, f.B, f.C, sc.leader.A, sc.leader.C)
    assert r.holds and r.unique
    assert np.array_equal(np.round(r.X, 4), X) and np.array_equal(np.round(r.U, 4) + 0.0, U)
    assert r.residual <= REGULATOR_TOL


@pytest.mark.parametrize("a,b,c,lam,c0", [(0.5, 1.0, 1.0, 1.0, 1.0), (0.2, 2.0, 0.5, 0.8, 3.0), (0.0, 1.0, 2.0, 1.0, 1.0)])
def test_scalar_closed_form(a, b, c, lam, c0):
    """n = n0 = 1: C X = C0 gives X = c0 / c, then U = (lam - a) X / b."""
    r = solve_regulator(np.array([[a]]), np.array([[b]]), np.array([[c]]), np.array([[lam]]), np.array([[c0]]))
    X = c0 / c
    assert r.holds and abs(r.X[0, 0] - X) < 1e-12 and abs(r.U[0, 0] - (lam - a) * X / b) < 1e-12


def test_unique_but_negative():
    r = solve_regulator(np.array([[0.9]]), np.array([[1.0]]), np.array([[1.0]]), PAPER_A0, PAPER_C0)
    assert r.solvable and r.unique and not r.nonnegative and not r.holds
    assert r.U.min() < 0 and "negative" in r.detail


def test_unsolvable():
    r = solve_regulator(np.array([[0.5]]), np.array([[1.0]]), np.array([[0.0]]), PAPER_A0, PAPER_C0)
    assert not r.solvable and not r.holds and r.residual > 0.1


def test_non_unique_uses_the_lp():
    """Two inputs with the same column: U is a 1-parameter family; the LP picks a nonnegative one."""
    A = np.array([[0.5]])
    B = np.array([[1.0, 1.0]])
    r = solve_regulator(A, B, np.array([[1.0]]), PAPER_A0, PAPER_C0)
    assert r.holds and not r.unique
    assert np.all(r.X >= 0) and np.all(r.U >= 0)
    assert residual(A, B, np.array([[1.0]]), PAPER_A0, PAPER_C0, r.X, r.U) <= REGULATOR_TOL


def test_non_unique_where_least_norm_is_negative():
    """A family whose least-norm member has a negative entry, but which contains a nonnegative one."""
    A = np.array([[0.9]])
    B = np.array([[1.0, -1.0]])
    C = np.array([[1.0]])
    r = solve_regulator(A, B, C, PAPER_A0, PAPER_C0)
    assert r.holds and not r.unique and r.U.min() >= 0
    assert residual(A, B, C, PAPER_A0, PAPER_C0, r.X, r.U) <= REGULATOR_TOL


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 4), st.integers(1, 2))
def test_generated_models_satisfy_assumption3(seed, n, m):
    A, B, C = _model(np.random.default_rng(seed), n, m, PAPER_A0, PAPER_C0)
    r = solve_regulator(A, B, C, PAPER_A0, PAPER_C0)
    assert r.holds
    assert residual(A, B, C, PAPER_A0, PAPER_C0, r.X, r.U) <= REGULATOR_TOL * 10
