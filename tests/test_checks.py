"""run_checks: the truth about the paper's example, the repaired one, generated and broken scenarios."""

from __future__ import annotations

import json

import pytest

from poscon.shared.theory.checks import run_checks
from poscon.shared.theory.design import design_scenario
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.model.load import load_scenario

ID_SET = {
    "leader.nonnegative", "leader.assumption1", "follower.nonnegative", "follower.positively_stabilizable",
    "follower.positively_detectable", "follower.regulator", "graph.assumption2", "mu.paper_bound",
    "mu.nonnegativity", "mu.convergence", "gains.closed_loop_nonnegative", "gains.closed_loop_schur",
    "gains.K1_nonpositive", "gains.K2_nonnegative", "gains.observer_nonnegative", "gains.observer_schur",
    "gains.K3_nonnegative", "lyapunov.common_linear_copositive", "lyapunov.common_quadratic",
}


def _get(rep, cid, agent=None, graph=None):
    hits = [c for c in rep.checks if c.id == cid and (agent is None or c.agent == agent)
            and (graph is None or c.graph == graph)]
    assert len(hits) == 1, (cid, agent, graph, hits)
    return hits[0]


@pytest.fixture(scope="module")
def paper_report():
    return run_checks(load_scenario("paper"))


def test_paper_facts(paper_report):
    r = paper_report
    assert not r.ok
    assert {c.id for c in r.checks} == ID_SET
    for fid in (3, 4):
        c = _get(r, "follower.positively_stabilizable", fid)
        assert not c.passed and c.value == pytest.approx(1.0, abs=1e-6)
        assert _get(r, "follower.positively_detectable", fid).passed
        assert not _get(r, "gains.closed_loop_nonnegative", fid).passed
    for fid in (1, 2):
        assert _get(r, "follower.positively_stabilizable", fid).passed
        c = _get(r, "gains.closed_loop_nonnegative", fid)
        assert not c.passed and c.value == pytest.approx(0.1 - 2 * 0.1167)
        o = _get(r, "gains.observer_nonnegative", fid)
        assert not o.passed and o.value < 0 and "given" in o.detail
    assert _get(r, "gains.closed_loop_nonnegative", 5).passed
    assert not _get(r, "mu.paper_bound").passed and _get(r, "mu.nonnegativity").passed
    assert _get(r, "mu.convergence").passed and _get(r, "lyapunov.common_quadratic").passed
    assert _get(r, "leader.assumption1").passed and "diag([1., 1., 1.])" in _get(r, "leader.assumption1").detail
    cop = _get(r, "lyapunov.common_linear_copositive")
    assert not cop.passed and not cop.required and "Farkas" in cop.detail
    failed = {(c.id, c.agent) for c in r.failed()}
    assert failed == {("follower.positively_stabilizable", 3), ("follower.positively_stabilizable", 4),
                      ("mu.paper_bound", None)} | {("gains.closed_loop_nonnegative", i) for i in (1, 2, 3, 4)} | \
                     {("gains.observer_nonnegative", i) for i in (1, 2)}


def test_json_shape(paper_report):
    j = paper_report.to_json()
    assert set(j) == {"scenario", "ok", "checks", "mu"}
    assert set(j["mu"]) == {"value", "paper_bound", "nonnegativity_bound", "convergence_bound"}
    assert all(set(c) == {"id", "agent", "graph", "passed", "value", "detail"} for c in j["checks"])
    json.dumps(j, allow_nan=False)  # strict JSON: no NaN / Infinity
    assert j["mu"]["value"] == 0.3 and j["ok"] is False


def test_table(paper_report):
    t = paper_report.format_table()
    assert "FAIL  follower.positively_stabilizable" in t and "info  lyapunov.common_linear_copositive" in t


def test_paper_repaired_passes_everything():
    r = run_checks(load_scenario("paper-repaired"))
    assert r.ok, [(c.id, c.agent, c.detail) for c in r.failed()]
    assert _get(r, "mu.paper_bound").passed and r.mu.value == 0.165
    assert "designed" in _get(r, "gains.closed_loop_schur", 3).detail


def test_paper_copositive():
    r = run_checks(load_scenario("paper-copositive"))
    assert not _get(r, "lyapunov.common_linear_copositive").passed
    assert _get(r, "lyapunov.common_quadratic").passed
    assert r.ok and r.mu.value == 0.3 and _get(r, "mu.paper_bound").passed
    # with mu = "auto" the choice is the exact nonnegativity bound 1/2, above the paper's 1/(N+1) = 1/3
    auto = run_checks(load_scenario("paper-copositive").with_changes(mu="auto"))
    assert auto.mu.value == pytest.approx(0.5) and not _get(auto, "mu.paper_bound").passed
    assert {c.id for c in auto.failed()} == {"mu.paper_bound"}


def test_design_file_is_audited():
    sc = load_scenario("paper-repaired")
    d = design_scenario(sc)
    r = run_checks(sc, d, design_source="design file x.json")
    assert r.ok and all(c.passed for c in r.checks if c.id == "gains.regulator")
    assert "design file x.json" in _get(r, "gains.closed_loop_schur", 1).detail


@pytest.mark.parametrize("seed,n", [(1, 3), (2, 8), (3, 25)])
def test_generated_scenarios_pass(seed, n):
    r = run_checks(generate_scenario(n, seed=seed, switching="random"))
    assert r.ok, [(c.id, c.agent, c.detail) for c in r.failed()]


@pytest.mark.parametrize("violate,expected", [
    ("nonnegative", {("follower.nonnegative", 1)}),
    ("stabilizable", {("follower.positively_stabilizable", 1), ("gains.closed_loop_schur", 1)}),
    ("regulator", {("follower.regulator", 1)}),
    ("graph", {("graph.assumption2", None)}),
    ("bidirected", {("graph.assumption2", None)}),
    ("mu", {("mu.paper_bound", None), ("mu.nonnegativity", None), ("mu.convergence", None),
            ("lyapunov.common_quadratic", None)}),
])
def test_each_violation_is_caught(violate, expected):
    r = run_checks(generate_scenario(6, seed=4, violate=violate))
    got = {(c.id, c.agent) for c in r.failed()}
    assert expected <= got, got
    assert ("follower.nonnegative", 1) in got or violate != "nonnegative"


def test_gains_hint_says_why_a_run_looks_failed():
    from poscon.shared.theory.checks import gains_hint
    from poscon.shared.theory.design import resolve_design

    paper = load_scenario("paper")
    hint = gains_hint(paper, resolve_design(paper))
    assert hint.startswith("why: the published gains of followers 1, 2, 3, 4 violate the paper's hypotheses")
    assert "`poscon check paper`" in hint and "`paper-repaired`" in hint and "\n" not in hint
    # the gains the hint blames are exactly those whose gains.* checks fail
    blamed = {c.agent for c in run_checks(paper).failed() if c.id.startswith("gains.")}
    assert blamed == {1, 2, 3, 4}
    repaired = load_scenario("paper-repaired")
    assert gains_hint(repaired, resolve_design(repaired)) is None
    broken = generate_scenario(6, seed=4, violate="stabilizable")  # no admissible K1 for follower 1
    hint = gains_hint(broken, resolve_design(broken))
    assert hint.startswith("why: the best-effort gains of follower 1 violate") and "-repaired" not in hint
    assert "`poscon check SCENARIO`" in hint  # generated in memory: no file to name
