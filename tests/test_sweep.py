"""Studies under faults (``poscon montecarlo --sweep``, ``poscon.montecarlo(sweep=)``): the sweep
grammar and what it may target, the statistics per value against independent computations, the
certified bound against every run's measured error, and the command line's table, JSON and figure."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import poscon
from poscon import _sweep
from poscon.coordinator.cli import main as cli

STEPS = 700
"""paper-repaired settles near step 570 without faults, near 630 at p = 0.1, near 780 at p = 0.3
(README "Studies under faults"): 700 steps see every outcome."""
RUNS = 4
VALUES = (0.0, 0.1, 0.2, 0.3, 0.6, 0.9)


def _plan(tmp: Path, text: str, name: str = "plan.toml") -> Path:
    path = tmp / name
    path.write_text(text, encoding="utf-8")
    return path


BERNOULLI = '[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.3\n'
MIXED = (BERNOULLI + '\n[[fault]]\nkind = "gilbert"\nlinks = [[1, 2]]\np_enter = 0.1\np_exit = 0.5\n'
         '\n[[fault]]\nkind = "bernoulli"\nlinks = [[0, 3]]\np = 0.2\n')


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory) -> Path:
    return _plan(tmp_path_factory.mktemp("plan"), BERNOULLI)


@pytest.fixture(scope="module")
def swept(plan_file) -> poscon.MonteCarloResult:
    return poscon.montecarlo("paper-repaired", RUNS, seed=2, steps=STEPS, faults=plan_file,
                             sweep=("p", VALUES), workers=1)


# ---- the grammar and the targets ---------------------------------------------------------------

@pytest.mark.parametrize("text,values", [
    ("p=0:0.6:0.1", (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)),  # stop included despite 0.6 / 0.1 = 5.999...
    ("p=0:1:0.25", (0.0, 0.25, 0.5, 0.75, 1.0)),
    ("p=0:0.55:0.1", (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)),          # stop not on the grid: not included
    ("p=0.3:0.3:0.1", (0.3,)),
    ("p = 0.5, 0.1,0", (0.5, 0.1, 0.0)),                       # a list keeps its order
    ("d=1:4:1", (1.0, 2.0, 3.0, 4.0)),
])
def test_grammar(text, values):
    s = _sweep.parse_spec(text)
    assert s.values == values and s.fault is None


def test_range_values_are_the_decimal_ones():
    assert _sweep.parse_spec("p=0:0.6:0.1").values[3] == 0.3  # not 0.30000000000000004


def test_a_name_targets_every_fault_with_the_field_or_one(tmp_path):
    sc = poscon.load("paper-repaired")
    from poscon.shared.model.faults import load_faults

    plan = load_faults(_plan(tmp_path, MIXED), sc)
    every = _sweep.resolve(_sweep.parse_spec("p=0.5"), plan)
    assert every.targets == (1, 3)
    at = every.plan_at(0.5)
    assert [getattr(f, "p", None) for f in at.faults] == [0.5, None, 0.5]
    assert at.faults[1] == plan.faults[1]  # the gilbert fault untouched
    one = _sweep.resolve(_sweep.parse_spec("p#3=0.7"), plan)
    assert one.targets == (3,) and [getattr(f, "p", None) for f in one.plan_at(0.7).faults] == [0.3, None, 0.7]
    g = _sweep.resolve(_sweep.parse_spec("p_exit=0.1,0.9"), plan)
    assert g.targets == (2,) and g.plan_at(0.9).faults[1].p_exit == 0.9 and g.plan_at(0.9).faults[1].p_enter == 0.1


@pytest.mark.parametrize("argv,needle", [
    (["--sweep", "q=0:0.5:0.1"], "unknown parameter 'q'"),
    (["--sweep", "d=1:3:1"], "d: no fault of"),                  # the plan has no delay
    (["--sweep", "p#2=0:0.5:0.1"], "p#2: fault #2 of"),          # the plan has one fault
    (["--sweep", "p=0.5:0.1:0.1"], "is empty"),
    (["--sweep", "p=0:0.5:0"], "step must be > 0"),
    (["--sweep", "p=0:1.5:0.5"], "p = 1.5 is outside [0, 1]"),
    (["--sweep", "p=-0.1,0.2"], "p = -0.1 is outside [0, 1]"),
    (["--sweep", "p=0.1,0.1"], "given twice"),
    (["--sweep", "p=0:1:1e-6"], "more than 1000"),
    (["--sweep", "p=x"], "'x' is not a number"),
    (["--sweep", "p"], "expected NAME=start:stop:step"),
    (["--sweep", "p="], "no values"),
])
def test_bad_sweeps_are_refused_before_anything_runs(tmp_path, capsys, plan_file, argv, needle):
    out = tmp_path / "x"
    assert cli(["montecarlo", "paper-repaired", "--runs", "2", "--faults", str(plan_file), *argv,
                "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("poscon montecarlo: error: --sweep: ") and needle in err and "Traceback" not in err
    with pytest.raises(poscon.ScenarioError) as e:
        poscon.montecarlo("paper-repaired", 2, faults=plan_file, sweep=argv[1], out=out)
    assert e.value.where == "sweep" and err == f"poscon montecarlo: error: --sweep: {e.value.problem}"
    assert not out.exists()


def test_a_sweep_needs_a_plan(tmp_path, capsys):
    assert cli(["montecarlo", "paper-repaired", "--runs", "2", "--sweep", "p=0:0.5:0.1",
                "--out", str(tmp_path / "x")]) == 2
    assert "--sweep: p: no fault plan to vary" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("value,problem", [
    (("p", [0.1, True]), "True is not a finite number"),
    (("p", 0.3), "not a sequence"),
    (("p", [float("nan")]), "nan is not a finite number"),
    (("p", []), "p: no values"),
    ({"p": [0.1]}, "expected 'NAME=start:stop:step'"),
])
def test_api_pairs_are_checked(plan_file, value, problem):
    with pytest.raises(poscon.ScenarioError) as e:
        poscon.montecarlo("paper-repaired", 2, faults=plan_file, sweep=value)
    assert e.value.where == "sweep" and problem in e.value.problem


def test_a_delay_sweep_takes_whole_steps(tmp_path):
    plan = _plan(tmp_path, '[[fault]]\nkind = "delay"\nlinks = "all"\nd = 2\n')
    with pytest.raises(poscon.ScenarioError, match=r"d = 1.5: a delay is an integer in \[1, MAX_DELAY = 16\]"):
        poscon.montecarlo("paper-repaired", 2, faults=plan, sweep="d=1,1.5")
    with pytest.raises(poscon.ScenarioError, match="d = 17"):
        poscon.montecarlo("paper-repaired", 2, faults=plan, sweep="d=16,17")


# ---- the study ---------------------------------------------------------------------------------

def test_p_zero_is_the_study_without_faults_exactly(swept):
    plain = poscon.montecarlo("paper-repaired", RUNS, seed=2, steps=STEPS, workers=1)
    assert swept.at(0.0).to_dict() == plain.to_dict()
    zero = swept.sweep["points"][0]
    assert zero["drop_share"] == 0.0 and zero["converged_fraction"] == 1.0


def test_json_shape(swept):
    d = swept.to_dict()
    assert set(d) == {"scenario", "runs", "seed", "steps", "controller", "mu", "initial_range", "sweep"}
    s = d["sweep"]
    assert (s["parameter"], s["field"], s["faults"], s["kind"], s["values"]) == ("p", "p", [1], "bernoulli", list(VALUES))
    assert s["positivity_certified"] is True
    assert [p["value"] for p in s["points"]] == list(VALUES)
    for p in s["points"]:
        assert set(p) == {"value", "converged_fraction", "converged_runs", "convergence_step", "not_settled_runs",
                          "convergence_step_per_run", "worst_min_state", "worst_seed", "drop_share", "error_bound",
                          "any_negative_fraction", "followers", "min_state_per_run"}
        assert set(p["convergence_step"]) == {"p50", "p90", "max"}
        assert set(p["error_bound"]) == {"certified_runs", "reasons", "median_measured", "median_bound", "max_ratio",
                                         "within_bound", "runs_within", "measured_per_run", "bound_per_run"}
        assert len(p["min_state_per_run"]) == len(p["convergence_step_per_run"]) == RUNS
    assert json.loads(json.dumps(d)) == d  # plain JSON (no inf, no numpy scalars)


def test_fraction_converged_falls_with_p(swept):
    frac = [p["converged_fraction"] for p in swept.sweep["points"]]
    assert all(a >= b for a, b in zip(frac, frac[1:])), frac
    assert frac[0] == 1.0 and frac[-1] == 0.0
    shares = [p["drop_share"] for p in swept.sweep["points"]]
    assert all(a < b for a, b in zip(shares, shares[1:]))
    assert abs(shares[-1] - 0.9) < 0.02  # p of the link-steps in use, drawn per link and step


def test_statistics_agree_with_the_runs(swept):
    for p in swept.sweep["points"]:
        steps = p["convergence_step_per_run"]
        settled = [s for s in steps if s is not None]
        assert p["converged_runs"] == len(settled) == round(RUNS * p["converged_fraction"])
        assert p["not_settled_runs"] == RUNS - len(settled)
        q = p["convergence_step"]
        if settled:
            assert (q["p50"], q["max"]) == (float(np.median(settled)), float(max(settled)))
            assert min(settled) <= q["p90"] <= max(settled)
        else:
            assert q == {"p50": None, "p90": None, "max": None}
        assert p["worst_min_state"] == min(p["min_state_per_run"])
        assert p["worst_seed"] == 2 + p["min_state_per_run"].index(p["worst_min_state"])
        assert p["worst_min_state"] >= 0.0  # positive under every drop pattern (mu within the bound)


def test_every_run_is_within_its_certified_bound(swept):
    for p in swept.sweep["points"]:
        b = p["error_bound"]
        assert b["certified_runs"] == b["runs_within"] == RUNS and b["within_bound"] is True and b["reasons"] == []
        for m, bound in zip(b["measured_per_run"], b["bound_per_run"]):
            assert 0 < m <= bound * (1 + 1e-9)
        assert b["max_ratio"] == max(m / bd for m, bd in zip(b["measured_per_run"], b["bound_per_run"]))
        assert b["median_measured"] == float(np.median(b["measured_per_run"]))
        assert 0.5 < b["max_ratio"] <= 1.0  # and tight: FAULTS-THEORY.md, "within a few percent"


def test_a_point_is_the_simulation_of_its_seed(swept, plan_file, tmp_path):
    """Run r of value p: the simulation with seed S + r under the plan with that p (the summary's
    numbers, computed from the full record by another path)."""
    from poscon.shared.model.faults import load_faults

    sc = poscon.load("paper-repaired")
    plan = load_faults(plan_file, sc)
    p = swept.sweep["points"][1]
    at = _sweep.resolve(_sweep.parse_spec("p=0.1"), plan).plan_at(0.1)
    traj = poscon.simulate(sc, steps=STEPS, seed=3, faults=at)  # run 1: seed 2 + 1
    summ = traj.summary()
    b = summ["faults"]["error_bound"]
    assert p["error_bound"]["measured_per_run"][1] == b["measured"]
    assert p["error_bound"]["bound_per_run"][1] == b["bound"]
    steps = [f["convergence_step"] for f in summ["followers"].values()]
    assert None not in steps and p["convergence_step_per_run"][1] == max(steps)  # settled (p = 0.1)
    assert p["min_state_per_run"][1] == min(float(x.min()) for x in traj.x.values())


def test_a_sweep_result_is_per_value(swept):
    with pytest.raises(poscon.ScenarioError, match=r"per value, in .at\(value\)"):
        swept.followers
    with pytest.raises(poscon.ScenarioError, match="not a value of the sweep"):
        swept.at(0.5)
    assert sorted(swept.at(0.9).followers) == [1, 2, 3, 4, 5]
    assert "p swept over 6 values, 4 runs each" in repr(swept)


def test_parallel_equals_serial(plan_file):
    kw = dict(seed=7, steps=120, faults=plan_file, sweep="p=0:0.8:0.4")
    one = poscon.montecarlo("paper-repaired", 5, workers=1, **kw)
    two = poscon.montecarlo("paper-repaired", 5, workers=2, **kw)
    assert json.dumps(one.to_dict()) == json.dumps(two.to_dict())


def test_delays_are_not_certified(tmp_path):
    plan = _plan(tmp_path, '[[fault]]\nkind = "delay"\nlinks = "all"\nd = 1\n')
    r = poscon.montecarlo("paper-repaired", 2, steps=60, faults=plan, sweep="d=1,3", workers=1)
    for p in r.sweep["points"]:
        b = p["error_bound"]
        assert b["certified_runs"] == 0 and b["reasons"] == ["delays"] and b["within_bound"] is None
        assert b["median_bound"] is None and b["bound_per_run"] == [None, None] and b["median_measured"] > 0
    assert r.sweep["values"] == [1, 3] and all(type(v) is int for v in r.sweep["values"])
    assert str(r).count("not certified (delays)") == 2
    r.plot()  # a figure without bounds draws too


# ---- the command line ---------------------------------------------------------------------------

def test_command_line_table_json_and_figure(tmp_path, capsys, plan_file):
    out = tmp_path / "mc"
    assert cli(["montecarlo", "paper-repaired", "--runs", "3", "--steps", "80", "--faults", str(plan_file),
                "--sweep", "p=0:0.6:0.3", "--workers", "1", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    r = poscon.montecarlo("paper-repaired", 3, steps=80, faults=plan_file, sweep="p=0:0.6:0.3", workers=1)
    assert json.loads((out / "montecarlo.json").read_text()) == r.to_dict()
    assert table.startswith(str(r) + "\n") and f"{out / 'montecarlo-sweep.png'}" in table
    rows = [line.split() for line in str(r).splitlines()[2:5]]
    assert [row[0] for row in rows] == ["0", "0.3", "0.6"]
    assert (out / "montecarlo-sweep.png").stat().st_size > 0
    assert not (out / "montecarlo.png").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary left
    fig = r.plot()
    titles = [a.get_title() for a in fig.axes]
    assert {"certified bound vs measured", "tightness of the bound"} <= set(titles)
    err = next(a for a in fig.axes if a.get_title() == "certified bound vs measured")
    assert err.get_yscale() == "log"


def test_json_flag_prints_the_sweep(tmp_path, capsys, plan_file):
    assert cli(["montecarlo", "paper-repaired", "--runs", "2", "--steps", "30", "--faults", str(plan_file),
                "--sweep", "p=0.5", "--workers", "1", "--json", "--out", str(tmp_path / "o")]) == 0
    text = capsys.readouterr().out
    data = json.loads(text[:text.index("\nwritten:")])
    assert data == json.loads((tmp_path / "o" / "montecarlo.json").read_text())
    assert data["sweep"]["values"] == [0.5]
