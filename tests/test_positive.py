"""Exact positive stabilization / detection: closed forms, the paper's followers, LP properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from poscon.shared.theory.positive import best_spectral_radius, gain_with_bound, nonpositive_is_wlog, snap_gain
from poscon.shared.theory.tolerances import BISECT_TOL, NONNEG_TOL, SCHUR_MARGIN, is_nonneg, spectral_radius

RHO_TOL = 10 * BISECT_TOL
"""Agreement of two rho_best computations (each within BISECT_TOL of the infimum)."""

A12 = np.array([[0.1, 0.2, 0.3], [0.1, 0.3, 0.2], [0.1, 0.3, 0.1]])
B12 = np.array([[1.0], [1.0], [2.0]])
C12 = np.array([[1.0, 0.0, 2.0]])
A34 = np.array([[0.0, 1.0], [1.0, 0.0]])
B34 = np.array([[1.0], [2.0]])
C34 = np.array([[1.0, 0.0]])


@pytest.mark.parametrize("a,b", [(0.5, 1.0), (2.0, 3.0), (0.0, 1.0), (1.7, -2.0)])
def test_scalar_closed_form_deadbeat(a, b):
    """n = m = 1, b != 0: K = -a/b gives A + BK = 0, so rho_best = 0."""
    r = best_spectral_radius(np.array([[a]]), np.array([[b]]))
    assert r.rho <= RHO_TOL and r.stabilizable
    assert abs(a + b * r.K[0, 0]) <= RHO_TOL


@pytest.mark.parametrize("a", [0.3, 1.0, 1.5])
def test_scalar_without_input_is_its_own_radius(a):
    r = best_spectral_radius(np.array([[a]]), np.array([[0.0]]))
    assert abs(r.rho - a) <= RHO_TOL and r.stabilizable == (a < 1 - SCHUR_MARGIN)


def test_no_nonnegative_closed_loop_at_all():
    r = best_spectral_radius(np.array([[-1.0]]), np.array([[0.0]]))
    assert r.rho == np.inf and r.K is None and not r.stabilizable


def test_paper_followers_3_4_are_not_positively_stabilizable():
    """A + BK >= 0 forces K >= 0, hence A + BK >= A and rho >= rho(A) = 1: best rho is exactly 1."""
    r = best_spectral_radius(A34, B34)
    assert abs(r.rho - 1.0) <= RHO_TOL and r.lower >= 1.0 - RHO_TOL and not r.stabilizable


def test_paper_followers_3_4_are_positively_detectable_with_the_published_K3():
    r = best_spectral_radius(A34.T, C34.T, sign=-1)
    assert r.rho <= RHO_TOL
    K3 = -r.K.T
    assert np.allclose(K3, [[0.0], [1.0]])
    F = A34 - K3 @ C34
    assert is_nonneg(F) and spectral_radius(F) <= RHO_TOL


def test_paper_followers_1_2():
    r = best_spectral_radius(A12, B12)
    M = A12 + B12 @ r.K
    assert is_nonneg(M) and abs(spectral_radius(M) - r.rho) < 1e-12 and r.rho < 0.2
    d = best_spectral_radius(A12.T, C12.T)
    assert d.stabilizable


@st.composite
def positive_pairs(draw, m_max=1):
    n = draw(st.integers(1, 3))
    m = draw(st.integers(1, m_max))
    # entries 0 or >= 1e-3: an entry of 1e-90 makes the LP ill-posed, not more interesting
    A = draw(arrays(float, (n, n), elements=st.one_of(st.just(0.0), st.floats(1e-3, 1.5))))
    B = draw(arrays(float, (n, m), elements=st.one_of(st.just(0.0), st.floats(1e-3, 2.0))))
    return A, B


@settings(max_examples=25, deadline=None)
@given(positive_pairs())
def test_nonpositive_gain_is_without_loss_for_single_input(pair):
    """A, B >= 0, m = 1: min(K, 0) keeps A + BK >= 0 and lowers it, so K <= 0 loses nothing."""
    A, B = pair
    assert nonpositive_is_wlog(A, B)
    free, neg = best_spectral_radius(A, B, 0), best_spectral_radius(A, B, -1)
    assert abs(free.rho - neg.rho) <= RHO_TOL
    assert np.all(neg.K <= 0)
    Kc = np.minimum(free.K, 0.0)
    Mc = A + B @ Kc
    assert is_nonneg(Mc) and spectral_radius(Mc) <= free.rho + RHO_TOL


@settings(max_examples=25, deadline=None)
@given(positive_pairs(m_max=2), st.lists(st.floats(-2, 2), min_size=6, max_size=6))
def test_no_sampled_gain_beats_the_lp(pair, ks):
    """Every K with A + BK >= 0 has rho(A + BK) >= the LP's infeasibility bound (Collatz-Wielandt)."""
    A, B = pair
    r = best_spectral_radius(A, B)
    n, m = B.shape
    K = np.array(ks[: n * m]).reshape(m, n) if len(ks) >= n * m else np.zeros((m, n))
    K = snap_gain(A, B, K)  # push a single-input K onto its nonnegativity bounds
    M = A + B @ K
    assume(np.all(M >= 0))
    assert spectral_radius(M) >= r.lower - RHO_TOL


@settings(max_examples=20, deadline=None)
@given(positive_pairs(m_max=2))
def test_best_gain_is_verified(pair):
    A, B = pair
    r = best_spectral_radius(A, B, -1)
    M = A + B @ r.K
    assert is_nonneg(M) and np.all(r.K <= NONNEG_TOL)
    assert abs(spectral_radius(M) - r.rho) < 1e-9 and r.lower <= r.rho + 1e-12


def test_gain_with_bound_respects_the_bound():
    r = best_spectral_radius(A12, B12, -1)
    target = r.rho + 0.1 * (1 - r.rho)
    K = gain_with_bound(A12, B12, target, -1)
    M = A12 + B12 @ K
    assert is_nonneg(M) and spectral_radius(M) <= target + 1e-9 and np.all(K <= 0)
    assert gain_with_bound(A34, B34, 0.9, -1) is None
