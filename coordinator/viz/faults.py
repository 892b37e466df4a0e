"""A run's faults in the Rerun view: the fault view ``log_block`` takes, and the per-output state
that turns it into graph rows, event lines and the gaps of absent followers.

The fault record of a run (``model.fault_realization``; the ``fault_*`` arrays of ``trajectory.npz``)::

    drops   (D, 3) [k, j, i]         link j -> i in use at step k and not used (planned, or lost)
    delays  (E, 4) [k, j, i, d]      follower i used w_j(k - d) at step k
    absent  (A, 3) [i, start, stop]  follower i absent for steps [start, stop): it holds its state,
                                     and every link into and out of it is dropped

``FaultRecord(arrays).block(first, stop)`` cuts it into the ``BlockFaults`` of one ``log_block``
call. The recorder of a live run and ``poscon replay`` both feed the sink this way, so a replay
shows what the live view showed. ``RerunSink.mark_link`` (a link's state from a step on) and
``RerunSink.fault_event`` (a line for what the record does not hold: a freeze, a late message)
add to it.

``FaultTracker`` (one per output) follows the faults step by step: it reports the steps where the
set of unused links or of absent followers changes (the encoder draws one graph row there, however
many links changed), one event line per step and kind (links named, the first ``MAX_LINKS_SHOWN``),
and the steps of each absent follower, whose series are not logged there (a recursive ``Clear``
where its absence starts makes the viewer break its lines instead of bridging the gap).

Importing this module imports numpy only.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import numpy as np

from poscon.shared.model.fault_realization import complete_record

NO_GRAPH = -1
"""sigma of the final step T in ``log_block``: no graph is used there (nor drawn)."""

Link = tuple[int, int]
"""(j, i): follower i hears j (0: the leader)."""

FAULT_LEVELS: dict[str, str] = {
    "drop": "WARN", "restore": "INFO", "delay": "WARN", "crash": "ERROR", "rejoin": "INFO",
    "freeze": "WARN", "late": "WARN",
}
"""Event kinds and their ``TextLog`` level. The record gives drop, restore, delay, crash and rejoin
lines by itself; ``fault_event`` adds a line of any kind."""
MAX_LINKS_SHOWN = 6
"""Links named in one event line; the rest are counted."""
MAX_FAULT_LINES = 10_000
"""Fault event lines per output; beyond this the graph view alone shows the changes."""

_EMPTY3 = np.zeros((0, 3), dtype=np.int64)
_EMPTY4 = np.zeros((0, 4), dtype=np.int64)


class BlockFaults(NamedTuple):
    """The fault record of the steps of one ``log_block`` call (rows of other steps are ignored)."""

    drops: np.ndarray
    """(D, 3) [k, j, i]."""
    delays: np.ndarray
    """(E, 4) [k, j, i, d]."""
    absent: np.ndarray
    """(A, 3) [i, start, stop]: the absences that touch the call's steps (stop == first included:
    the follower rejoins there)."""


class FaultRecord:
    """A run's fault record, cut into the ``BlockFaults`` of consecutive ``log_block`` calls."""

    def __init__(self, arrays: Mapping[str, np.ndarray]) -> None:
        drops, delays, absent = (np.asarray(a, dtype=np.int64) for a in complete_record(arrays).values())
        self.drops = drops[np.argsort(drops[:, 0], kind="stable")]
        self.delays = delays[np.argsort(delays[:, 0], kind="stable")]
        self.absent = absent.reshape(-1, 3)

    def block(self, first: int, stop: int) -> BlockFaults | None:
        """The faults of steps first .. stop-1, or None when there are none (log_block's default)."""
        dk, ek = self.drops[:, 0], self.delays[:, 0]
        d = self.drops[np.searchsorted(dk, first):np.searchsorted(dk, stop)]
        e = self.delays[np.searchsorted(ek, first):np.searchsorted(ek, stop)]
        a = self.absent[(self.absent[:, 1] < stop) & (self.absent[:, 2] >= first)]
        if not (len(d) or len(e) or len(a)):
            return None
        return BlockFaults(d, e, a)


