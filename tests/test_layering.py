"""The layering of ARCHITECTURE.md, enforced.

- Between poscon's own packages: import-linter checks the contracts in pyproject.toml (a layer
  imports only layers below it), so an upward import anywhere fails this file.
- Third-party weight: each module is imported in a fresh interpreter and what it loaded is read
  from ``sys.modules``: the pure core loads no zenoh, msgpack or rerun (and cvxpy only inside the
  functions that solve LMIs); whatever an agent process imports loads no solver, viewer or plotter.
"""

from __future__ import annotations

import json
import os
import pkgutil
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import poscon.agents
import poscon.shared

ROOT = Path(__file__).resolve().parents[1]
WIRE = {"poscon.shared.wire.codec", "poscon.shared.transport.zenoh_bus"}
"""The only modules that may import msgpack (the codec) and zenoh (the bus)."""
NETWORK = ("zenoh", "msgpack", "rerun")
HEAVY = ("cvxpy", "scipy", "rerun", "matplotlib", "pandas")
"""What an agent process never loads: solvers, the viewer, plotting, data frames."""


def modules(pkg) -> list[str]:
    return sorted(m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")
                  if not m.name.startswith("poscon.shared.model.builtin"))


def imported_after(module: str) -> set[str]:
    """Every module (full dotted names) loaded by importing ``module`` in a fresh interpreter."""
    code = f"import importlib, json, sys; importlib.import_module({module!r}); print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return set(json.loads(out.stdout))


def tops(names: set[str]) -> set[str]:
    return {m.split(".")[0] for m in names}


def assemble(tmp: Path) -> Path:
    """The ``poscon`` package as installed (coordinator/api/ is ``poscon``, the code folders its
    sub-packages), copied into ``tmp``: import-linter reads a package from one directory tree, which
    an editable install does not have (its sub-packages are mapped from other folders)."""
    skip = shutil.ignore_patterns("__pycache__", "*.pyc")
    pkg = tmp / "poscon"
    shutil.copytree(ROOT / "coordinator" / "api", pkg, ignore=skip)
    for folder in ("shared", "agents"):
        shutil.copytree(ROOT / folder, pkg / folder, ignore=skip)
    shutil.copytree(ROOT / "coordinator", pkg / "coordinator", ignore=shutil.ignore_patterns("__pycache__", "api"))
    return tmp


def test_import_contracts_hold(tmp_path):
    """import-linter on the source tree, with the contracts of pyproject.toml."""
    tree = assemble(tmp_path)
    cp = subprocess.run([str(Path(sys.executable).with_name("lint-imports")), str(ROOT / "pyproject.toml"),
                         "--no-cache"], capture_output=True, text=True, timeout=300, cwd=tree,
                        env={**os.environ, "PYTHONPATH": str(tree)})
    assert cp.returncode == 0 and " 0 broken" in cp.stdout, cp.stdout[-4000:] + cp.stderr[-2000:]


@pytest.mark.parametrize("module", [m for m in modules(poscon.shared) if m not in WIRE])
def test_pure_core_opens_no_network_library(module):
    loaded = tops(imported_after(module))
    assert not loaded & set(NETWORK), f"{module} imports {sorted(loaded & set(NETWORK))}"
    assert "cvxpy" not in loaded, f"{module} imports cvxpy at import time (import it inside functions)"


@pytest.mark.parametrize("module", modules(poscon.agents))
def test_agent_side_stays_light(module):
    """Everything an agent module pulls in, transitively (the shared modules it uses included)."""
    loaded = imported_after(module)
    assert not tops(loaded) & set(HEAVY), f"{module} imports {sorted(tops(loaded) & set(HEAVY))}"
    above = sorted(m for m in loaded if m.startswith(("poscon.coordinator", "poscon.shared.theory")))
    assert not above, f"{module} loads {above}"


def test_no_bare_top_level_packages():
    """The code folders are importable only as poscon.*, never as bare `shared`, `agents`, ..."""
    offenders = []
    for path in (p for folder in ("shared", "agents", "coordinator", "deploy") for p in (ROOT / folder).rglob("*.py")):
        for line in path.read_text(encoding="utf-8").splitlines():
            s = line.strip()
            if s.startswith(("import shared", "from shared", "import agents", "from agents",
                             "import coordinator", "from coordinator")):
                offenders.append(f"{path}: {s}")
    assert not offenders, offenders
