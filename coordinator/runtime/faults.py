"""A distributed run's planned faults: the plan of the run, its realization, what each grant carries.

``run_plan`` picks the plan (``--faults PLAN`` replaces the scenario's own ``[[fault]]`` tables, as
in ``poscon simulate``) and refuses what the runtime does not do yet (crash, freeze); the clock
realizes it once for the run's switching signal and seed -- the call the simulator's caller makes
(``fault_realization.realize``) -- and sends each open step's drops and delays with its grants
(``PlannedFaults.rows``). The recorder keeps the realization's record arrays (``trajectory.npz``)
and hands the Rerun sink each block's part of them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from poscon.shared.errors import ScenarioError
from poscon.shared.model.fault_realization import FaultRealization, realize
from poscon.shared.model.faults import Crash, FaultPlan, Freeze, load_faults
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import switching_signal
from poscon.shared.wire.messages import MAX_GRANT_FAULTS

UNSUPPORTED = (Crash, Freeze)
"""Fault kinds a distributed run refuses: they need the runtime to lose and regain an agent."""


def run_plan(sc: Scenario, path: str | Path | None) -> FaultPlan | None:
    """The plan of a run: the file given, else the scenario's ``[[fault]]`` tables, else None.

    Raises ``ScenarioError`` naming the file, the fault and the field for a bad plan (the parser
    does that) and for a kind the runtime does not support."""
    plan = load_faults(path, sc) if path is not None else sc.faults
    if plan is None:
        return None
    for f in plan.faults:
        if isinstance(f, UNSUPPORTED):
            also = " (poscon simulate --faults models it)" if f.kind == "crash" else ""
            raise ScenarioError(f"{plan.source}: fault #{f.number} ({f.kind}): kind",
                                f"a {f.kind} is not supported by the distributed runtime yet{also}; "
                                "drop, bernoulli, gilbert and delay faults are")
    return plan


def run_realization(plan: FaultPlan, sc: Scenario, T: int, seed: int | None) -> FaultRealization:
    """The plan's realization for the run of T steps with ``seed`` (None: the scenario's)."""
    return realize(plan, sc, switching_signal(sc, T, seed), seed)


class PlannedFaults:
    """A realization as the clock sends it: the drop and delay rows of a range of steps."""

    def __init__(self, real: FaultRealization, sc: Scenario, T: int, sigma: np.ndarray) -> None:
        if real.T != T or not np.array_equal(real.sigma, sigma):
            raise ScenarioError("faults", f"the realization covers {real.T} steps of another switching signal, "
                                          f"not this run's {T}")
        if real.has_absence:
            raise ScenarioError("faults", "absent followers (crash) are not supported by the distributed "
                                          "runtime yet")
        self.real = real
        # rows before step k: the fault rows of steps first..last are [count[first], count[last + 1])
        self.count = np.asarray(real.drop_offsets) + np.asarray(real.delay_offsets)
        busiest = int(np.max(np.diff(self.count), initial=0))
        if busiest > MAX_GRANT_FAULTS:
            raise ScenarioError("faults", f"the plan drops or delays {busiest} links at one step; a grant "
                                          f"carries at most MAX_GRANT_FAULTS = {MAX_GRANT_FAULTS}")

    def limit(self, first: int, upto: int) -> int:
        """The last step <= upto such that steps first.. carry at most MAX_GRANT_FAULTS rows
        (never below first: one step always fits)."""
        last = min(upto, self.real.T - 1)
        if last < first or self.count[last + 1] - self.count[first] <= MAX_GRANT_FAULTS:
            return upto
        fits = int(np.searchsorted(self.count, self.count[first] + MAX_GRANT_FAULTS, side="right")) - 2
        return max(first, fits)

    def rows(self, first: int, last: int) -> tuple[tuple[tuple[int, int, int], ...], tuple[tuple[int, int, int, int], ...]]:
        """(drops, delays) of steps first..last (the Grant fields)."""
        r = self.real
        d = r.drops[r.drop_offsets[first]:r.drop_offsets[last + 1]]
        e = r.delays[r.delay_offsets[first]:r.delay_offsets[last + 1]]
        return tuple(map(tuple, d.tolist())), tuple(map(tuple, e.tolist()))