def checked(faults: BlockFaults, lo: int, hi: int) -> BlockFaults:
    """Copies of the rows of steps lo .. hi-1 (absences touching them). Raises ValueError for arrays
    of the wrong shape."""
    out = []
    for name, a, cols in (("drops", faults.drops, 3), ("delays", faults.delays, 4), ("absent", faults.absent, 3)):
        a = np.asarray(a)
        if a.size == 0:
            out.append(_EMPTY4 if cols == 4 else _EMPTY3)
            continue
        if a.ndim != 2 or a.shape[1] != cols or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"faults.{name}: expected integer rows of {cols} columns, found {a.dtype} {a.shape}")
        keep = (a[:, 1] < hi) & (a[:, 2] >= lo) if name == "absent" else (a[:, 0] >= lo) & (a[:, 0] < hi)
        out.append(a[keep].astype(np.int64))
    return BlockFaults(*out)


class FaultSteps(NamedTuple):
    """What one block's faults change in the view."""

    changes: list[tuple[int, frozenset[Link], frozenset[int]]]
    """(k, links not used, absent followers) at each step where either set changes, in step order."""
    events: list[tuple[int, str, str]]
    """(k, level, text) event lines."""
    hidden: dict[int, np.ndarray]
    """follower id -> (n,) bool: the block's rows of steps where it is absent (not logged)."""
    clears: dict[int, list[int]]
    """follower id -> steps in this block where an absence starts (a Clear there)."""


NOTHING = FaultSteps([], [], {}, {})


def links_text(links: Sequence[Link], suffix: Sequence[str] | None = None) -> str:
    """'2 → 3' or '2 → 3, 4 → 5 (+2 more)' (sorted by the caller)."""
    parts = [f"{j} → {i}" + (suffix[n] if suffix else "") for n, (j, i) in enumerate(links[:MAX_LINKS_SHOWN])]
    more = f" (+{len(links) - MAX_LINKS_SHOWN} more)" if len(links) > MAX_LINKS_SHOWN else ""
    return ", ".join(parts) + more


def link_line(k: int, links: Sequence[Link], what: str) -> str:
    """'step 25: link 2 → 3 dropped' / 'step 25: links 2 → 3, 1 → 4 dropped'."""
    return f"step {k}: link{'s' if len(links) > 1 else ''} {links_text(links)} {what}"


def delay_line(k: int, links: Sequence[Link], d: Mapping[Link, int]) -> str:
    """'step 100: link 1 → 2 delayed by d = 2: follower 2 uses w1(k − 2)' (several: each with its d)."""
    if len(links) == 1:
        (j, i), = links
        state = "x0" if j == 0 else f"w{j}"
        return f"step {k}: link {j} → {i} delayed by d = {d[j, i]}: follower {i} uses {state}(k − {d[j, i]})"
    return (f"step {k}: links {links_text(links, [f' (d = {d[x]})' for x in links])} delayed: each "
            "receiver uses its sender's state of step k − d")


