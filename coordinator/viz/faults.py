"""A run's faults in the Rerun view: the fault view ``log_block`` takes, and the per-output state
that turns it into graph rows, event lines and the gaps of absent followers.

The fault record of a run (``model.fault_realization``; the ``fault_*`` arrays of ``trajectory.npz``)::

    drops   (D, 3) [k, j, i]         link j -> i in use at step k and not used (planned, or lost)
    delays  (E, 4) [k, j, i, d]      follower i used w_j(k - d) at step k
    absent  (A, 3) [i, start, stop]  follower i absent for steps [start, stop): it holds its state,
                                     and every link into and out of it is dropped

``FaultRecord(arrays).block(first, stop)`` cuts it into the ``BlockFaults`` of one ``log_block``
call. The recorder of a live run and ``poscon replay`` both feed the sink this way, so a replay
shows what the live view showed; a live run's record also takes the faults found as it goes
(``FaultRecord.add``: links lost, followers absent, merged as ``record.faultlog`` says) and cuts
the same rows per chunk of its streamed record (``FaultRecord.pieces``). ``RerunSink.mark_link`` (a link's state from a step on) and
``RerunSink.fault_event`` (a line for what the record does not hold: a freeze, a late message)
add to it.

``FaultTracker`` (one per output) follows the faults block by block, as (steps x arcs) masks over
every arc of every graph (``ArcIndex``): which arcs are not used at each step and which followers
are absent (the encoder draws one graph row where either changes, however many links changed),
one event line per step and kind (links named, the first ``MAX_LINKS_SHOWN``), and the steps of
each absent follower, whose series are not logged there (a recursive ``Clear`` where its absence
starts makes the viewer break its lines instead of bridging the gap). Marks (``mark_link``) and
the record are one state: a link marked dropped from step k counts at every later step where it is
an arc of the current graph, as a record row would.

Importing this module imports numpy only.
"""

from __future__ import annotations

import threading
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from poscon.shared.model.fault_realization import RECORD_KEYS, complete_record
from poscon.shared.record import faultlog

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
    """The fault record of the steps of one ``log_block`` call (rows of steps the sink has not
    buffered with it are ignored)."""

    drops: np.ndarray
    """(D, 3) [k, j, i]."""
    delays: np.ndarray
    """(E, 4) [k, j, i, d]."""
    absent: np.ndarray
    """(A, 3) [i, start, stop]: the absences that touch the call's steps (stop == first included:
    the follower rejoins there)."""


class FaultRecord:
    """A run's fault record, cut into the ``BlockFaults`` of consecutive ``log_block`` calls: the
    planned rows given at construction and the rows found as the run goes (``add``: links lost,
    followers absent), merged (``record.faultlog``: sorted, unique, touching absences one)."""

    def __init__(self, arrays: Mapping[str, np.ndarray] | None = None) -> None:
        drops, delays, absent = (np.asarray(a, dtype=np.int64) for a in complete_record(arrays or {}).values())
        self.drops = drops[np.argsort(drops[:, 0], kind="stable")]
        self.delays = delays[np.argsort(delays[:, 0], kind="stable")]
        self.absent = absent.reshape(-1, 3)
        self.found = _EMPTY3
        """Drop rows given to ``add`` (sorted, unique), of the steps not yet forgotten."""
        self._lock = threading.Lock()
        """``add`` (the clock's callbacks) and ``forget`` (its main thread) both replace ``found``."""

    def add(self, drops: np.ndarray | None = None, absent: np.ndarray | None = None) -> None:
        """Drop rows [k, j, i] and absence rows [i, start, stop] found during the run."""
        d, a = faultlog.rows3(drops), faultlog.rows3(absent)
        with self._lock:
            if len(d):
                self.found = faultlog.merge_drops(self.found, d)
            if len(a):
                self.absent = faultlog.merge_absent(self.absent, a)

    def forget(self, before: int) -> None:
        """Let go of the found drop rows of steps < before (every reader is past them)."""
        with self._lock:
            if len(self.found) and self.found[0, 0] < before:
                self.found = self.found[np.searchsorted(self.found[:, 0], before):]

    def _drops(self, first: int, stop: int) -> np.ndarray:
        d = faultlog.steps_in(self.drops, first, stop)
        f = faultlog.steps_in(self.found, first, stop)
        return faultlog.merge_drops(d, f) if len(f) else d

    def block(self, first: int, stop: int) -> BlockFaults | None:
        """The faults of steps first .. stop-1, or None when there are none (log_block's default)."""
        d = self._drops(first, stop)
        e = faultlog.steps_in(self.delays, first, stop)
        a = self.absent[(self.absent[:, 1] < stop) & (self.absent[:, 2] >= first)]
        if not (len(d) or len(e) or len(a)):
            return None
        return BlockFaults(d, e, a)

    def pieces(self, first: int, stop: int) -> BlockFaults:
        """The record of steps first .. stop-1 alone: drops and delays of those steps, absences cut
        to them (what one chunk of a streamed record holds)."""
        return BlockFaults(self._drops(first, stop), faultlog.steps_in(self.delays, first, stop),
                           faultlog.clip_absent(self.absent, first, stop))

    def record(self) -> dict[str, np.ndarray]:
        """The whole record form (``RECORD_KEYS``) of the rows not forgotten (absences uncut)."""
        return dict(zip(RECORD_KEYS, (self._drops(0, np.iinfo(np.int64).max), self.delays, self.absent)))


