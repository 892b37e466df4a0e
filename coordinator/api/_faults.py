"""Fault plans at the API's entry: a FaultPlan, its TOML path, or the scenario's own ``[[fault]]``
tables; their realization for one run; their checks beside the others."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

from poscon.shared.errors import ScenarioError

if TYPE_CHECKING:
    import numpy as np

    from poscon.shared.model.fault_realization import FaultRealization
    from poscon.shared.model.faults import FaultPlan
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario
    from poscon.shared.theory.checks import CheckReport


def plan(spec: Any, sc: "Scenario") -> "FaultPlan | None":
    """The plan given (a FaultPlan, or a TOML file of ``[[fault]]`` tables), else the scenario's."""
    from poscon.shared.model.faults import FaultPlan, load_faults

    if spec is None:
        return sc.faults
    if isinstance(spec, FaultPlan):
        return spec
    if isinstance(spec, (str, Path)):
        return load_faults(spec, sc)
    raise ScenarioError("faults", f"expected a FaultPlan or a plan's TOML path, found {type(spec).__name__}")


def chosen(sc: "Scenario", faults: Any, faults_from: "str | Path | None") -> "FaultPlan | None":
    """The plan a run applies: ``faults`` (else the scenario's), None when it replays the faults a
    run directory recorded (``faults_from``) instead."""
    if faults_from is None:
        return plan(faults, sc)
    if faults is not None:
        raise ScenarioError("faults_from", "a run's recorded faults replace a plan: give one of the two")
    return None


def realization(sc: "Scenario", sigma: "np.ndarray", seed: int | None, chosen_plan: "FaultPlan | None",
                faults_from: "str | Path | None") -> "FaultRealization | None":
    """What the run's links and followers go through: the plan's realization for this switching
    signal and seed, or the one a run directory recorded (``faults_from``), or None."""
    if faults_from is not None:
        from poscon.shared.record.rundir import faults_from_run_dir

        return faults_from_run_dir(faults_from, sc, sigma)
    if chosen_plan is None:
        return None
    from poscon.shared.model.fault_realization import realize

    return realize(chosen_plan, sc, sigma, seed)


def with_fault_checks(report: "CheckReport", sc: "Scenario", design: "Design | None", faults: Any) -> "CheckReport":
    """The report with the plan's checks (``theory.fault_checks``) appended; as it was without a plan."""
    p = plan(faults, sc)
    if p is None:
        return report
    from poscon.shared.theory.fault_checks import fault_checks

    P0 = design.P0 if design is not None else None
    return dataclasses.replace(report, checks=report.checks + fault_checks(sc, report.mu.value, p, P0=P0))
