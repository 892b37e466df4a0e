"""The in-process reference simulator: the paper's closed loop, every follower, one process.

It calls the same ``laws`` functions as the agent processes, batched: followers of equal
(n, m, q) form one group for the plant, controller and local observer; the distributed observer
runs for all N followers at once (every w_i has the leader's size n0). The consensus term gathers
neighbours slot by slot in ``graphs.neighbours`` order, so each follower's sum is formed in the
same order as in its agent process, with O(edges) work per step.

Under a fault realization (``model.fault_realization``) step k with sigma(k) = p sums, for follower
i, only the in-neighbours of graph p whose link is used at k, in the same order (the distributed
follower drops them from its list and keeps the order, so it gets the same bits); a delayed link
j -> i reads w_j(k - d) (x0(k - d) for the leader) from a ring of the last MAX_DELAY + 1 states; an
absent follower holds x, eta and w (its links are dropped) and its recorded u is NaN.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from poscon.shared.errors import ScenarioError
from poscon.shared.model.fault_realization import FaultRealization, graph_link_rows
from poscon.shared.model.faults import MAX_DELAY
from poscon.shared.model.gains import Design
from poscon.shared.model.graphs import NeighbourTable, neighbour_table
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import initial_states, switching_signal
from poscon.shared.record import derived
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.trajectory import FollowerTrace, Trajectory, squeeze1
from poscon.shared.sim import laws

Progress = Callable[[int, int], None]

TABLE_CACHE_INTS = 4_000_000
"""Neighbour tables of effective graphs are kept (by graph and dropped links) up to this many
integers in all (~32 MB): a drop window or a crash repeats its pattern step after step; random
losses rarely do, so the least recently used go first."""


@dataclass(frozen=True, eq=False)
class _Group:
    ids: tuple[int, ...]
    rows: slice
    """Where these followers sit on the global follower axis (grouped, so a slice: w[rows] is a view)."""
    fb: laws.FollowerBatch


class Stepper:
    """The closed loop of all agents, advanced one step at a time.

    ``emit()`` forms y(k), u(k) from the state at step k; ``advance(p)`` moves every state to k+1
    using graph p. Between the two, ``x0``, ``w``, ``x[g]``, ``eta[g]``, ``y[g]``, ``u[g]`` hold step k.
    """

    def __init__(self, sc: Scenario, design: Design, seed: int | None = None,
                 faults: FaultRealization | None = None) -> None:
        self.sc, self.design = sc, design
        self.output_feedback = sc.controller == "output"
        self.A0 = np.ascontiguousarray(sc.leader.A)
        self.mu = float(design.mu)
        x0, xs = initial_states(sc, seed)
        by_shape: dict[tuple[int, int, int], list[int]] = {}
        for f in sc.followers:
            by_shape.setdefault((f.n, f.m, f.q), []).append(f.id)
        self.groups: list[_Group] = []
        self.x: list[np.ndarray] = []
        self.eta: list[np.ndarray] = []
        start = 0
        for (n, _, q), ids in sorted(by_shape.items()):
            models = []
            for fid in ids:
                f, g = sc.follower(fid), design.for_follower(fid)
                K3 = g.K3 if self.output_feedback else np.zeros((n, q))
                models.append((f.A, f.B, f.C, g.K1, g.K2, K3))
            self.groups.append(_Group(ids=tuple(ids), rows=slice(start, start + len(ids)),
                                      fb=laws.FollowerBatch.stack(models, self.output_feedback)))
            start += len(ids)
            self.x.append(np.stack([xs[i] for i in ids]))
            self.eta.append(np.zeros((len(ids), n)))  # eta_i(0) = 0
        self.x0 = x0[None, :].copy()
        self.w = np.zeros((sc.N, sc.leader.n))  # w_i(0) = 0
        self.order: tuple[int, ...] = tuple(i for g in self.groups for i in g.ids)
        """The global follower axis: ids grouped by shape."""
        self.tables = [neighbour_table(g, self.order) for g in sc.graphs]
        self.y: list[np.ndarray] = [np.empty(0)] * len(self.groups)
        self.u: list[np.ndarray] = [np.empty(0)] * len(self.groups)
        self.yu: list[np.ndarray] = [np.empty(0)] * len(self.groups)
        """[y | u] of each group, as ``laws.follower_emit`` gives it; y and u are views of it."""
        self.faults = None if faults is None else _Faulty(self, faults)

    def emit(self) -> None:
        of = self.output_feedback
        for gi, g in enumerate(self.groups):
            # the head of each follower's record row, [w | x | eta] (``laws.follower_emit``)
            head = (self.w[g.rows], self.x[gi], self.eta[gi]) if of else (self.w[g.rows], self.x[gi])
            yu = self.yu[gi] = laws.follower_emit(g.fb, np.concatenate(head, axis=1))
            q = g.fb.C.shape[1]
            self.y[gi], self.u[gi] = yu[:, :q], yu[:, q:]

    def advance(self, p: int, k: int = 0) -> None:
        """Every state from step k to k + 1 with graph p (k matters under a fault realization)."""
        everyone = np.concatenate([self.x0, self.w])
        if self.faults is None:
            t = self.tables[p]
            # np.take rather than fancy indexing: the faster row gather, on the hot path
            slots = t.split(everyone.take(t.flat, axis=0))
        else:
            t, slots = self.faults.slots(p, k, everyone)
        wv = laws.consensus_term(self.w.take(t.perm, axis=0), slots).take(t.inverse, axis=0)
        held = () if self.faults is None else self.faults.absent(k)
        if held:
            x_prev, eta_prev, w_prev = list(self.x), list(self.eta), self.w
        # the agents' step (laws.follower_step) in its laws: the distributed observer for every
        # follower at once (each w_i has the leader's size), the plant one group of equal shapes at
        # a time, from the tail of its rows [x | eta | y | u]; matvec computes each row alike
        # whatever the batch, so the same bits
        w_next = laws.distributed_observer_step(self.A0, self.mu, self.w, wv)
        of = self.output_feedback
        for gi, g in enumerate(self.groups):
            tail = (self.x[gi], self.eta[gi], self.yu[gi]) if of else (self.x[gi], self.yu[gi])
            xe = laws.plant_step(g.fb, np.concatenate(tail, axis=1))
            n = self.x[gi].shape[1]
            self.x[gi] = xe[:, :n]
            if of:
                self.eta[gi] = xe[:, n:]
        self.w = w_next
        self.x0 = laws.leader_step(self.A0, self.x0)
        for gi, j, r in held:  # absent: the step just taken is undone for them (copies, same bits)
            self.x[gi][j], self.eta[gi][j], self.w[r] = x_prev[gi][j], eta_prev[gi][j], w_prev[r]


@dataclass(frozen=True, eq=False)
class _KeptTable:
    """The neighbour table of an effective graph, and where each link of the graph sits in it."""

    table: NeighbourTable
    flat_of_link: np.ndarray
    """(L_p,) position in ``table.flat`` of each link of ``FaultRealization.links[p]``; -1: not used."""


def kept_table(recv: np.ndarray, send: np.ndarray, kept: np.ndarray, N: int) -> _KeptTable:
    """``graphs.neighbour_table`` of the links kept, vectorized (built per step under random losses).

    recv (L,): each link's receiver on the follower axis; send (L,): its sender's row in [x0; w];
    links in the order receiver, then sender id ascending (the leader first): ``neighbours`` order.
    Followers are visited by non-increasing count, ties in axis order (a stable sort, as
    ``neighbour_table``); slot s lists the s-th kept neighbour of each follower that has one. Those
    are the first c_s followers of that order, so the follower of rank r sits at entry r of slot s:
    no sort of the links is needed."""
    sel = np.flatnonzero(kept)
    r = recv[sel]
    count = np.bincount(r, minlength=N)
    slot = np.arange(len(sel)) - (np.cumsum(count) - count)[r]
    D = int(count.max()) if N else 0
    # numpy sorts 16-bit keys stably by radix sort: O(N), not O(N log N)
    perm = np.argsort((D - count).astype(np.uint16) if D < 2**16 else -count, kind="stable")
    rank = np.empty(N, dtype=np.int64)
    rank[perm] = np.arange(N)
    per_slot = np.bincount(slot, minlength=D)
    at = (np.cumsum(per_slot) - per_slot)[slot] + rank[r]
    flat = np.empty(len(sel), dtype=np.int64)
    flat[at] = send[sel]
    flat_of_link = np.full(len(kept), -1, dtype=np.int64)
    flat_of_link[sel] = at
    bounds = tuple(int(b) for b in np.cumsum(per_slot)[:-1])
    return _KeptTable(NeighbourTable(perm=perm, inverse=rank, flat=flat, bounds=bounds), flat_of_link)


def _size(key: tuple[int, bytes], t: _KeptTable) -> int:
    """Integers held by one cache entry."""
    return len(key[1]) // 8 + len(t.flat_of_link) + len(t.table.flat) + 2 * len(t.table.perm)


class _Faulty:
    """A fault realization as the ``Stepper`` applies it: effective tables, delayed reads, holds."""

    def __init__(self, st: Stepper, real: FaultRealization) -> None:
        sc = st.sc
        for p, g in enumerate(sc.graphs):
            if not np.array_equal(real.links[p], graph_link_rows(g)):
                raise ScenarioError("faults", f"the realization was made for other graphs (graph {g.name!r})")
        self.real, self.N = real, sc.N
        axis = {fid: r for r, fid in enumerate(st.order)}
        row = {0: 0} | {fid: r + 1 for fid, r in axis.items()}
        # per graph, links in realization order (sorted by (j, i)) and a permutation into
        # neighbours order (by receiver, senders ascending): a stable sort by receiver
        self.order, self.recv, self.send = [], [], []
        for L in real.links:
            recv = np.array([axis[i] for i in L[:, 1].tolist()], dtype=np.int64)
            by_recv = np.argsort(recv, kind="stable")
            self.order.append(by_recv)
            self.recv.append(recv[by_recv])
            self.send.append(np.array([row[j] for j in L[by_recv, 0].tolist()], dtype=np.int64))
        self.where = {fid: (gi, j, g.rows.start + j) for gi, g in enumerate(st.groups)
                      for j, fid in enumerate(g.ids)}
        active = (np.diff(real.drop_offsets) > 0) | (np.diff(real.delay_offsets) > 0)
        for _, start, stop in real.absent.tolist():
            active[start:stop] = True
        self.active = active
        self.ring = np.empty((MAX_DELAY + 1, sc.N + 1, sc.leader.n)) if real.has_delays else None
        """[x0; w] of the last MAX_DELAY + 1 steps, step k at k % (MAX_DELAY + 1)."""
        self.cache: OrderedDict[tuple[int, bytes], _KeptTable] = OrderedDict()
        self.cached_ints = 0
        self.tables = st.tables

    def _table(self, p: int, k: int) -> _KeptTable:
        dropped = self.real.dropped_positions(k)
        key = (p, dropped.tobytes())
        hit = self.cache.get(key)
        if hit is not None:
            self.cache.move_to_end(key)
            return hit
        kept = np.ones(len(self.real.links[p]), dtype=bool)
        kept[dropped] = False
        t = kept_table(self.recv[p], self.send[p], kept[self.order[p]], self.N)
        # flat_of_link is over neighbours order: reindex it to the realization's link order
        back = np.empty_like(t.flat_of_link)
        back[self.order[p]] = t.flat_of_link
        t = _KeptTable(t.table, back)
        self.cache[key] = t
        self.cached_ints += _size(key, t)
        while self.cached_ints > TABLE_CACHE_INTS and len(self.cache) > 1:
            self.cached_ints -= _size(*self.cache.popitem(last=False))
        return t

    def slots(self, p: int, k: int, everyone: np.ndarray) -> tuple[NeighbourTable, list[np.ndarray]]:
        """The table of step k and its gathered slots: the rows of [x0; w](k) of the links used,
        those of delayed links from the ring."""
        if self.ring is not None:
            self.ring[k % len(self.ring)] = everyone
        if not self.active[k]:
            t = self.tables[p]
            return t, t.split(everyone.take(t.flat, axis=0))
        kt = self._table(p, k)
        t = kt.table
        gathered = everyone.take(t.flat, axis=0)
        rows = slice(self.real.delay_offsets[k], self.real.delay_offsets[k + 1])
        if rows.stop > rows.start:
            # the sender's row of each delayed link, read d steps back
            at = kt.flat_of_link[self.real.delay_pos[rows]]
            gathered[at] = self.ring[(k - self.real.delays[rows, 3]) % len(self.ring), t.flat[at]]
        return t, t.split(gathered)

    def absent(self, k: int) -> list[tuple[int, int, int]]:
        """(group, index in group, follower axis position) of each follower absent at step k."""
        if not self.active[k] or not self.real.has_absence:
            return []
        return [self.where[int(i)] for i in self.real.absent_at(k).tolist()]


def _steps(st: Stepper, sig: np.ndarray, progress: Progress | None) -> Iterator[int]:
    """Runs the loop: yields k = 0..T (T = len(sig)) with ``st`` holding step k, emitted; after each
    yield but the last, advances with graph sig[k]. ``progress(k, T)`` about every T/100 steps."""
    T = len(sig)
    every = max(1, T // 100)
    for k in range(T + 1):
        st.emit()
        yield k
        if k == T:
            break
        st.advance(int(sig[k]), k)
        if progress is not None and (k % every == 0):
            progress(k, T)
    if progress is not None:
        progress(T, T)


def _check_faults(faults: FaultRealization | None, sig: np.ndarray) -> None:
    if faults is None:
        return
    if faults.T != len(sig):
        raise ScenarioError("faults", f"the realization covers {faults.T} steps, the run has {len(sig)}")
    bad = np.flatnonzero(faults.sigma != sig)
    if len(bad):
        raise ScenarioError("faults", f"the realization was made for another switching signal (graph "
                                      f"{faults.sigma[bad[0]]} at step {bad[0]}, the run uses {sig[bad[0]]})")


def simulate(sc: Scenario, design: Design, steps: int | None = None, seed: int | None = None,
             progress: Progress | None = None, faults: FaultRealization | None = None) -> Trajectory:
    """Run the closed loop for ``steps`` (default ``sc.steps``) and record every signal; under
    ``faults`` (a realization for this run's switching signal) as the module docstring says, the
    realization's record form kept in ``Trajectory.faults``."""
    T = sc.steps if steps is None else steps
    sig = switching_signal(sc, T, seed)
    _check_faults(faults, sig)
    st = Stepper(sc, design, seed, faults)
    n0 = sc.leader.n
    X0 = np.empty((T + 1, n0))
    W = np.empty((T + 1, sc.N, n0))
    X = [np.empty((T + 1, len(g.ids), g.fb.A.shape[1])) for g in st.groups]
    ETA = [np.empty_like(a) for a in X] if st.output_feedback else None
    Y = [np.empty((T + 1, len(g.ids), g.fb.C.shape[1])) for g in st.groups]
    U = [np.empty((T, len(g.ids), g.fb.B.shape[2])) for g in st.groups]
    for k in _steps(st, sig, progress):
        X0[k] = st.x0[0]
        W[k] = st.w
        for gi in range(len(st.groups)):
            X[gi][k] = st.x[gi]
            Y[gi][k] = st.y[gi]
            if ETA is not None:
                ETA[gi][k] = st.eta[gi]
            if k < T:
                U[gi][k] = st.u[gi]
    if st.faults is not None:  # an absent follower applies no input
        for i, start, stop in st.faults.real.absent.tolist():
            gi, j, _ = st.faults.where[i]
            U[gi][start:min(stop, T), j] = np.nan
    y0 = derived.leader_output(sc.leader.C, X0)
    followers: dict[int, FollowerTrace] = {}
    row = {fid: r for r, fid in enumerate(st.order)}
    for gi, g in enumerate(st.groups):
        for j, fid in enumerate(g.ids):
            y = Y[gi][:, j]
            followers[fid] = FollowerTrace(
                x=X[gi][:, j].copy(), w=W[:, row[fid]].copy(), y=squeeze1(y),
                e=squeeze1(derived.tracking_error(y, y0)),
                u=squeeze1(U[gi][:, j].copy()), eta=None if ETA is None else ETA[gi][:, j].copy(),
            )
    return Trajectory(k=np.arange(T + 1), sigma=sig.copy(), x0=X0, y0=squeeze1(y0),
                      followers=dict(sorted(followers.items())),
                      graph_names=tuple(g.name for g in sc.graphs), controller=sc.controller,
                      faults=None if faults is None else faults.arrays())


@dataclass(frozen=True)
class RunStats:
    """What a run without a full record keeps, per follower -- O(N) memory."""

    ids: tuple[int, ...]
    """Follower id of each entry (grouped by shape, not sorted)."""
    min_state: np.ndarray
    first_negative_step: np.ndarray
    """-1 where none."""
    min_observer_entry: np.ndarray
    final_abs_error: np.ndarray
    final_observer_error: np.ndarray
    steps: int
    final_w_tilde: np.ndarray | None = None
    """(N, n0) x0(T) - w_i(T), rows in ``ids`` order: ||w~(T)||_P0 for any P0 (the certified bound of
    a faulty run is on it)."""


def run_stats(sc: Scenario, design: Design, steps: int | None = None, seed: int | None = None,
              negative_tol: float = POSITIVITY_TOL, progress: Progress | None = None,
              faults: FaultRealization | None = None) -> RunStats:
    """The same closed loop as ``simulate`` (under ``faults`` too) with O(N) memory: running minima
    and final errors."""
    T = sc.steps if steps is None else steps
    sig = switching_signal(sc, T, seed)
    _check_faults(faults, sig)
    st = Stepper(sc, design, seed, faults)
    N = sc.N
    first_neg = np.full(N, -1, dtype=np.int64)
    # running minima entry by entry (elementwise, cheap); reduced per follower once at the end
    min_x = [x.copy() for x in st.x]
    min_w = st.w.copy()
    for k in _steps(st, sig, progress):
        for gi, g in enumerate(st.groups):
            np.minimum(min_x[gi], st.x[gi], out=min_x[gi])
            if min_x[gi].min() < -negative_tol:  # rare: only then find who went negative first
                fn = first_neg[g.rows]  # a view: writes go through
                fn[(st.x[gi] < -negative_tol).any(axis=1) & (fn < 0)] = k
        np.minimum(min_w, st.w, out=min_w)
    min_state = np.empty(N)
    y0 = derived.leader_output(sc.leader.C, st.x0[0])
    err = np.empty(N)
    for gi, g in enumerate(st.groups):
        min_state[g.rows] = derived.min_entry(min_x[gi])
        err[g.rows] = np.abs(derived.tracking_error(st.y[gi], y0)).max(axis=1)
    return RunStats(ids=st.order, min_state=min_state, first_negative_step=first_neg,
                    min_observer_entry=derived.min_entry(min_w), final_abs_error=err,
                    final_observer_error=derived.observer_error(st.x0, st.w), steps=T,
                    final_w_tilde=st.x0 - st.w)
