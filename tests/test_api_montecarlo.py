"""``poscon.montecarlo`` and ``MonteCarloResult``: the command line's study, its table, its JSON
and its histogram, seeded and the same on one worker or several."""

from __future__ import annotations

import json

import pytest

import poscon
from poscon.coordinator.cli import main as cli

POSITIVITY_TOL = 1e-10
"""The summary's tolerance for a negative state entry (README "Run records")."""


@pytest.fixture(scope="module")
def study() -> poscon.MonteCarloResult:
    return poscon.montecarlo("paper", 8, seed=3, steps=40, workers=1)


def test_result_is_the_command_lines_json_and_table(study, tmp_path, capsys):
    assert cli(["montecarlo", "paper", "--runs", "8", "--seed", "3", "--steps", "40", "--workers", "1",
                "--out", str(tmp_path)]) == 0
    table = capsys.readouterr().out
    assert study.to_dict() == json.loads((tmp_path / "montecarlo.json").read_text())
    assert table.startswith(str(study) + "\n")


def test_json_without_a_sweep_keeps_its_shape(study):
    assert list(study.to_dict()) == ["scenario", "runs", "seed", "steps", "controller", "mu", "initial_range",
                                     "any_negative_fraction", "followers", "min_state_per_run"]
    assert study.sweep is None


def test_counts_agree_with_the_per_run_minima(study):
    mins = study.min_state_per_run
    assert study.runs == len(mins) == 8 and sorted(study.followers) == [1, 2, 3, 4, 5]
    assert min(f["worst_min_state"] for f in study.followers.values()) == min(mins)
    assert study.any_negative_fraction == sum(m < -POSITIVITY_TOL for m in mins) / len(mins)
    for f in study.followers.values():
        assert f["negative_runs"] == round(8 * f["negative_fraction"])
        assert (f["negative_runs"] > 0) == (f["worst_min_state"] < -POSITIVITY_TOL)
    assert "8 runs" in repr(study)


def test_parallel_equals_serial(study):
    assert poscon.montecarlo("paper", 8, seed=3, steps=40, workers=2) == study
    assert poscon.montecarlo("paper", 8, seed=3, steps=40, workers=2, executor="local") == study


def test_out_writes_the_json_and_the_histogram(tmp_path):
    r = poscon.montecarlo("paper-repaired", 4, steps=30, workers=1, out=tmp_path / "mc")
    assert r.run_dir == tmp_path / "mc"
    assert json.loads((tmp_path / "mc" / "montecarlo.json").read_text()) == r.to_dict()
    assert (tmp_path / "mc" / "montecarlo.png").stat().st_size > 0
    ax = r.plot().axes[0]
    assert len(ax.patches) == 40 and "4 runs" in ax.get_title()  # 40 bins
    assert r.any_negative_fraction == 0.0  # the repaired example stays positive


def test_each_run_is_a_simulation_with_its_own_seed_under_a_fault_plan(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text('[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.4\n', encoding="utf-8")
    r = poscon.montecarlo("paper-repaired", 3, seed=5, steps=50, faults=plan, workers=1)
    for i, m in enumerate(r.min_state_per_run):
        traj = poscon.simulate("paper-repaired", steps=50, seed=5 + i, faults=plan)  # periodic: the same sigma
        assert m == min(float(x.min()) for x in traj.x.values())
        assert traj.faults is not None and len(traj.faults["fault_drops"]) > 0
    plain = poscon.montecarlo("paper-repaired", 3, seed=5, steps=50, workers=1)
    assert plain.min_state_per_run != r.min_state_per_run


@pytest.mark.parametrize("kwargs,argv,flag", [
    ({"runs": 0}, ["--runs", "0"], "--runs"),
    ({"runs": 2, "seed": -3}, ["--runs", "2", "--seed", "-3"], "--seed"),
    ({"runs": 2, "steps": 0}, ["--runs", "2", "--steps", "0"], "--steps"),
    ({"runs": 2, "workers": 0}, ["--runs", "2", "--workers", "0"], "--workers"),
    ({"runs": 2, "executor": "dask"}, ["--runs", "2", "--executor", "dask"], "--executor"),
    ({"runs": 2, "executor": "dask://h:1", "workers": 2}, ["--runs", "2", "--executor", "dask://h:1", "--workers", "2"],
     "--workers"),
])
def test_bad_arguments_are_the_command_lines_errors(capsys, tmp_path, kwargs, argv, flag):
    with pytest.raises(poscon.ScenarioError) as e:
        poscon.montecarlo("paper", **kwargs, out=tmp_path / "x")
    assert e.value.where == flag.lstrip("-")
    assert cli(["montecarlo", "paper", *argv, "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.strip() == f"poscon montecarlo: error: {flag}: {e.value.problem}"
    assert not (tmp_path / "x").exists()
