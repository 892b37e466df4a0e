"""theory.fault_checks: what ``check --faults`` says before a run, the ``"faults"`` object of a
faulty run's summary, and the acceptance claim of issue 11: every simulated faulty run's measured
observer error is within its certified bound (over random plans of every drop kind)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from poscon.shared.errors import ScenarioError
from poscon.shared.model.fault_realization import realize
from poscon.shared.model.faults import parse_faults
from poscon.shared.model.load import load_scenario
from poscon.shared.model.seeded import initial_states, switching_signal
from poscon.shared.record.summary import format_summary, summarize
from poscon.shared.sim.simulator import simulate
from poscon.shared.theory.bounds import (BOUND_RTOL, ErrorBound, NotCertified, certify, observer_error_norm,
                                         within_bound)
from poscon.shared.theory.fault_checks import default_P0, fault_checks, fault_summary

from .conftest import hand_design
from .test_bounds import own_nonneg_bound, random_scenario, star
from .test_simulator_faults import random_tables


def plan_of(sc, *tables):
    return parse_faults(list(tables), "plan.toml", sc)


def test_positivity_check_passes_within_the_bound_and_names_the_follower_above_it():
    sc = star()  # (H)_11 = 4: bound 1/4
    p = plan_of(sc, {"kind": "bernoulli", "links": "all", "p": 0.5})
    ok, _ = fault_checks(sc, 0.25, p)
    assert (ok.id, ok.passed, ok.required, ok.value, ok.agent, ok.graph) == ("faults.positivity", True, True, 0.25,
                                                                             None, None)
    bad, _ = fault_checks(sc, 0.3, p)
    assert (bad.passed, bad.value, bad.agent, bad.graph) == (False, 0.25, 1, "G1")
    assert "follower 1" in bad.detail and "(H_p)_ii = 4" in bad.detail and "1 - mu (H_p)_ii = -0.2" in bad.detail


def test_bound_check_is_the_certified_bound_of_the_plans_realization():
    sc = random_scenario(np.random.default_rng(2), 5)
    mu, T, seed = own_nonneg_bound(sc), 80, 4
    p = plan_of(sc, {"kind": "gilbert", "links": "all", "p_enter": 0.2, "p_exit": 0.4},
                {"kind": "freeze", "agent": 2, "step": 3, "seconds": 1.0})
    sigma = switching_signal(sc, T, seed)
    P0, x0 = np.array([1.0, 2.0, 1.5]), np.array([0.5, 1.0, 2.0])
    _, b = fault_checks(sc, mu, p, sigma, seed, P0, x0)
    want = certify(realize(p, sc, sigma, seed), sc, mu, P0, x0)
    assert isinstance(want, ErrorBound)
    assert (b.id, b.required, b.passed, b.value) == ("faults.bound", False, True, want.phi_norm)
    assert f"{want.bound:.3g}" in b.detail and f"{want.phi_norm:.3g}" in b.detail and "T = 80" in b.detail
    assert f"{want.per_step_bound:.3g}" in b.detail
    assert "freeze faults have no planned effect" in b.detail
    # the defaults: the scenario's signal and seed, Assumption 1's P0, the seeded x0(0)
    _, d = fault_checks(sc, mu, p)
    dflt = certify(realize(p, sc, switching_signal(sc), sc.seed), sc, mu, default_P0(sc), initial_states(sc)[0])
    assert d.value == dflt.phi_norm
    assert np.array_equal(default_P0(sc), np.ones(3))  # A0 a permutation: P0 = I satisfies Assumption 1


def test_delays_are_reported_not_certified():
    sc = star()
    _, b = fault_checks(sc, 0.2, plan_of(sc, {"kind": "delay", "links": "all", "d": 2, "from": 4}))
    assert not b.passed and b.value is None and not b.required
    assert "not certified: delays" in b.detail and "Still certified: positivity" in b.detail


def run_summary(sc, design, T, real, P0=None):
    traj = simulate(sc, design, T, faults=real)
    s = summarize(traj)
    s["faults"] = fault_summary(traj, sc, design.mu, P0)
    return traj, s


@pytest.mark.parametrize("kind", ["drop", "bernoulli", "gilbert"])
def test_measured_error_within_the_certified_bound_over_random_plans(kind):
    """20 random plans of each drop kind on small random scenarios, the full closed loop simulated:
    ||w~(T)||_P0 (the simulator's own observer, with its rounding) is within the bound, and the bound
    is not vacuous (FAULTS-THEORY.md: within a few percent of the measured error)."""
    tight = []
    for n in range(20):
        rng = np.random.default_rng(1000 * n + len(kind))
        N, T = int(rng.integers(2, 7)), int(rng.integers(20, 150))
        sc = random_scenario(rng, N)
        mu = float(rng.uniform(0.3, 1.0)) * own_nonneg_bound(sc)
        tables = random_tables(rng, sc, T, (kind,) * int(rng.integers(1, 4)))
        try:  # bidirected drops on half the draws, where every link listed has its reverse
            p = plan_of(sc, *[{**t, "both": bool(n % 2)} for t in tables])
        except ScenarioError:
            p = plan_of(sc, *tables)
        real = realize(p, sc, switching_signal(sc, T), int(rng.integers(0, 1000)))
        P0 = rng.uniform(0.5, 2.0, 3)
        traj, s = run_summary(sc, hand_design(sc, mu), T, real, P0)
        eb = s["faults"]["error_bound"]
        measured = observer_error_norm(traj.x0[-1] - np.stack([traj.followers[i].w[-1] for i in sc.ids]), P0)
        assert eb["certified"] and eb["within_bound"], (n, eb)
        assert eb["measured"] == measured and measured <= eb["bound"] * (1 + BOUND_RTOL) + 1e-12 * eb["initial_error"]
        b = certify(real, sc, mu, P0, traj.x0[0])
        assert within_bound(measured, b) and eb["bound"] == b.bound
        if eb["bound"] > 1e-8 * eb["initial_error"]:
            tight.append(measured / eb["bound"])
    assert tight and max(tight) > 0.5  # the bound is attained up to a few percent on some runs


def test_summary_object_is_json_and_the_terminal_shows_it():
    sc = load_scenario("paper-repaired")
    design = hand_design(sc, 0.165)
    T = 300
    real = realize(plan_of(sc, {"kind": "bernoulli", "links": "all", "p": 0.4, "both": True}), sc,
                   switching_signal(sc, T))
    _, s = run_summary(sc, design, T, real)
    f = json.loads(json.dumps(s["faults"], allow_nan=False))
    assert f["drops"] == len(real.drops) and f["delays"] == 0 and f["absent_steps"] == 0 and f["steps"] == T
    used = sum(len(sc.graphs[p].arcs) + len(sc.graphs[p].leader) for p in real.sigma)
    assert f["drop_share"] == len(real.drops) / used and 0.3 < f["drop_share"] < 0.5
    assert f["positivity"]["certified"] and f["positivity"]["bound"] == 1 / 3
    eb = f["error_bound"]
    assert eb["method"] == "dense" and eb["within_bound"] and eb["overstatement"] >= 1
    assert eb["phi_norm"] == pytest.approx(10 ** eb["log10_phi_norm"], rel=1e-9)
    text = format_summary(s).splitlines()
    assert text[-2].startswith(f"faults:      {len(real.drops)} drops (") and "certified (mu 0.165 <= 0.333)" in text[-2]
    assert text[-1].startswith("error bound: |w~(T)|_P0 = ") and " <= " in text[-1] and "per-step product" in text[-1]


def test_summary_of_a_run_with_delays_and_crashes_says_what_is_not_certified():
    sc = load_scenario("paper-repaired")
    design = hand_design(sc, 0.5)  # above the bound 1/3: positivity not certified either
    T = 100
    real = realize(plan_of(sc, {"kind": "delay", "links": "all", "d": 3, "to": 50},
                           {"kind": "crash", "agent": 2, "step": 10, "restart_after": 20}), sc, switching_signal(sc, T))
    _, s = run_summary(sc, design, T, real)
    f = s["faults"]
    assert f["absent_steps"] == 20 and f["delays"] == len(real.delays) > 0
    assert not f["positivity"]["certified"] and f["positivity"]["follower"] in sc.ids
    eb = f["error_bound"]
    assert not eb["certified"] and eb["reasons"] == ["delays", "absent followers"] and math.isfinite(eb["measured"])
    text = format_summary(s).splitlines()
    assert "NOT certified (mu 0.5 > 0.333" in text[-2]
    assert text[-1].startswith("error bound: not certified (delays, absent followers)")


def test_no_plan_no_faults_object(paper):
    traj = simulate(paper, hand_design(paper, 0.3), 10)
    assert fault_summary(traj, paper, 0.3) is None
    s = summarize(traj)
    assert "faults" not in s and "faults:" not in format_summary(s)


def test_a_crash_is_certified_when_A0_is_the_identity():
    """A held w_i is then the drop of every link of i (bounds.py): certified, and within."""
    rng = np.random.default_rng(6)
    sc = random_scenario(rng, 4, A0=np.eye(3))
    T = 90
    real = realize(plan_of(sc, {"kind": "crash", "agent": 2, "step": 10, "restart_after": 30},
                           {"kind": "bernoulli", "links": "all", "p": 0.3}), sc, switching_signal(sc, T))
    _, s = run_summary(sc, hand_design(sc, own_nonneg_bound(sc)), T, real)
    assert s["faults"]["error_bound"]["certified"] and s["faults"]["error_bound"]["within_bound"]
    assert not isinstance(certify(real, sc, 0.1, np.ones(3), np.ones(3)), NotCertified)


def test_a_bound_below_the_float_range_is_shown_by_its_log():
    """Followers hearing only the leader, mu = 0.5, 3000 steps: ||Phi(T)||_2 ~ 0.5^2000, below the
    float range; the measured error is rounding, within the bound's rounding slack."""
    from .test_faults import make_scenario

    sc = make_scenario(3, [([], [1, 2, 3])])
    T = 3000
    real = realize(plan_of(sc, {"kind": "bernoulli", "links": "all", "p": 0.3}), sc, switching_signal(sc, T))
    _, s = run_summary(sc, hand_design(sc, 0.5), T, real)
    eb = s["faults"]["error_bound"]
    assert eb["bound"] == 0.0 and eb["phi_norm"] == 0.0 and eb["within_bound"]
    assert eb["log10_bound"] == pytest.approx(eb["log10_phi_norm"] + math.log10(eb["initial_error"]), rel=1e-12)
    assert eb["log10_phi_norm"] < -400
    line = format_summary(s).splitlines()[-1]
    assert f"<= 1e{eb['log10_bound']:.0f} (||Phi(T)||_2 = 1e{eb['log10_phi_norm']:.0f}" in line
    _, b = fault_checks(sc, 0.5, plan_of(sc, {"kind": "bernoulli", "links": "all", "p": 0.3}),
                        switching_signal(sc, T), P0=np.ones(3), x0=np.ones(3))
    assert "||w~(T)||_P0 <= 1e-" in b.detail


def test_a_run_without_a_full_record_gets_the_same_report(paper):
    """run_stats keeps x0(T) - w(T): the montecarlo path reports what the full record does."""
    from poscon.shared.sim.simulator import run_stats
    from poscon.shared.theory.fault_checks import fault_report

    design, T = hand_design(paper, 0.3), 200
    real = realize(plan_of(paper, {"kind": "gilbert", "links": "all", "p_enter": 0.2, "p_exit": 0.5}), paper,
                   switching_signal(paper, T))
    traj = simulate(paper, design, T, faults=real)
    full = fault_summary(traj, paper, 0.3, np.ones(3))
    stats = run_stats(paper, design, T, faults=real)
    short = fault_report(real, paper, 0.3, np.ones(3), initial_states(paper)[0], stats.final_w_tilde)
    assert short["error_bound"].pop("measured") == pytest.approx(full["error_bound"].pop("measured"), rel=1e-12)
    assert short == full
