"""The paper's Algorithm 1 read as (a') + (b): closed forms, the paper's followers, LP vs LMI."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from poscon.shared.theory.lmi import algorithm1_gain, gain_from_q, lmi_t
from poscon.shared.theory.positive import best_spectral_radius
from poscon.shared.theory.tolerances import BISECT_TOL, LMI_MARGIN, SCHUR_MARGIN, is_nonneg, spectral_radius

RHO_TOL = 10 * BISECT_TOL


@pytest.mark.parametrize("a,b", [(0.5, 1.0), (1.5, 2.0), (0.0, 3.0)])
def test_scalar_closed_form(a, b):
    """n = 1: K1 = -(b s a)/(b s b) = -a/b whatever q, and A + BK1 = 0."""
    r = algorithm1_gain(np.array([[a]]), np.array([[b]]))
    assert r.ok and abs(r.K[0, 0] + a / b) < 1e-12 and r.rho == 0.0


def test_paper_follower_5_gives_the_published_gain():
    r = algorithm1_gain(np.array([[0.5]]), np.array([[1.0]]))
    assert r.ok and r.K[0, 0] == pytest.approx(-0.5)


def test_published_K1_of_followers_1_2_is_algorithm1_with_Q_equal_I():
    """K1 = -(B^T B)^-1 B^T A = -[0.0667, 0.1833, 0.1167]: the paper used Q = I, where (a') fails."""
    A = np.array([[0.1, 0.2, 0.3], [0.1, 0.3, 0.2], [0.1, 0.3, 0.1]])
    b = np.array([1.0, 1.0, 2.0])
    K = gain_from_q(A, b, np.ones(3))
    assert np.allclose(np.round(K, 4), [[-0.0667, -0.1833, -0.1167]])
    assert (A + np.outer(b, K)).min() < 0
    r = algorithm1_gain(A, b[:, None])
    assert not r.ok and "(a')" in r.reason and r.t < 0  # only reachable as Q becomes singular


def test_paper_followers_3_4_fail_as_the_lp_says():
    A, B = np.array([[0.0, 1.0], [1.0, 0.0]]), np.array([[1.0], [2.0]])
    assert not best_spectral_radius(A, B).stabilizable
    assert not algorithm1_gain(A, B).ok
    d = algorithm1_gain(A.T, np.array([[1.0], [0.0]]))  # their observer part: K3 = [0, 1]^T
    assert d.ok and np.allclose(-d.K.T, [[0.0], [1.0]])


def test_multi_input_is_refused():
    assert not algorithm1_gain(np.eye(2) * 0.5, np.eye(2)).ok


@st.composite
def positive_pairs(draw):
    n = draw(st.integers(1, 3))
    entry = st.one_of(st.just(0.0), st.floats(1e-3, 1.5))
    A = draw(arrays(float, (n, n), elements=entry))
    B = draw(arrays(float, (n, 1), elements=st.one_of(st.just(0.0), st.floats(1e-3, 2.0))))
    return A, B


@settings(max_examples=20, deadline=None)
@given(positive_pairs())
def test_lp_vs_lmi(pair):
    """LMI success => a nonnegative Schur closed loop, K1 <= 0, (b) holds, and LP rho_best <= its rho;
    LP 'not stabilizable' => LMI fails."""
    A, B = pair
    lp = best_spectral_radius(A, B)
    r = algorithm1_gain(A, B)
    if r.ok:
        M = A + B @ r.K
        assert is_nonneg(M) and np.all(r.K <= 1e-12)
        assert spectral_radius(M) < 1 - SCHUR_MARGIN and abs(spectral_radius(M) - r.rho) < 1e-12
        assert lmi_t(A, B[:, 0] / np.abs(B).max(), r.q) <= -LMI_MARGIN  # (b), with B normalised
        assert lp.rho <= r.rho + RHO_TOL
    if not lp.stabilizable:
        assert not r.ok
