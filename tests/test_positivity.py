"""Theorems 1 and 2 as invariants: where every hypothesis holds, poscon's runs stay positive,
converge, and the common quadratic Lyapunov function never increases."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from poscon.shared.theory.design import resolve_design
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.summary import LYAPUNOV_RTOL, lyapunov_values, summarize
from poscon.shared.model.load import load_scenario
from poscon.shared.sim.simulator import simulate


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10**6), st.integers(1, 12), st.sampled_from(["state", "output"]))
def test_admissible_scenarios_stay_positive(seed, N, controller):
    sc = generate_scenario(N, seed=seed, controller=controller, steps=120)
    design = resolve_design(sc)
    traj = simulate(sc, design)
    s = summarize(traj)
    assert s["positivity_ok"], s["followers"]
    assert s["observer_positivity_ok"]
    for f in traj.followers.values():
        assert f.x.min() >= -POSITIVITY_TOL and f.w.min() >= -POSITIVITY_TOL


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["state", "output"]))
def test_paper_repaired_is_positive_and_converges_for_every_seed(seed, controller):
    sc = load_scenario("paper-repaired").with_changes(controller=controller)
    design = resolve_design(sc)
    s = summarize(simulate(sc, design, seed=seed))  # the scenario's own horizon
    assert s["positivity_ok"], s["followers"]
    assert s["converged"], s["max_final_abs_error"]
    assert s["lyapunov_monotone"]


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10**6), st.integers(2, 8))
def test_lyapunov_function_never_increases(seed, N):
    sc = generate_scenario(N, seed=seed, steps=150)
    design = resolve_design(sc)
    V = lyapunov_values(simulate(sc, design), np.diag(design.P0))
    assert np.all(np.diff(V) <= LYAPUNOV_RTOL * max(1.0, V[0]))
    assert V[-1] < V[0] or V[0] == 0
