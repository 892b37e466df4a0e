"""Common linear copositive Lyapunov functions: LP vs the column-selection test, Farkas certificates,
and what is actually true about the paper's Section 4.1 example."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from poscon.shared.theory.copositive import column_selection_test, common_linear_copositive, observer_modes
from poscon.shared.model.load import load_scenario
from poscon.shared.theory.tolerances import COPOSITIVE_TOL, spectral_radius

H1 = np.array([[2.0, -1.0], [-1.0, 1.0]])
H2 = np.array([[1.0, -1.0], [-1.0, 2.0]])
BOUNDARY = 1e-3
"""Cases whose worst column-selected spectral radius is within this of 1 are skipped: there the
strict LP and the strict Schur test are decided by rounding, not by mathematics."""


def _certificate_ok(mats, res) -> None:
    n = mats[0].shape[0]
    xs = res.certificate
    assert all(np.all(x >= 0) for x in xs)
    assert abs(sum(x.sum() for x in xs) - 1) < 1e-9
    s = sum((M - np.eye(n)) @ x for M, x in zip(mats, xs))
    assert s.min() >= -COPOSITIVE_TOL


def test_section_4_1_no_cclf_for_any_mu():
    """The true system matrices are I - mu H_p, so M_p - I = -mu H_p; x_1 = e_2, x_2 = e_1 gives
    sum_p (M_p - I) x_p = -mu (H_1 e_2 + H_2 e_1) = 0: a certificate for every mu > 0."""
    for mu in (0.05, 0.2, 0.5):
        mats = [np.eye(2) - mu * H1, np.eye(2) - mu * H2]
        res = common_linear_copositive(mats)
        assert not res.exists
        _certificate_ok(mats, res)
        assert np.allclose(H1 @ [0, 1] + H2 @ [1, 0], 0)
        ok, worst, sel = column_selection_test(mats)
        assert not ok and abs(worst - 1) < 1e-12  # [M_2 e_1 | M_1 e_2] has eigenvalue exactly 1


def test_the_papers_own_computation_uses_H_p_minus_I():
    """The paper sums columns 1 and 4 of [H_1 - I | H_2 - I]: (H_1 - I) e_1 + (H_2 - I) e_2 = 0.
    That is a certificate for x+ = H_p x, not for the observer (I - mu H_p); the conclusion still
    holds, by the different certificate of the test above."""
    G = np.hstack([H1 - np.eye(2), H2 - np.eye(2)])
    assert np.allclose(G[:, 0] + G[:, 3], 0)
    assert not np.allclose(-(H1 @ [1, 0]) - (H2 @ [0, 1]), 0)  # the same columns of -mu H_p do not cancel


def test_paper_copositive_scenario_and_observer_modes():
    sc = load_scenario("paper-copositive")
    mats = observer_modes(sc, 0.3)
    dense = [M.toarray() for M in mats]
    assert np.allclose(dense[0], np.eye(2) - 0.3 * H1) and np.allclose(dense[1], np.eye(2) - 0.3 * H2)
    res = common_linear_copositive(mats)
    assert not res.exists
    _certificate_ok(dense, res)


def test_single_schur_matrix_has_one():
    M = np.array([[0.5, 0.2], [0.1, 0.3]])
    res = common_linear_copositive([M])
    assert res.exists and np.all(M.T @ res.v < res.v) and res.factor < 1


@st.composite
def families(draw):
    n = draw(st.integers(1, 3))
    P = draw(st.integers(1, 3))
    scale = draw(st.floats(0.3, 1.5))
    mats = [draw(arrays(float, (n, n), elements=st.floats(0, 1, allow_subnormal=False))) for _ in range(P)]
    mats = [M * scale / max(1e-9, max(spectral_radius(M), 0.2)) for M in mats]
    return mats


@settings(max_examples=60, deadline=None)
@given(families())
def test_lp_agrees_with_column_selection(mats):
    ok, worst, _ = column_selection_test(mats)
    assume(abs(worst - 1) > BOUNDARY)
    res = common_linear_copositive(mats)
    assert res.exists == ok
    if res.exists:
        assert all(np.all(M.T @ res.v < res.v) for M in mats)
    else:
        _certificate_ok(mats, res)
