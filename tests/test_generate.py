"""Generated scenarios: deterministic, admissible by construction, fast at 10,000 followers."""

from __future__ import annotations

import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from poscon.shared.model.graphs import assumption2_sparse
from poscon.shared.theory.generate import VIOLATIONS, generate_scenario
from poscon.shared.theory.positive import best_spectral_radius
from poscon.shared.theory.regulator import solve_regulator
from poscon.shared.model.dump import dumps_scenario
from poscon.shared.model.load import loads_scenario
from poscon.shared.theory.stepsize import mu_bounds
from poscon.shared.theory.tolerances import spectral_radius


def test_deterministic():
    a, b = generate_scenario(30, seed=9), generate_scenario(30, seed=9)
    assert dumps_scenario(a) == dumps_scenario(b)
    assert dumps_scenario(a) != dumps_scenario(generate_scenario(30, seed=10))


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 40), st.integers(1, 3))
def test_every_hypothesis_holds_by_construction(seed, n, n_graphs):
    sc = generate_scenario(n, seed=seed, n_graphs=n_graphs)
    A0, C0 = sc.leader.A, sc.leader.C
    assert {f.n for f in sc.followers} <= {1, 2, 3, 4}
    for f in sc.followers:
        assert f.A.min() >= 0 and f.B.min() >= 0 and f.C.min() >= 0
        assert spectral_radius(f.A) < 1
        assert solve_regulator(f.A, f.B, f.C, A0, C0).holds
    for g in sc.graphs:
        assert assumption2_sparse(g, sc.ids).holds
    b = mu_bounds(sc)
    assert 0 < sc.mu < b.paper_bound and sc.mu <= b.nonnegativity_bound and b.lambda_min > 0


def test_mixed_sizes_and_few_models():
    sc = generate_scenario(500, seed=1, pool_size=8)
    assert {f.n for f in sc.followers} == {1, 2, 3, 4}
    assert len({(f.A.tobytes(), f.B.tobytes(), f.C.tobytes()) for f in sc.followers}) <= 8


def test_multi_input_models():
    sc = generate_scenario(20, seed=3, inputs=(2,))
    assert all(f.m == 2 for f in sc.followers)
    for f in sc.followers[:5]:
        assert best_spectral_radius(f.A, f.B, -1).stabilizable


def test_ten_thousand_is_fast():
    t = time.perf_counter()
    sc = generate_scenario(10_000, seed=5)
    elapsed = time.perf_counter() - t
    assert sc.N == 10_000 and elapsed < 30  # measured ~0.6 s
    assert all(assumption2_sparse(g, sc.ids).holds for g in sc.graphs)


@pytest.mark.parametrize("violate", VIOLATIONS)
def test_violations_round_trip(violate):
    sc = generate_scenario(5, seed=2, violate=violate)
    back = loads_scenario(dumps_scenario(sc), "v.toml")
    assert back.N == 5 and dumps_scenario(back) == dumps_scenario(sc)
