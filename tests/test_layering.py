"""The layering written in shared/__init__.py, enforced: each module imported in a fresh interpreter."""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys

import pytest

import poscon.shared

WIRE = {"poscon.shared.wire.codec", "poscon.shared.transport.zenoh_bus"}  # may import msgpack / zenoh
NETWORK = ("zenoh", "msgpack", "rerun")
SOLVERS = ("cvxpy", "scipy", "rerun")
AGENT_SIDE = ["poscon.agents.follower", "poscon.agents.leader", "poscon.shared.model.scenario", "poscon.shared.model.graphs",
              "poscon.shared.sim.laws", "poscon.shared.model.gains", "poscon.shared.transport.zenoh_bus", "poscon.shared.cli.options",
              "poscon.shared.wire.keys", "poscon.shared.wire.messages", "poscon.shared.wire.codec"]


def shared_modules() -> list[str]:
    return sorted(m.name for m in pkgutil.walk_packages(poscon.shared.__path__, "poscon.shared.")
                  if not m.name.startswith("poscon.shared.model.builtin"))


def imported_after(module: str) -> set[str]:
    code = f"import importlib, json, sys; importlib.import_module({module!r}); print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return {m.split(".")[0] for m in json.loads(out.stdout)}


@pytest.mark.parametrize("module", [m for m in shared_modules() if m not in WIRE])
def test_pure_core_opens_no_network_library(module):
    loaded = imported_after(module)
    assert not loaded & set(NETWORK), f"{module} imports {sorted(loaded & set(NETWORK))}"
    assert "cvxpy" not in loaded, f"{module} imports cvxpy at import time (import it inside functions)"


@pytest.mark.parametrize("module", AGENT_SIDE)
def test_agent_side_stays_light(module):
    try:
        __import__(module)
    except ModuleNotFoundError:
        pytest.skip(f"{module} not present")
    loaded = imported_after(module)
    assert not loaded & set(SOLVERS), f"{module} imports {sorted(loaded & set(SOLVERS))}"


def test_no_bare_top_level_packages():
    """The code folders are importable only as poscon.*, never as bare `shared`, `agents`, ..."""
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    offenders = []
    for path in (p for folder in ("shared", "agents", "coordinator", "deploy") for p in (root / folder).rglob("*.py")):
        for line in path.read_text(encoding="utf-8").splitlines():
            s = line.strip()
            if s.startswith(("import shared", "from shared", "import agents", "from agents",
                             "import coordinator", "from coordinator")):
                offenders.append(f"{path}: {s}")
    assert not offenders, offenders
