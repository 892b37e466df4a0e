"""`poscon check` and `poscon design`: exit codes, messages without tracebacks, atomic output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from poscon.coordinator.cli import main as cli
from poscon.shared.model.gains import read_design
from poscon.shared.model.load import load_scenario

POSCON = [str(Path(sys.executable).with_name("poscon"))]
if not Path(POSCON[0]).exists():
    POSCON = [sys.executable, "-m", "poscon.coordinator.cli"]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*POSCON, *args], capture_output=True, text=True, timeout=120)


def test_check_paper_subprocess_exit_1_and_table():
    p = run("check", "paper")
    assert p.returncode == 1, p.stderr
    assert "FAIL  follower.positively_stabilizable   f3" in p.stdout
    assert "Traceback" not in p.stderr


def test_check_repaired_json_exit_0():
    p = run("check", "paper-repaired", "--json")
    assert p.returncode == 0, p.stdout[-2000:]
    j = json.loads(p.stdout)
    assert j["ok"] is True and j["scenario"] == "paper-repaired" and j["mu"]["value"] == 0.165


def test_bad_file_exit_2_no_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(load_scenario_text().replace("edges = [[1, 2], [2, 3]", "edges = [[1, 9], [2, 3]", 1),
                   encoding="utf-8")
    p = run("check", str(bad))
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert str(bad) in p.stderr and "graph 'G1': edges" in p.stderr and "unknown agent 9" in p.stderr


def load_scenario_text() -> str:
    from importlib import resources

    return resources.files("poscon.shared.model.builtin").joinpath("paper.toml").read_text(encoding="utf-8")


def test_design_paper_fails_naming_follower_condition_number(tmp_path, capsys):
    out = tmp_path / "d.json"
    out.write_text("keep me", encoding="utf-8")
    rc = cli(["design", "paper", "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "follower 3" in err and "positively stabilizable" in err and "(value 1)" in err
    assert out.read_text(encoding="utf-8") == "keep me"  # nothing written over it
    assert not list(tmp_path.glob("*.tmp"))


def test_design_paper_lmi_fails_on_follower_1(tmp_path, capsys):
    rc = cli(["design", "paper", "--method", "paper-lmi", "-o", str(tmp_path / "d.json")])
    err = capsys.readouterr().err
    assert rc == 1 and "follower 1" in err and "(a')" in err
    assert not (tmp_path / "d.json").exists()


def test_design_then_check_with_design_file(tmp_path, capsys):
    out = tmp_path / "d.json"
    assert cli(["design", "paper-copositive", "-o", str(out)]) == 0
    d = read_design(out, load_scenario("paper-copositive"))
    assert set(d.followers) == {1, 2} and d.mu == 0.3
    capsys.readouterr()
    # the design's gains all pass, and mu = 0.3 < 1/(N+1) = 1/3: only the informational CCLF check is negative
    rc = cli(["check", "paper-copositive", "--design", str(out), "--json"])
    j = json.loads(capsys.readouterr().out)
    assert rc == 0 and [c["id"] for c in j["checks"] if not c["passed"]] == ["lyapunov.common_linear_copositive"]
    assert all(c["passed"] for c in j["checks"] if c["id"].startswith("gains."))


def test_design_keep_given_writes_published_gains(tmp_path):
    out = tmp_path / "g.json"
    assert cli(["design", "paper", "--keep-given", "-o", str(out)]) == 0
    j = json.loads(out.read_text(encoding="utf-8"))
    assert j["followers"]["1"]["K1"] == [[-0.0667, -0.1833, -0.1167]] and j["followers"]["1"]["source"] == "given"


def test_missing_design_file_exit_2(capsys):
    assert cli(["check", "paper", "--design", "/nonexistent/d.json"]) == 2
    assert "no such design file" in capsys.readouterr().err


def test_unknown_scenario_exit_2(capsys):
    assert cli(["design", "no-such-scenario"]) == 2
    assert "built-ins" in capsys.readouterr().err


def test_tampered_design_file_fails_the_gain_checks(tmp_path, capsys):
    out = tmp_path / "d.json"
    assert cli(["design", "paper-repaired", "-o", str(out)]) == 0
    j = json.loads(out.read_text(encoding="utf-8"))
    j["followers"]["5"]["K1"] = [[0.2]]  # positive K1, rho(A + B K1) = 0.7
    out.write_text(json.dumps(j), encoding="utf-8")
    capsys.readouterr()
    assert cli(["check", "paper-repaired", "--design", str(out), "--json"]) == 1
    failed = {(c["id"], c["agent"]) for c in json.loads(capsys.readouterr().out)["checks"] if not c["passed"]}
    assert ("gains.K1_nonpositive", 5) in failed
