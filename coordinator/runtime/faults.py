"""A distributed run's planned faults: the plan of the run, its realization, what each grant carries.

``run_plan`` picks the plan (``--faults PLAN`` replaces the scenario's own ``[[fault]]`` tables, as
in ``poscon simulate``) and refuses what the runtime does not do yet (crash, freeze); the clock
realizes it once for the run's switching signal and seed -- the call the simulator's caller makes
(``fault_realization.realize``) -- and sends each open step's drops and delays with its grants
(``PlannedFaults.masks``). The recorder keeps the realization's record arrays (``trajectory.npz``)
and hands the Rerun sink each block's part of them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from poscon.shared.errors import ScenarioError
from poscon.shared.model.fault_realization import FaultRealization, graph_link_rows, realize
from poscon.shared.model.faults import Crash, FaultPlan, Freeze, load_faults
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import switching_signal
from poscon.shared.wire.messages import MAX_GRANT_FAULT_BYTES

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
    """A realization as the clock sends it: the link masks of a range of steps (``Grant``)."""

    def __init__(self, real: FaultRealization, sc: Scenario, T: int, sigma: np.ndarray) -> None:
        if real.T != T or not np.array_equal(real.sigma, sigma):
            raise ScenarioError("faults", f"the realization covers {real.T} steps of another switching signal, "
                                          f"not this run's {T}")
        for p, g in enumerate(sc.graphs):
            if not np.array_equal(real.links[p], graph_link_rows(g)):  # the masks' bit order
                raise ScenarioError("faults", f"the realization was made for other graphs (graph {g.name!r})")
        if real.has_absence:
            raise ScenarioError("faults", "absent followers (crash) are not supported by the distributed "
                                          "runtime yet")
        self.real = real
        # a step's masks take at most this many bytes (drops, delays and one byte per delay)
        widest = max((len(L) + 7) // 8 for L in real.links) if real.links else 0
        busiest = int(np.max(np.diff(real.delay_offsets), initial=0))
        self.steps_per_grant = max(1, MAX_GRANT_FAULT_BYTES // (2 * widest + busiest + 8))
        """Most steps whose masks one grant carries (the clock opens fewer if need be)."""

    def limit(self, first: int, upto: int) -> int:
        """upto, or less so that the grant's masks stay within MAX_GRANT_FAULT_BYTES."""
        return min(upto, first + self.steps_per_grant - 1)

    def masks(self, first: int, last: int) -> tuple[tuple[int, ...], tuple[tuple[int, tuple[int, ...]], ...]]:
        """(drops, delays) of steps first..last, as the Grant carries them (empty: none)."""
        r = self.real
        drops: tuple[int, ...] = ()
        delays: tuple[tuple[int, tuple[int, ...]], ...] = ()
        at = (r.drop_offsets[first:last + 2] - r.drop_offsets[first]).tolist()  # rows of step first + s: at[s]:at[s+1]
        if at[-1]:
            pos = r.drop_pos[r.drop_offsets[first]:r.drop_offsets[last + 1]].tolist()
            drops = tuple(sum(1 << b for b in pos[a:z]) for a, z in zip(at, at[1:]))
        at = (r.delay_offsets[first:last + 2] - r.delay_offsets[first]).tolist()
        if at[-1]:
            rows = slice(r.delay_offsets[first], r.delay_offsets[last + 1])
            pos, d = r.delay_pos[rows].tolist(), r.delays[rows, 3].tolist()
            delays = tuple(_delay_mask(pos[a:z], d[a:z]) for a, z in zip(at, at[1:]))
        return drops, delays


def _delay_mask(pos: list[int], d: list[int]) -> tuple[int, tuple[int, ...]]:
    """(mask, d of each set bit ascending) of one step's delay rows."""
    order = sorted(range(len(pos)), key=pos.__getitem__)
    return sum(1 << pos[n] for n in order), tuple(d[n] for n in order)