def checked(faults: BlockFaults) -> BlockFaults:
    """Copies of the rows (the caller may reuse its arrays). Rows of steps outside a block are
    ignored when it is drawn. Raises ValueError for arrays of the wrong shape."""
    out = []
    for name, a, empty in (("drops", faults.drops, _EMPTY3), ("delays", faults.delays, _EMPTY4),
                           ("absent", faults.absent, _EMPTY3)):
        a = a if isinstance(a, np.ndarray) else np.asarray(a)
        if a.size == 0:
            out.append(empty)
            continue
        if a.ndim != 2 or a.shape[1] != empty.shape[1] or a.dtype.kind not in "iu":
            raise ValueError(f"faults.{name}: expected integer rows of {empty.shape[1]} columns, "
                             f"found {a.dtype} {a.shape}")
        out.append(a.astype(np.int64))  # a copy
    return BlockFaults(*out)


class ArcIndex:
    """Every arc of every graph (leader arcs included), in one sorted list: the columns of the
    tracker's per-step masks, and what the encoder draws for each."""

    def __init__(self, arcs: Sequence[Sequence[Link]], ids: Sequence[int]) -> None:
        self.links: list[Link] = sorted({a for g in arcs for a in g})
        self.base = max([0, *ids]) + 1
        self.codes = np.array([j * self.base + i for j, i in self.links], dtype=np.int64)
        U, self.ids = len(self.links), list(ids)
        self.position = {i: n for n, i in enumerate(self.ids)}
        self.in_use = np.zeros((len(arcs), U), dtype=bool)
        """(P, U): arc u is an arc of graph p."""
        for p, g in enumerate(arcs):
            self.in_use[p, [self.links.index(a) for a in g]] = True
        self.touch = np.zeros((len(self.ids), U), dtype=bool)
        """(N, U): arc u goes into or out of the follower at that position."""
        for u, (j, i) in enumerate(self.links):
            for nd in (j, i):
                if nd in self.position:
                    self.touch[self.position[nd], u] = True
        self.first = np.array([str(j) for j, _ in self.links], dtype=object)
        self.second = np.array([str(i) for _, i in self.links], dtype=object)

    def touching(self, absent: np.ndarray) -> np.ndarray:
        """(n, U): the arcs into or out of a follower absent at that step ((n, N) ``absent``)."""
        out = np.zeros((absent.shape[0], len(self.links)), dtype=bool)
        for x in np.flatnonzero(absent.any(0)).tolist():
            out |= absent[:, x, None] & self.touch[x]
        return out

    def columns(self, rows: np.ndarray) -> np.ndarray:
        """The arc index of each [k, j, i, ...] row; -1 where the arc is of no graph."""
        if not len(rows) or not len(self.codes):
            return np.full(len(rows), -1, dtype=np.int64)
        want = rows[:, 1] * self.base + rows[:, 2]
        at = np.minimum(np.searchsorted(self.codes, want), len(self.codes) - 1)
        return np.where(self.codes[at] == want, at, -1)


class FaultSteps(NamedTuple):
    """What one block's faults change in the view."""

    unused: np.ndarray | None
    """(n, U) bool: the arcs of graph sigma(k) not used at step k (dropped, marked, or of an absent
    follower); None: none at any step of the block."""
    absent: np.ndarray | None
    """(n, N) bool: the followers (``ArcIndex.ids`` order) absent at step k."""
    events: list[tuple[int, str, str]]
    """(k, level, text) event lines."""
    hidden: dict[int, np.ndarray]
    """follower id -> (n,) bool: the block's rows of steps where it is absent (not logged)."""
    clears: dict[int, list[int]]
    """follower id -> steps in this block where an absence starts (a Clear there)."""


NOTHING = FaultSteps(None, None, [], {}, {})


