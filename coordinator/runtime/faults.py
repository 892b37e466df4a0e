"""A distributed run's planned faults: the plan of the run, its realization, what each grant carries.

``run_plan`` picks the plan (``--faults PLAN`` replaces the scenario's own ``[[fault]]`` tables, as
in ``poscon simulate``); the clock realizes it once for the run's switching signal and seed -- the
call the simulator's caller makes (``fault_realization.realize``) -- and sends each open step's
drops and delays with its grants (``PlannedFaults.masks``; the links of a crashed follower count
as dropped while it is absent). The recorder keeps the realization's record arrays
(``trajectory.npz``) and hands the Rerun sink each block's part of them. Crashes and freezes are
carried out by the followers themselves (``--crash-at``, ``--freeze-at``: the launcher passes
them, ``agent_fault_argv``) and restarts by the launcher.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from poscon.shared.errors import ScenarioError
from poscon.shared.model.fault_realization import FaultRealization, absences, graph_link_rows, realize
from poscon.shared.model.faults import FaultPlan, Freeze, load_faults
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import switching_signal
from poscon.shared.wire.messages import MAX_GRANT_FAULT_BYTES

def run_plan(sc: Scenario, path: str | Path | None) -> FaultPlan | None:
    """The plan of a run: the file given, else the scenario's ``[[fault]]`` tables, else None.

    Raises ``ScenarioError`` naming the file, the fault and the field for a bad plan (the parser
    does that)."""
    return load_faults(path, sc) if path is not None else sc.faults


def agent_fault_argv(plan: FaultPlan | None, T: int, fid: int, resume: int = 0) -> list[str]:
    """The flags that make follower ``fid`` carry out its part of the plan from step ``resume`` on:
    ``--crash-at K`` at the start of each of its absences, ``--freeze-at K:SECONDS`` per freeze."""
    if plan is None:
        return []
    out: list[str] = []
    for i, start, _ in absences(plan, T).tolist():
        if i == fid and start >= resume:
            out += ["--crash-at", str(start)]
    for f in plan.faults:
        if isinstance(f, Freeze) and f.agent == fid and resume <= f.step < T:
            out += ["--freeze-at", f"{f.step}:{f.seconds!r}"]
    return out


def crashers(plan: FaultPlan | None, T: int) -> frozenset[int]:
    """The followers the plan crashes within T steps."""
    return frozenset() if plan is None else frozenset(int(i) for i in absences(plan, T)[:, 0])


def restarts(plan: FaultPlan | None, T: int) -> dict[int, list[int]]:
    """follower -> the steps at which it resumes after a crash (absences that end before T)."""
    out: dict[int, list[int]] = {}
    if plan is not None:
        for i, _, stop in absences(plan, T).tolist():
            if stop < T:
                out.setdefault(i, []).append(stop)
    return out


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
        self.real = real
        self.lost: list[list[int]] = []
        """[i, from, to] of followers the clock declared lost (--on-agent-loss continue): their links
        count as dropped at the steps from <= k < to (to = T + 1 while they stay away)."""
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
        if r.has_absence or self.lost:
            drops = self._with_absences(first, last, drops)
        return drops, delays

    def lose(self, i: int, k: int) -> None:
        """Follower i is lost from step k on (until ``back``)."""
        self.lost.append([i, k, self.real.T + 1])

    def back(self, i: int, k: int) -> None:
        """Follower i, lost, resumes at step k."""
        for row in self.lost:
            if row[0] == i and row[2] > self.real.T:
                row[2] = k

    def _lost_at(self, k: int) -> list[int]:
        return [i for i, a, b in self.lost if a <= k < b]

    def _with_absences(self, first: int, last: int, drops: tuple[int, ...]) -> tuple[int, ...]:
        """``drops`` with the links of the followers absent at each step set (a crashed follower
        neither sends nor is waited for)."""
        r = self.real
        hit = []
        for s in range(last - first + 1):
            k = first + s
            pos = r.dropped_positions(k).tolist() if len(r.absent_at(k)) else []
            who = self._lost_at(k) if self.lost else []
            if who:
                L = r.links[r.sigma[k]]
                pos = sorted(set(pos) | set(np.flatnonzero(np.isin(L[:, 0], who) | np.isin(L[:, 1], who)).tolist()))
            if pos:
                hit.append((s, pos))
        if not hit:
            return drops
        out = list(drops) if drops else [0] * (last - first + 1)
        for s, pos in hit:
            out[s] |= sum(1 << b for b in pos)
        return tuple(out)


def _delay_mask(pos: list[int], d: list[int]) -> tuple[int, tuple[int, ...]]:
    """(mask, d of each set bit ascending) of one step's delay rows."""
    order = sorted(range(len(pos)), key=pos.__getitem__)
    return sum(1 << pos[n] for n in order), tuple(d[n] for n in order)
