"""`poscon simulate`, `montecarlo` and `reproduce` as a user runs them: files, exit codes, messages."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from poscon.coordinator.cli import main as cli
from poscon.shared.record.rundir import read_run_dir
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.trajectory import load_trajectory
from poscon.shared.model.dump import dumps_scenario
from poscon.shared.model.load import load_scenario


def poscon(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "poscon.coordinator.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_simulate_writes_a_complete_run_directory(tmp_path):
    out = tmp_path / "run"
    r = poscon("simulate", "paper", "--steps", "60", "--seed", "4", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "positivity:  VIOLATED" in r.stdout and "gains given" in r.stdout
    assert {p.name for p in out.iterdir()} == {"trajectory.npz", "design.json", "scenario.toml", "summary.json", "figures"}
    assert len(list((out / "figures").glob("*.png"))) == 6
    sc, design, traj = read_run_dir(out)
    assert traj.steps == 60 and sc.steps == 60 and sc.seed == 4
    # the copy has the seeded initial states written out: the same run again from it alone
    assert sc.leader.x is not None and all(f.x is not None for f in sc.followers)
    np.testing.assert_array_equal(traj.x0[0], sc.leader.x)
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 60 and s["positivity_ok"] is False and set(s["followers"]) == {"1", "2", "3", "4", "5"}
    assert s["gains"] == {str(i): "given" for i in range(1, 6)}


def test_simulate_state_feedback_has_no_eta(tmp_path):
    assert cli(["simulate", "paper-repaired", "--controller", "state", "--steps", "30", "--no-figures",
                "--out", str(tmp_path)]) == 0
    traj = load_trajectory(tmp_path)
    assert traj.controller == "state" and all(f.eta is None for f in traj.followers.values())


@pytest.mark.parametrize("args,needle", [
    (["simulate", "no-such-scenario"], "no such scenario file"),
    (["simulate", "paper", "--steps", "0"], "--steps"),
    (["montecarlo", "paper", "--runs", "0"], "--runs"),
    (["reproduce", "something"], "only 'paper'"),
    (["run", "paper", "--rerun", "off", "--rerun", "save"], "'off' cannot be combined"),
    (["run", "paper", "--window", "0"], "--window"),
    (["run", "paper", "--transport", "carrier-pigeon"], "--transport"),
    (["run", "paper", "--sched", "fifo"], "--sched"),
])
def test_bad_input_exits_2_without_traceback(tmp_path, args, needle):
    r = poscon(*args, "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()


def test_bad_scenario_file_names_file_field_and_agent(tmp_path):
    bad = tmp_path / "bad.toml"
    text = dumps_scenario(load_scenario("paper"))
    assert "B = [[1.0], [2.0]]" in text
    bad.write_text(text.replace("B = [[1.0], [2.0]]", "B = [[1.0, 2.0]]", 1))
    r = poscon("simulate", str(bad), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "bad.toml: follower 3: B: expected shape (2, m) but found (1, 2)" in r.stderr, r.stderr
    assert not (tmp_path / "x").exists()


def test_montecarlo_counts_negative_runs(tmp_path):
    r = poscon("montecarlo", "paper", "--runs", "8", "--steps", "40", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "montecarlo.json").read_text())
    assert res["runs"] == 8 and len(res["min_state_per_run"]) == 8 and (tmp_path / "montecarlo.png").exists()
    worst = min(f["worst_min_state"] for f in res["followers"].values())
    assert worst == min(res["min_state_per_run"])
    for f in res["followers"].values():
        assert f["negative_runs"] == round(8 * f["negative_fraction"]) and (f["negative_runs"] > 0) == (
            f["worst_min_state"] < -POSITIVITY_TOL)
    assert res["any_negative_fraction"] == np.mean([m < -POSITIVITY_TOL for m in res["min_state_per_run"]])


def test_montecarlo_is_deterministic_and_parallel_equals_serial(tmp_path):
    from poscon._montecarlo import study as montecarlo
    from poscon.shared.theory.design import resolve_design
    from poscon.shared.model.load import load_scenario

    sc = load_scenario("paper")
    d = resolve_design(sc)
    a = montecarlo(sc, d, runs=6, seed=3, steps=30, workers=1)
    b = montecarlo(sc, d, runs=6, seed=3, steps=30, workers=2)
    assert a == b


def test_reproduce_writes_report_with_verdicts(tmp_path):
    r = poscon("reproduce", "paper", "--runs", "6", "--out", str(tmp_path), timeout=600)
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "REPORT.md").read_text()
    assert "| where | the paper says | poscon measured | verdict |" in text
    for verdict in ("**fails (followers 3, 4)**", "**reproduced (4 decimals)**", "**holds (none exists)**",
                    "Q = I does not satisfy condition (a)"):
        assert verdict in text, verdict
    for f in ("observer_error", "observer_state", "tracking_error", "plant_state"):
        assert (tmp_path / "simulate-output" / "figures" / f"{f}.png").exists()


@pytest.mark.parametrize("violate,rc", [(None, 0), ("stabilizable", 1), ("graph", 1)])
def test_generate_then_check(tmp_path, violate, rc):
    path = tmp_path / "g.toml"
    args = ["generate", "7", "--seed", "11", "--sizes", "1,3,5", "-o", str(path)]
    assert cli(args + (["--violate", violate] if violate else [])) == 0
    sc = load_scenario(path)
    assert sc.N == 7
    if violate is None:  # "stabilizable" swaps in the paper's 2-state follower 3
        assert {f.n for f in sc.followers} <= {1, 3, 5}
    assert cli(["check", str(path)]) == rc
