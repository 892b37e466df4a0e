"""``poscon.check``: every hypothesis of the paper on a scenario, as a CheckReport."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from poscon import _faults, _inputs

if TYPE_CHECKING:
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario
    from poscon.shared.theory.checks import CheckReport


def check(scenario: "Scenario | str | Path", design: "Design | str | Path | None" = None,
          faults: Any = None, *, method: str = "lp") -> "CheckReport":
    """Check every hypothesis of the paper, and the gains and mu a run would use.

    The gains audited: ``design`` (a Design, or a design.json path) if given, else the scenario's
    given K1/K3 where it has them and gains designed by ``method`` ("lp" or "paper-lmi") where it
    does not. ``faults``: a fault plan (or its TOML path; default the scenario's ``[[fault]]``
    tables) whose checks (``faults.positivity``, ``faults.bound``) are added to the report.
    README "Checks" lists every check id, its value and when it passes."""
    from poscon.shared.theory.checks import run_checks
    from poscon.shared.theory.design import METHODS

    _inputs.one_of("method", method, METHODS)
    sc = _inputs.scenario(scenario)
    d = _inputs.given_design(design, sc)
    path = _inputs.design_file(design)
    source = f"design file {path}" if path is not None else "design given to poscon.check"
    report = run_checks(sc, d, design_source=source, method=method)
    return _faults.with_fault_checks(report, sc, d, faults)