def links_text(links: Sequence[Link], suffix: Sequence[str] | None = None) -> str:
    """'2 → 3' or '2 → 3, 4 → 5 (+2 more)' (sorted by the caller)."""
    parts = [f"{j} → {i}" + (suffix[n] if suffix else "") for n, (j, i) in enumerate(links[:MAX_LINKS_SHOWN])]
    more = f" (+{len(links) - MAX_LINKS_SHOWN} more)" if len(links) > MAX_LINKS_SHOWN else ""
    return ", ".join(parts) + more


def link_line(k: int, links: Sequence[Link], what: str) -> str:
    """'step 25: link 2 → 3 dropped' / 'step 25: links 2 → 3, 1 → 4 dropped'."""
    return f"step {k}: link{'s' if len(links) > 1 else ''} {links_text(links)} {what}"


def delay_line(k: int, links: Sequence[Link], d: Sequence[int]) -> str:
    """'step 100: link 1 → 2 delayed by d = 2: follower 2 uses w1(k − 2)' (several: each with its d)."""
    if len(links) == 1:
        (j, i), = links
        state = "x0" if j == 0 else f"w{j}"
        return f"step {k}: link {j} → {i} delayed by d = {d[0]}: follower {i} uses {state}(k − {d[0]})"
    return (f"step {k}: links {links_text(links, [f' (d = {x})' for x in d])} delayed: each "
            "receiver uses its sender's state of step k − d")


