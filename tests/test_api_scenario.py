"""``poscon.load``, ``poscon.Scenario`` and ``poscon.generate``: the same scenarios and the same
errors as the command line."""

from __future__ import annotations

import dataclasses

import pytest
from numpy.testing import assert_array_equal

import poscon
from poscon.coordinator.cli import main as cli


def cli_error(capsys, argv: list[str]) -> tuple[int, str]:
    rc = cli(argv)
    return rc, capsys.readouterr().err.strip()


def same_model(a: poscon.Scenario, b: poscon.Scenario) -> None:
    assert (a.name, a.steps, a.controller, a.mu, a.seed, a.ids) == (b.name, b.steps, b.controller, b.mu, b.seed, b.ids)
    assert_array_equal(a.leader.A, b.leader.A)
    for f, g in zip(a.followers, b.followers):
        for m in ("A", "B", "C"):
            assert_array_equal(getattr(f, m), getattr(g, m))
    assert a.graphs == b.graphs and a.switching == b.switching


@pytest.mark.parametrize("name", ["paper", "paper-repaired", "paper-copositive"])
def test_builtins_load_by_name(name):
    sc = poscon.load(name)
    assert isinstance(sc, poscon.Scenario) and sc.name == name and sc.N >= 2


def test_a_file_loads_as_the_builtin_it_copies(tmp_path):
    from importlib import resources

    text = resources.files("poscon.shared.model.builtin").joinpath("paper.toml").read_text(encoding="utf-8")
    path = tmp_path / "mine.toml"
    path.write_text(text, encoding="utf-8")
    same_model(poscon.load(path), poscon.load("paper"))
    same_model(poscon.load(str(path)), poscon.load("paper"))


def test_scenario_is_frozen_and_replace_gives_a_validated_variant():
    sc = poscon.load("paper-repaired")
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.mu = 0.2  # type: ignore[misc]
    v = sc.replace(mu=0.1, steps=50)
    assert (v.mu, v.steps) == (0.1, 50) and (sc.mu, sc.steps) == (0.165, 1000)
    with pytest.raises(poscon.ScenarioError, match="mu: must be a positive number"):
        sc.replace(mu=-1.0)
    with pytest.raises(poscon.ScenarioError, match="unknown field 'bogus'"):
        sc.replace(bogus=1)


def test_load_errors_are_the_command_lines(capsys, tmp_path):
    with pytest.raises(poscon.ScenarioError) as e:
        poscon.load("no-such-scenario")
    assert cli_error(capsys, ["check", "no-such-scenario"]) == (2, f"poscon check: error: {e.value}")
    assert "built-ins: paper, paper-copositive, paper-repaired" in str(e.value)
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\nsteps = [", encoding="utf-8")
    with pytest.raises(poscon.ScenarioError) as e:
        poscon.load(bad)
    assert str(bad) in str(e.value) and "not valid TOML" in str(e.value)
    assert cli_error(capsys, ["design", str(bad)]) == (2, f"poscon design: error: {e.value}")
    with pytest.raises(poscon.ScenarioError, match="expected a Scenario, a built-in name or a TOML path"):
        poscon.load(3)  # type: ignore[arg-type]


def test_generate_is_seeded_and_equals_the_command_line(tmp_path, capsys):
    a = poscon.generate(7, seed=11, sizes=(1, 3, 5), out=tmp_path / "api.toml")
    b = poscon.generate(7, seed=11, sizes=[1, 3, 5])
    same_model(a, b)
    assert {f.n for f in a.followers} <= {1, 3, 5} and a.N == 7
    assert cli(["generate", "7", "--seed", "11", "--sizes", "1,3,5", "-o", str(tmp_path / "cli.toml")]) == 0
    assert (tmp_path / "api.toml").read_bytes() == (tmp_path / "cli.toml").read_bytes()
    assert poscon.check(a).ok  # every hypothesis holds by construction


def test_generate_can_break_one_hypothesis():
    sc = poscon.generate(6, seed=4, violate="stabilizable")
    failed = {c.id for c in poscon.check(sc).failed()}
    assert "follower.positively_stabilizable" in failed


@pytest.mark.parametrize("kwargs,argv,field", [
    ({"followers": 0}, ["0"], "followers"),
    ({"followers": 3, "steps": 0}, ["3", "--steps", "0"], "--steps"),
    ({"followers": 3, "graphs": 0}, ["3", "--graphs", "0"], "--graphs"),
    ({"followers": 3, "dwell": 0}, ["3", "--dwell", "0"], "--dwell"),
    ({"followers": 3, "seed": -1}, ["3", "--seed", "-1"], "--seed"),
    ({"followers": 3, "sizes": (0, 3)}, ["3", "--sizes", "0,3"], "--sizes"),
])
def test_generate_rejects_what_the_command_line_rejects(capsys, kwargs, argv, field):
    with pytest.raises(poscon.ScenarioError) as e:
        poscon.generate(**kwargs)
    assert cli_error(capsys, ["generate", *argv]) == (2, f"poscon generate: error: {field}: {e.value.problem}")


def test_generate_rejects_unknown_choices():
    with pytest.raises(poscon.ScenarioError, match="violate: expected one of 'nonnegative'"):
        poscon.generate(3, violate="everything")
    with pytest.raises(poscon.ScenarioError, match="switching: expected one of 'periodic', 'random'"):
        poscon.generate(3, switching="sometimes")
    with pytest.raises(poscon.ScenarioError, match="followers: expected an integer"):
        poscon.generate(2.5)  # type: ignore[arg-type]
