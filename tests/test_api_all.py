"""The public namespace: ``poscon.__all__`` is exactly README's "Python API" table, every name is
the real object, and ``import poscon`` (which every agent process runs first) stays light."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import poscon
from poscon.coordinator.cli import COMMANDS

README = Path(__file__).resolve().parents[1] / "README.md"
HEAVY = ("numpy", "scipy", "cvxpy", "clarabel", "matplotlib", "rerun", "zenoh", "msgpack", "pandas")


def readme_names() -> list[str]:
    text = README.read_text(encoding="utf-8")
    section = text.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^\| `(\w+)", section, flags=re.MULTILINE)


def loaded_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", f"{code}\nimport json, sys; print(json.dumps(sorted(sys.modules)))"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return {m.split(".")[0] for m in json.loads(out.stdout.splitlines()[-1])}


def test_all_is_exactly_the_documented_table():
    documented = readme_names()
    assert len(documented) == len(set(documented)), "a name is listed twice in README"
    assert len(poscon.__all__) == len(set(poscon.__all__))
    assert sorted(poscon.__all__) == sorted(documented)


def test_every_public_name_resolves_and_dir_lists_it():
    for name in poscon.__all__:
        assert getattr(poscon, name) is not None
    assert set(poscon.__all__) <= set(dir(poscon))
    with pytest.raises(AttributeError, match="no attribute 'simulator'"):
        poscon.simulator  # noqa: B018


def test_public_objects_are_the_real_ones():
    sc = poscon.load("paper-repaired")
    assert isinstance(sc, poscon.Scenario)
    d = poscon.design(sc)
    assert isinstance(d, poscon.Design)
    report = poscon.check(sc, d)
    assert isinstance(report, poscon.CheckReport) and all(isinstance(c, poscon.CheckResult) for c in report)
    assert isinstance(poscon.simulate(sc, design=d, steps=5), poscon.Trajectory)


def test_exception_tree():
    for name in ("ScenarioError", "DesignError", "SolverError", "ProtocolError", "RunError"):
        assert issubclass(getattr(poscon, name), poscon.PosconError)
    assert issubclass(poscon.ScenarioError, ValueError) and issubclass(poscon.ProtocolError, ValueError)
    assert issubclass(poscon.SolverError, RuntimeError) and issubclass(poscon.RunError, RuntimeError)


def test_import_poscon_loads_nothing_heavy():
    assert not loaded_after("import poscon") & set(HEAVY)
    # the exception tree and a light function reference do not pull anything in either
    assert not loaded_after("import poscon\nposcon.ScenarioError, poscon.RunError, poscon.load") & set(HEAVY)


def test_agent_processes_stay_light_through_poscon():
    loaded = loaded_after("import poscon.agents.process")
    assert not loaded & {"scipy", "cvxpy", "matplotlib", "rerun", "pandas"}


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_help_imports_no_numerics(command):
    """``poscon [COMMAND] --help`` answers from argparse alone: nothing numeric is imported."""
    argv = ["--help"] if command is None else [command, "--help"]
    code = (f"import contextlib, io\nfrom poscon.coordinator.cli import main\n"
            f"with contextlib.redirect_stdout(io.StringIO()):\n"
            f"    try:\n        main({argv!r})\n    except SystemExit:\n        pass")
    assert not loaded_after(code) & set(HEAVY)
