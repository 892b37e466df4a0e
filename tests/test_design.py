"""Certified design: every designed gain passes every gains.* check; impossibility names the number."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from poscon.shared.theory.design import ModelCache, design_scenario, resolve_design, verify_gains
from poscon.shared.errors import DesignError
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.model.load import load_scenario
from poscon.shared.model.scenario import Follower
from poscon.shared.theory.tolerances import REGULATOR_TOL, SCHUR_MARGIN, is_nonneg, spectral_radius


def _all_verified(sc, d):
    for f in sc.followers:
        g = d.for_follower(f.id)
        assert verify_gains(f, g, sc.leader.A, sc.leader.C, observer=sc.controller == "output") == [], f.id
        assert np.allclose(g.K2, g.U - g.K1 @ g.X, atol=1e-14)


def test_paper_repaired_lp():
    sc = load_scenario("paper-repaired")
    d = design_scenario(sc)
    assert d.mu == 0.165 and d.method == "lp"
    _all_verified(sc, d)
    assert {g.source for g in d.followers.values()} == {"designed"}


def test_paper_is_not_designable_and_says_why():
    with pytest.raises(DesignError) as e:
        design_scenario(load_scenario("paper"))
    assert e.value.agent == 3 and e.value.value == pytest.approx(1.0, abs=1e-6)
    assert "positively stabilizable" in str(e.value) and "follower 3" in str(e.value)


def test_paper_lmi_fails_on_follower_1_with_a_number():
    with pytest.raises(DesignError) as e:
        design_scenario(load_scenario("paper"), method="paper-lmi")
    assert e.value.agent == 1 and "(a')" in str(e.value) and e.value.value < 0


def test_resolve_design_keeps_the_published_gains(paper):
    d = resolve_design(paper)
    for f in paper.followers:
        g = d.for_follower(f.id)
        assert g.source == "given" and np.array_equal(g.K1, f.K1) and np.array_equal(g.K3, f.K3)
        A0 = paper.leader.A
        assert np.linalg.norm(f.A @ g.X + f.B @ g.U - g.X @ A0) <= REGULATOR_TOL
    assert d.mu == 0.3


def test_keep_given_with_only_K1_designs_K3():
    sc = load_scenario("paper-repaired")
    f1 = sc.follower(1)
    K1 = np.array([[-0.05, -0.15, -0.05]])
    fl = tuple(Follower(id=f.id, A=f.A, B=f.B, C=f.C, K1=K1 if f.id == 1 else None) for f in sc.followers)
    sc2 = sc.with_changes(followers=fl)
    d = design_scenario(sc2, keep_given=True)
    g = d.for_follower(1)
    assert g.source == "mixed" and np.array_equal(g.K1, K1)
    F = f1.A - g.K3 @ f1.C
    assert is_nonneg(F) and spectral_radius(F) < 1 - SCHUR_MARGIN and np.all(g.K3 >= 0)


def test_best_effort_when_not_strict(paper):
    sc = paper.with_changes(followers=tuple(Follower(id=f.id, A=f.A, B=f.B, C=f.C) for f in paper.followers))
    d = resolve_design(sc)
    g = d.for_follower(3)
    assert g.source == "best-effort"
    M = sc.follower(3).A + sc.follower(3).B @ g.K1
    assert is_nonneg(M) and spectral_radius(M) == pytest.approx(1.0, abs=1e-6)


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 12), st.sampled_from([(1,), (1, 2)]), st.sampled_from(["state", "output"]))
def test_random_scenarios_design_and_verify(seed, n, inputs, controller):
    sc = generate_scenario(n, seed=seed, inputs=inputs, controller=controller)
    d = design_scenario(sc)
    _all_verified(sc, d)
    assert 0 < d.mu <= 1 / (n + 1)


def test_paper_lmi_on_a_case_it_can_do():
    sc = load_scenario("paper-copositive")
    f1 = sc.follower(1)
    sc1 = sc.with_changes(followers=(f1, Follower(id=2, A=np.array([[0.5]]), B=np.array([[2.0]]), C=np.array([[1.0]]))))
    d_lmi = design_scenario(sc1, method="paper-lmi")
    d_lp = design_scenario(sc1)
    _all_verified(sc1, d_lmi)
    _all_verified(sc1, d_lp)


def test_ten_thousand_followers_cache_by_model():
    sc = generate_scenario(10_000, seed=11)
    cache = ModelCache(sc)
    t = time.perf_counter()
    d = design_scenario(sc, cache=cache)
    elapsed = time.perf_counter() - t
    assert len(d.followers) == 10_000
    assert len(cache._reg) <= 32  # one regulator solve per distinct model
    assert elapsed < 60  # measured ~1.5 s; generous for a loaded CI machine


@st.composite
def positive_models(draw):
    n = draw(st.integers(1, 3))
    m = draw(st.integers(1, 2))
    entry = st.one_of(st.just(0.0), st.floats(1e-3, 1.5))
    A = np.array(draw(st.lists(entry, min_size=n * n, max_size=n * n))).reshape(n, n)
    B = np.array(draw(st.lists(entry, min_size=n * m, max_size=n * m))).reshape(n, m)
    C = np.array(draw(st.lists(entry, min_size=n, max_size=n))).reshape(1, n)
    return Follower(id=1, A=A, B=B, C=C)


@settings(max_examples=25, deadline=None)
@given(positive_models())
def test_lp_gains_on_random_positive_systems(f):
    """Whenever rho_best < 1 the designed K1 (K3) is <= 0 (>= 0) with a nonnegative Schur closed loop
    no slower than rho_target; otherwise the design says so with rho_best."""
    sc = load_scenario("paper-copositive")  # any leader: K1/K3 do not depend on it
    cache = ModelCache(sc)
    for which, M_of in (("K1", lambda K: f.A + f.B @ K), ("K3", lambda K: f.A - K @ f.C)):
        g = cache.gain(f, which, "lp")
        if g.ok:
            M = M_of(g.K)
            r = spectral_radius(M)
            assert is_nonneg(M) and r < 1 - SCHUR_MARGIN and abs(r - g.rho) < 1e-12
            assert np.all(g.K <= 0) if which == "K1" else np.all(g.K >= 0)
            assert r <= g.best + 0.1 * (1 - g.best) + 1e-7
        else:
            assert g.value >= 1 - SCHUR_MARGIN and "needs < 1" in g.condition
