"""Bad input through the API raises the same typed error, with the same text, as the command line
prints (which names the flag, ``--steps``, where Python names the argument, ``steps``)."""

from __future__ import annotations

import pytest

import poscon
from poscon.coordinator.cli import main as cli


def bad_scenario(tmp_path) -> str:
    from importlib import resources

    text = resources.files("poscon.shared.model.builtin").joinpath("paper.toml").read_text(encoding="utf-8")
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("edges = [[1, 2], [2, 3]", "edges = [[1, 9], [2, 3]", 1), encoding="utf-8")
    return str(path)


CASES = [
    # (API call, command line, flag the command line names instead of the argument)
    (lambda t: poscon.check("no-such-scenario"), ["check", "no-such-scenario"], None),
    (lambda t: poscon.check("paper", design="/nonexistent/d.json"), ["check", "paper", "--design", "/nonexistent/d.json"], None),
    (lambda t: poscon.check(bad_scenario(t)), ["check", "{bad}"], None),
    (lambda t: poscon.design("no-such-scenario"), ["design", "no-such-scenario"], None),
    (lambda t: poscon.simulate("paper", steps=0), ["simulate", "paper", "--steps", "0"], "--steps"),
    (lambda t: poscon.simulate("paper", seed=-1), ["simulate", "paper", "--seed", "-1"], "--seed"),
    (lambda t: poscon.simulate("paper", design="/nonexistent.json"), ["simulate", "paper", "--design", "/nonexistent.json"], None),
    (lambda t: poscon.simulate(bad_scenario(t)), ["simulate", "{bad}"], None),
    (lambda t: poscon.montecarlo("paper", 0), ["montecarlo", "paper", "--runs", "0"], "--runs"),
    (lambda t: poscon.generate(0), ["generate", "0"], None),
    (lambda t: poscon.generate(3, seed=-1), ["generate", "3", "--seed", "-1"], "--seed"),
    (lambda t: poscon.reproduce("something"), ["reproduce", "something"], None),
    (lambda t: poscon.reproduce("paper", runs=0), ["reproduce", "paper", "--runs", "0"], "--runs"),
    (lambda t: poscon.run("paper", window=0), ["run", "paper", "--window", "0"], "--window"),
    (lambda t: poscon.open_run("/nonexistent/run"), ["replay", "/nonexistent/run", "--rerun", "save"], None),
]


@pytest.mark.parametrize("call,argv,flag", CASES, ids=[" ".join(c[1]) for c in CASES])
def test_same_error_as_the_command_line(tmp_path, capsys, call, argv, flag):
    with pytest.raises(poscon.ScenarioError) as e:
        call(tmp_path)
    assert isinstance(e.value, ValueError)
    argv = [a.replace("{bad}", str(tmp_path / "bad.toml")) for a in argv]
    capsys.readouterr()
    assert cli(argv) == 2
    said = capsys.readouterr().err.strip()
    expected = str(e.value) if flag is None else f"{flag}: {e.value.problem}"
    assert said == f"poscon {argv[0]}: error: {expected}"
    if flag is not None:
        assert e.value.where == flag.lstrip("-")  # Python names the argument


def test_design_error_is_the_command_lines(capsys, tmp_path):
    with pytest.raises(poscon.DesignError) as e:
        poscon.design("paper")
    assert cli(["design", "paper", "-o", str(tmp_path / "d.json")]) == 1
    assert capsys.readouterr().err.strip() == f"poscon design: {e.value}"
    assert (e.value.agent, e.value.value) == (3, 1.0)


def test_the_bad_file_error_names_file_field_and_agent(tmp_path):
    with pytest.raises(poscon.ScenarioError) as e:
        poscon.load(bad_scenario(tmp_path))
    assert str(tmp_path / "bad.toml") in e.value.where and "graph 'G1': edges" in e.value.where
    assert "unknown agent 9" in e.value.problem