class FaultTracker:
    """The fault state of one output, carried from block to block in step order."""

    def __init__(self, arcs: Sequence[Sequence[Link]]) -> None:
        self._in_use = [frozenset(a) for a in arcs]
        self._marks: list[tuple[int, Link, bool]] = []
        """mark_link calls not yet applied (their step is still to come)."""
        self._marked: set[Link] = set()
        """Links marked dropped (``mark_link``) as of the last step seen."""
        self._lost: frozenset[Link] = frozenset()
        self._delays: dict[Link, int] = {}
        self._absent: frozenset[int] = frozenset()
        self._since: dict[int, int] = {}
        """Absent follower -> the step its absence started."""
        self._lines = 0

    def idle(self) -> bool:
        """Nothing dropped, delayed, absent or pending: a block without faults changes nothing."""
        return not (self._marks or self._marked or self._lost or self._delays or self._absent)

    def block(self, first: int, sigma: np.ndarray, faults: BlockFaults | None,
              marks: Sequence[tuple[int, int, int, str]]) -> FaultSteps:
        """The changes of steps first .. first+n-1 (n = len(sigma)); updates the state."""
        for k, src, dst, state in marks:
            self._marks.append((k, (src, dst), state == "dropped"))
        if faults is None and self.idle():
            return NOTHING
        f = faults or BlockFaults(_EMPTY3, _EMPTY4, _EMPTY3)
        n = len(sigma)
        stop = first + n
        out = FaultSteps([], [], {}, {})
        absent = sorted({tuple(r) for r in f.absent.tolist()})
        self._gaps(first, sigma, absent, out)
        self._marks.sort(key=lambda m: m[0])
        steps = self._candidates(first, stop, sigma, f, absent)
        drops = _by_step(f.drops)
        delays = _by_step(f.delays)
        for k in steps:
            p = int(sigma[k - first])
            if not 0 <= p < len(self._in_use):  # the final step, or a graph the scenario lacks: not drawn
                continue
            self._step(k, p, drops.get(k, ()), delays.get(k, ()), absent, out)
        return out

    def _candidates(self, first: int, stop: int, sigma: np.ndarray, f: BlockFaults,
                    absent: list[tuple[int, ...]]) -> list[int]:
        """The steps where the state may change: rows' steps and the step after, absence bounds,
        marks, sigma switches while links are marked, and the first step if anything is active."""
        ks: set[int] = set()
        for rows in (f.drops, f.delays):
            if len(rows):
                k = rows[:, 0].tolist()
                ks.update(k)
                ks.update(x + 1 for x in k)
        for _, start, end in absent:
            ks.update((start, end))
        ks.update(k for k, _, _ in self._marks)
        if not self.idle():
            ks.add(first)
        if self._marked or self._marks:
            ks.update((first + np.flatnonzero(sigma[1:] != sigma[:-1]) + 1).tolist())
        return sorted(k for k in ks if first <= k < stop)

    def _step(self, k: int, p: int, drop_rows: Sequence[list[int]], delay_rows: Sequence[list[int]],
              absent: list[tuple[int, ...]], out: FaultSteps) -> None:
        in_use = self._in_use[p]
        while self._marks and self._marks[0][0] <= k:
            _, link, dropped = self._marks.pop(0)
            (self._marked.add if dropped else self._marked.discard)(link)
        lost = frozenset((j, i) for _, j, i in drop_rows) | (self._marked & in_use)
        lost &= in_use
        now_absent = frozenset(i for i, start, end in absent if start <= k < end)
        delays = {(j, i): d for _, j, i, d in delay_rows}
        gone = self._absent - now_absent
        for i in sorted(now_absent - self._absent):
            self._since[i] = k
            self._event(out, k, "crash", f"step {k}: follower {i} absent (crashed): it holds its state, "
                                         "its links are dropped")
        for i in sorted(gone):
            since = self._since.pop(i, None)
            self._event(out, k, "rejoin", f"step {k}: follower {i} rejoined"
                                          + ("" if since is None else f" (absent since step {since})")
                                          + ": it resumes from its held state, its links return")
        new, back = sorted(lost - self._lost), sorted((self._lost - lost) & in_use)
        if new:
            self._event(out, k, "drop", link_line(k, new, "dropped"))
        if back:
            self._event(out, k, "restore", link_line(k, back, "restored"))
        started = sorted(link for link, d in delays.items() if self._delays.get(link) != d)
        ended = sorted(link for link in self._delays if link not in delays and link in in_use
                       and link not in lost and not (set(link) & now_absent))
        if started:
            self._event(out, k, "delay", delay_line(k, started, delays))
        if ended:
            self._event(out, k, "delay", link_line(k, ended, "no longer delayed"), level="INFO")
        if lost != self._lost or now_absent != self._absent:
            out.changes.append((k, lost, now_absent))
        self._lost, self._absent, self._delays = lost, now_absent, delays

    @staticmethod
    def _gaps(first: int, sigma: np.ndarray, absent: list[tuple[int, ...]], out: FaultSteps) -> None:
        """Rows of absent followers: steps [start, stop), and the final step if it never rejoined."""
        ks = np.arange(first, first + len(sigma))
        final = sigma == NO_GRAPH
        for i, start, end in absent:
            mask = ((ks >= start) & (ks < end)) | ((ks == end) & final)
            if mask.any():
                out.hidden[i] = out.hidden[i] | mask if i in out.hidden else mask
            if first <= start < first + len(sigma):
                out.clears.setdefault(i, []).append(start)

    def _event(self, out: FaultSteps, k: int, kind: str, text: str, level: str | None = None) -> None:
        line = self.line(k, kind, text, level)
        if line is not None:
            out.events.append(line)

    def line(self, k: int, kind: str, text: str, level: str | None = None) -> tuple[int, str, str] | None:
        """The event line (k, level, text), or None past ``MAX_FAULT_LINES`` (one notice there)."""
        self._lines += 1
        if self._lines > MAX_FAULT_LINES:
            if self._lines == MAX_FAULT_LINES + 1:
                return (k, "WARN", f"step {k}: more than {MAX_FAULT_LINES} fault events; further ones are "
                                   "only drawn in the graph view")
            return None
        return (k, level or FAULT_LEVELS[kind], text)


def _by_step(rows: np.ndarray) -> dict[int, list[list[int]]]:
    """Rows [k, ...] grouped by k."""
    out: dict[int, list[list[int]]] = {}
    for r in rows.tolist():
        out.setdefault(r[0], []).append(r)
    return out