class FaultTracker:
    """The fault state of one output, carried from block to block in step order. A block's work
    is a few array operations on (steps x arcs) masks; Python runs only per event line."""

    def __init__(self, arcs: Sequence[Sequence[Link]], ids: Sequence[int]) -> None:
        self.index = ix = ArcIndex(arcs, ids)
        U, N = len(ix.links), len(ix.ids)
        self._marks: list[tuple[int, int, bool]] = []
        """mark_link calls not yet applied (their step is still to come): (k, arc index, dropped)."""
        self._marked = np.zeros(U, dtype=bool)
        """Arcs marked dropped (``mark_link``) as of the last step seen."""
        self._lost = np.zeros(U, dtype=bool)
        """Arcs dropped (record or marks) at the last step with a graph."""
        self._delay = np.zeros(U, dtype=np.int64)
        self._absent = np.zeros(N, dtype=bool)
        self._since: dict[int, int] = {}
        """Absent follower -> the step its absence started."""
        self._lines = 0

    def idle(self) -> bool:
        """Nothing dropped, delayed, absent or pending: a block without faults changes nothing."""
        return not (self._marks or self._marked.any() or self._lost.any() or self._delay.any() or self._absent.any())

    def block(self, first: int, sigma: np.ndarray, faults: BlockFaults | None,
              marks: Sequence[tuple[int, int, int, str]]) -> FaultSteps:
        """The view of steps first .. first+n-1 (n = len(sigma)); updates the state."""
        ix = self.index
        for k, src, dst, state in marks:
            u = int(ix.columns(np.array([[k, src, dst]]))[0])
            if u >= 0:
                self._marks.append((k, u, state == "dropped"))
        if faults is None and self.idle():
            return NOTHING
        f = faults or BlockFaults(_EMPTY3, _EMPTY4, _EMPTY3)
        n = len(sigma)
        valid = (sigma >= 0) & (sigma < len(ix.in_use))
        in_use = ix.in_use[np.where(valid, sigma, 0)] & valid[:, None]
        lost = self._per_step(first, n, f.drops, True) | self._marked_rows(first, n)
        lost &= in_use
        delay = self._per_step(first, n, f.delays, False) * in_use
        absent = np.zeros((n, len(ix.ids)), dtype=bool)
        spans = sorted({tuple(r) for r in f.absent.tolist() if r[0] in ix.position})  # followers of the scenario
        for i, start, stop in spans:
            absent[max(start - first, 0):max(stop - first, 0), ix.position[i]] = True
        # the final step and steps of an unknown graph take the state of the step before: no
        # graph is drawn there, nor does anything change
        last = np.maximum.accumulate(np.where(valid, np.arange(n), -1))
        carry = last < 0
        for a, before in ((lost, self._lost), (delay, self._delay), (absent, self._absent)):
            a[:] = np.where(carry[:, None], before, a[np.maximum(last, 0)])
        touched = ix.touching(absent) & in_use
        out = FaultSteps(lost | touched if (lost.any() or touched.any()) else None,
                         absent if absent.any() else None, [], {}, {})
        self._gaps(first, sigma, spans, out)
        self._events(first, valid, in_use, lost, delay, absent, touched, out)
        self._lost, self._delay, self._absent = lost[-1].copy(), delay[-1].copy(), absent[-1].copy()
        if out.unused is None and out.absent is None and not out.events:
            return FaultSteps(None, None, [], out.hidden, out.clears)
        return out

    def _per_step(self, first: int, n: int, rows: np.ndarray, as_mask: bool) -> np.ndarray:
        """(n, U): True (drops) or d (delays) at the rows' step and arc."""
        out = np.zeros((n, len(self.index.links)), dtype=bool if as_mask else np.int64)
        if len(rows):
            u = self.index.columns(rows)
            ok = (u >= 0) & (rows[:, 0] >= first) & (rows[:, 0] < first + n)
            out[rows[ok, 0] - first, u[ok]] = True if as_mask else rows[ok, 3]
        return out

    def _marked_rows(self, first: int, n: int) -> np.ndarray:
        """(n, U): the arcs marked dropped at each step (marks of later steps stay pending)."""
        out = np.empty((n, len(self.index.links)), dtype=bool)
        self._marks.sort(key=lambda m: m[0])
        r = 0
        while self._marks and self._marks[0][0] < first + n:
            k, u, dropped = self._marks.pop(0)
            at = max(k - first, 0)
            out[r:at] = self._marked
            r = max(r, at)
            self._marked = self._marked.copy()
            self._marked[u] = dropped
        out[r:] = self._marked
        return out

    @staticmethod
    def _gaps(first: int, sigma: np.ndarray, spans: list[tuple[int, ...]], out: FaultSteps) -> None:
        """Rows of absent followers: steps [start, stop), and the final step if it never rejoined."""
        ks = np.arange(first, first + len(sigma))
        final = sigma == NO_GRAPH
        for i, start, end in spans:
            mask = ((ks >= start) & (ks < end)) | ((ks == end) & final)
            if mask.any():
                out.hidden[i] = out.hidden[i] | mask if i in out.hidden else mask
            if first <= start < first + len(sigma):
                out.clears.setdefault(i, []).append(start)

    def _events(self, first: int, valid: np.ndarray, in_use: np.ndarray, lost: np.ndarray, delay: np.ndarray,
                absent: np.ndarray, touched: np.ndarray, out: FaultSteps) -> None:
        """One line per step and kind where something starts or ends (steps with a graph only)."""
        ix = self.index

        def before(a: np.ndarray, prev: np.ndarray) -> np.ndarray:
            return np.concatenate([prev[None], a[:-1]])

        v = valid[:, None]
        new = lost & ~before(lost, self._lost) & v
        back = before(lost, self._lost) & ~lost & in_use
        crash = absent & ~before(absent, self._absent) & v
        rejoin = before(absent, self._absent) & ~absent & v
        prev_delay = before(delay, self._delay)
        started = (delay > 0) & (delay != prev_delay) & v
        ended = (prev_delay > 0) & (delay == 0) & in_use & ~lost & ~touched
        kinds = [m.any(1) for m in (crash, rejoin, new, back, started, ended)]
        flags = np.stack(kinds, axis=1)
        for r in np.flatnonzero(flags.any(1)).tolist():
            if self._lines > MAX_FAULT_LINES:
                break
            k = first + r
            has_crash, has_rejoin, has_new, has_back, has_start, has_end = flags[r].tolist()
            if has_crash:
                for i in (ix.ids[x] for x in np.flatnonzero(crash[r])):
                    self._since[i] = k
                    self._event(out, k, "crash", f"step {k}: follower {i} absent (crashed): it holds its state, "
                                                 "its links are dropped")
            if has_rejoin:
                for i in (ix.ids[x] for x in np.flatnonzero(rejoin[r])):
                    since = self._since.pop(i, None)
                    self._event(out, k, "rejoin", f"step {k}: follower {i} rejoined"
                                                  + ("" if since is None else f" (absent since step {since})")
                                                  + ": it resumes from its held state, its links return")
            if has_new:
                self._event(out, k, "drop", link_line(k, [ix.links[u] for u in np.flatnonzero(new[r])], "dropped"))
            if has_back:
                self._event(out, k, "restore", link_line(k, [ix.links[u] for u in np.flatnonzero(back[r])],
                                                         "restored"))
            if has_start:
                us = np.flatnonzero(started[r])
                self._event(out, k, "delay", delay_line(k, [ix.links[u] for u in us], delay[r, us].tolist()))
            if has_end:
                self._event(out, k, "delay", link_line(k, [ix.links[u] for u in np.flatnonzero(ended[r])],
                                                       "no longer delayed"), level="INFO")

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
