"""The in-process reference simulator: the paper's closed loop, every follower, one process.

It calls the same ``laws`` functions as the agent processes, batched: followers of equal
(n, m, q) form one group for the plant, controller and local observer; the distributed observer
runs for all N followers at once (every w_i has the leader's size n0). The consensus term gathers
neighbours slot by slot in ``graphs.neighbours`` order, so each follower's sum is formed in the
same order as in its agent process, with O(edges) work per step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from poscon.shared.sim import laws
from poscon.shared.model.gains import Design
from poscon.shared.model.graphs import neighbour_lists
from poscon.shared.record.trajectory import FollowerTrace, Trajectory, squeeze1
from poscon.shared.model.scenario import Scenario, initial_states, switching_signal

Progress = Callable[[int, int], None]


@dataclass(frozen=True, eq=False)
class _Group:
    ids: tuple[int, ...]
    rows: slice
    """Where these followers sit on the global follower axis (grouped, so a slice: w[rows] is a view)."""
    fb: laws.FollowerBatch


@dataclass(frozen=True, eq=False)
class NeighbourTable:
    """In-neighbour lists of one graph, laid out for ``laws.consensus_term``.

    Followers are visited in ``perm`` order (non-increasing neighbour count); slot s lists, for the
    first len(slots[s]) of them, the row of their s-th neighbour in [x0; w_1; ..; w_N]."""

    perm: np.ndarray           # (N,) positions on the follower axis, by non-increasing degree
    inverse: np.ndarray        # (N,) perm's inverse
    flat: np.ndarray           # every slot's rows, slot after slot: one gather per step
    bounds: tuple[int, ...]    # where each slot ends in ``flat``


def neighbour_table(sc: Scenario, p: int, order: tuple[int, ...]) -> NeighbourTable:
    """Rows in ``order`` (follower ids); row 0 of the gathered array is the leader."""
    pos = {fid: r + 1 for r, fid in enumerate(order)}
    pos[0] = 0
    lists = neighbour_lists(sc.graphs[p], order)
    rows = [[pos[j] for j in lists[fid]] for fid in order]
    perm = np.array(sorted(range(len(rows)), key=lambda r: -len(rows[r])), dtype=np.int64)
    D = len(rows[perm[0]]) if len(perm) else 0
    slots = [np.array([rows[r][s] for r in perm if len(rows[r]) > s], dtype=np.int64) for s in range(D)]
    flat = np.concatenate(slots) if slots else np.zeros(0, dtype=np.int64)
    return NeighbourTable(perm=perm, inverse=np.argsort(perm), flat=flat,
                          bounds=tuple(int(b) for b in np.cumsum([len(x) for x in slots])[:-1]))


class Stepper:
    """The closed loop of all agents, advanced one step at a time.

    ``emit()`` forms y(k), u(k) from the state at step k; ``advance(p)`` moves every state to k+1
    using graph p. Between the two, ``x0``, ``w``, ``x[g]``, ``eta[g]``, ``y[g]``, ``u[g]`` hold step k.
    """

    def __init__(self, sc: Scenario, design: Design, seed: int | None = None) -> None:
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
                                      fb=laws.FollowerBatch.stack(models)))
            start += len(ids)
            self.x.append(np.stack([xs[i] for i in ids]))
            self.eta.append(np.zeros((len(ids), n)))  # eta_i(0) = 0
        self.x0 = x0[None, :].copy()
        self.w = np.zeros((sc.N, sc.leader.n))  # w_i(0) = 0
        self.order: tuple[int, ...] = tuple(i for g in self.groups for i in g.ids)
        """The global follower axis: ids grouped by shape."""
        self.tables = [neighbour_table(sc, p, self.order) for p in range(len(sc.graphs))]
        self.y: list[np.ndarray] = [np.empty(0)] * len(self.groups)
        self.u: list[np.ndarray] = [np.empty(0)] * len(self.groups)

    def emit(self) -> None:
        for gi, g in enumerate(self.groups):
            out = laws.follower_emit(g.fb, self.output_feedback, self.x[gi], self.eta[gi], self.w[g.rows])
            self.y[gi], self.u[gi] = out.y, out.u

    def advance(self, p: int) -> None:
        t = self.tables[p]
        everyone = np.concatenate([self.x0, self.w])
        # np.take: several times faster than fancy indexing for row gathers
        slots = np.split(everyone.take(t.flat, axis=0), t.bounds)
        wv = laws.consensus_term(self.w.take(t.perm, axis=0), slots).take(t.inverse, axis=0)
        w_next = np.empty_like(self.w)
        for gi, g in enumerate(self.groups):
            # the agents' step (laws.follower_advance), one group of equal shapes at a time
            self.x[gi], self.eta[gi], w_next[g.rows] = laws.follower_advance(
                g.fb, self.output_feedback, self.A0, self.mu, self.x[gi], self.eta[gi], self.w[g.rows],
                laws.StepOut(self.y[gi], self.u[gi]), wv[g.rows])
        self.w = w_next
        self.x0 = laws.leader_step(self.A0, self.x0)


def simulate(sc: Scenario, design: Design, steps: int | None = None, seed: int | None = None,
             progress: Progress | None = None) -> Trajectory:
    """Run the closed loop for ``steps`` (default ``sc.steps``) and record every signal."""
    T = sc.steps if steps is None else steps
    sig = switching_signal(sc, T, seed)
    st = Stepper(sc, design, seed)
    n0 = sc.leader.n
    X0 = np.empty((T + 1, n0))
    W = np.empty((T + 1, sc.N, n0))
    X = [np.empty((T + 1, len(g.ids), g.fb.A.shape[1])) for g in st.groups]
    ETA = [np.empty_like(a) for a in X] if st.output_feedback else None
    Y = [np.empty((T + 1, len(g.ids), g.fb.C.shape[1])) for g in st.groups]
    U = [np.empty((T, len(g.ids), g.fb.B.shape[2])) for g in st.groups]
    every = max(1, T // 100)
    for k in range(T + 1):
        st.emit()
        X0[k] = st.x0[0]
        W[k] = st.w
        for gi in range(len(st.groups)):
            X[gi][k] = st.x[gi]
            Y[gi][k] = st.y[gi]
            if ETA is not None:
                ETA[gi][k] = st.eta[gi]
            if k < T:
                U[gi][k] = st.u[gi]
        if k == T:
            break
        st.advance(int(sig[k]))
        if progress is not None and (k % every == 0):
            progress(k, T)
    if progress is not None:
        progress(T, T)
    y0 = X0 @ sc.leader.C.T
    followers: dict[int, FollowerTrace] = {}
    row = {fid: r for r, fid in enumerate(st.order)}
    for gi, g in enumerate(st.groups):
        for j, fid in enumerate(g.ids):
            y = Y[gi][:, j]
            followers[fid] = FollowerTrace(
                x=X[gi][:, j].copy(), w=W[:, row[fid]].copy(), y=squeeze1(y), e=squeeze1(y - y0),
                u=squeeze1(U[gi][:, j].copy()), eta=None if ETA is None else ETA[gi][:, j].copy(),
            )
    return Trajectory(k=np.arange(T + 1), sigma=sig.copy(), x0=X0, y0=squeeze1(y0),
                      followers=dict(sorted(followers.items())),
                      graph_names=tuple(g.name for g in sc.graphs), controller=sc.controller)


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


def run_stats(sc: Scenario, design: Design, steps: int | None = None, seed: int | None = None,
              negative_tol: float = 1e-10, progress: Progress | None = None) -> RunStats:
    """The same closed loop as ``simulate`` with O(N) memory: running minima and final errors."""
    T = sc.steps if steps is None else steps
    sig = switching_signal(sc, T, seed)
    st = Stepper(sc, design, seed)
    N = sc.N
    first_neg = np.full(N, -1, dtype=np.int64)
    # running minima entry by entry (elementwise, cheap); reduced per follower once at the end
    min_x = [x.copy() for x in st.x]
    min_w = st.w.copy()
    C0 = sc.leader.C
    every = max(1, T // 100)
    for k in range(T + 1):
        st.emit()
        for gi, g in enumerate(st.groups):
            np.minimum(min_x[gi], st.x[gi], out=min_x[gi])
            if min_x[gi].min() < -negative_tol:  # rare: only then find who went negative first
                fn = first_neg[g.rows]  # a view: writes go through
                fn[(st.x[gi] < -negative_tol).any(axis=1) & (fn < 0)] = k
        np.minimum(min_w, st.w, out=min_w)
        if k == T:
            break
        st.advance(int(sig[k]))
        if progress is not None and (k % every == 0):
            progress(k, T)
    min_state = np.empty(N)
    for gi, g in enumerate(st.groups):
        min_state[g.rows] = min_x[gi].min(axis=1)
    min_w = min_w.min(axis=1)
    y0 = laws.output(C0, st.x0)[0]
    err = np.empty(N)
    for gi, g in enumerate(st.groups):
        err[g.rows] = np.abs(st.y[gi] - y0).max(axis=1)
    return RunStats(ids=st.order, min_state=min_state, first_negative_step=first_neg, min_observer_entry=min_w,
                    final_abs_error=err, final_observer_error=np.linalg.norm(st.x0 - st.w, axis=1), steps=T)
