"""The realization of a fault plan over one run: which links drop, which are delayed, who is absent.

``realize(plan, sc, sigma, seed)`` resolves every random choice of the plan in advance, so the
simulator and the clock of a distributed run (which sends it with the grants) apply the same one.

Random streams, each ``numpy.random.default_rng(key)`` with seed = the scenario's seed or ``--seed``
([seed, 0] and [seed, 1] are the initial states and the switching signal, in ``model.seeded``):

    [seed, 2, n, j, i]      bernoulli fault #n, link j -> i: one uniform per step of the window
                            (with ``both``, (j, i) sorted: a link and its reverse draw alike)
    [seed, 2, n, j, i, 0]   gilbert fault #n, link j -> i: the sojourn lengths, good first, in
                            blocks of GILBERT_BLOCK (good, bad) pairs
    [seed, 2, n, j, i, 1]   gilbert fault #n, link j -> i: one uniform per step (the loss draw)

Each link of each fault draws from its own stream at every step of the window, in use or not, so
its losses depend neither on the switching signal, nor on the other links or faults, nor on T
(a longer run's realization extends a shorter one's).

Semantics:
- Link j -> i is *in use* at step k if it is a link of graph sigma(k) (an arc, or a leader link
  when j = 0). Only links in use drop or are delayed: a fault on a link not in use changes nothing.
- A drop wins over a delay; of several delays of one link at one step the largest d applies; d is
  cut to k (a delay reaching before step 0 reads the initial state).
- A crashed follower is absent for steps [step, step + restart_after): it does not step (its
  states are held) and every link into and out of it is dropped. The drop rows do not list these
  links (they follow from the absence); ``dropped``, ``dropped_positions`` and ``kept`` include them.

Record form (``arrays()``, keys of ``trajectory.npz``, int64; ``realization_from_arrays`` inverts it):

    fault_drops   (D, 3) rows [k, j, i], sorted, unique: link j -> i in use at k and not used
                  (planned, or lost in a run under --link-timeout)
    fault_delays  (E, 4) rows [k, j, i, d], sorted by (k, j, i), unique: i used w_j(k - d)
    fault_absent  (A, 3) rows [i, start, stop]: follower i absent for steps [start, stop), sorted
                  by (i, start), disjoint and not touching
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from poscon.shared.errors import ScenarioError
from poscon.shared.model.faults import MAX_DELAY, Bernoulli, Crash, Delay, FaultPlan, Gilbert, LinkFault
from poscon.shared.model.scenario import Graph, Scenario
from poscon.shared.model.seeded import switching_signal

FAULT_STREAM = 2
"""Second entry of every fault stream's key (0: initial states, 1: switching signal)."""

GILBERT_BLOCK = 64
"""(good, bad) sojourn pairs drawn at a time: fixed, so the draws do not depend on the window."""

RECORD_KEYS = ("fault_drops", "fault_delays", "fault_absent")
"""The keys of the record form in ``trajectory.npz``."""

RECORD_COLUMNS = (3, 4, 3)
"""Columns of each record array, in ``RECORD_KEYS`` order."""


def _frozen_int(a: np.ndarray, cols: int) -> np.ndarray:
    out = np.array(a, dtype=np.int64).reshape(-1, cols)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class FaultRealization:
    """A plan's effect at every step k = 0..T-1 of one run. Arrays are int64 and read-only."""

    sigma: np.ndarray
    """(T,) the graph index of each step (the switching signal the realization was made for)."""
    links: tuple[np.ndarray, ...]
    """links[p] (L_p, 2): rows [j, i] of graph p, sorted (leader links, j = 0, first)."""
    drops: np.ndarray
    """(D, 3) rows [k, j, i]: see the module docstring."""
    drop_pos: np.ndarray
    """(D,) where each drop's link sits in links[sigma[k]]."""
    drop_offsets: np.ndarray
    """(T + 1,) the drops of step k are rows drop_offsets[k]:drop_offsets[k + 1]."""
    delays: np.ndarray
    """(E, 4) rows [k, j, i, d]."""
    delay_pos: np.ndarray
    """(E,) where each delay's link sits in links[sigma[k]] (its bit in a grant's mask)."""
    delay_offsets: np.ndarray
    """(T + 1,) the delays of step k are rows delay_offsets[k]:delay_offsets[k + 1]."""
    absent: np.ndarray
    """(A, 3) rows [i, start, stop]."""

    @property
    def T(self) -> int:
        return len(self.sigma)

    @property
    def has_delays(self) -> bool:
        return len(self.delays) > 0

    @property
    def has_absence(self) -> bool:
        return len(self.absent) > 0

    def absent_at(self, k: int) -> np.ndarray:
        """The followers absent at step k, ascending."""
        a = self.absent
        return a[(a[:, 1] <= k) & (k < a[:, 2]), 0]

    def dropped_positions(self, k: int) -> np.ndarray:
        """Positions in links[sigma[k]] of the links not used at k (dropped, or of an absent follower)."""
        pos = self.drop_pos[self.drop_offsets[k]:self.drop_offsets[k + 1]]
        if self.has_absence:
            who = self.absent_at(k)
            if len(who):
                L = self.links[self.sigma[k]]
                pos = np.union1d(pos, np.flatnonzero(np.isin(L[:, 0], who) | np.isin(L[:, 1], who)))
        return pos

    def kept(self, k: int) -> np.ndarray:
        """(L_p,) bool over links[sigma[k]]: True where the link is used at step k."""
        mask = np.ones(len(self.links[self.sigma[k]]), dtype=bool)
        mask[self.dropped_positions(k)] = False
        return mask

    def dropped(self, k: int) -> np.ndarray:
        """(D_k, 2) rows [j, i]: the links of graph sigma(k) not used at step k, sorted."""
        return self.links[self.sigma[k]][self.dropped_positions(k)]

    def delayed(self, k: int) -> np.ndarray:
        """(E_k, 3) rows [j, i, d]: i uses w_j(k - d) at step k."""
        return self.delays[self.delay_offsets[k]:self.delay_offsets[k + 1], 1:]

    def effective_graph(self, sc: Scenario, k: int) -> Graph:
        """Graph sigma(k) without the links not used at step k (same name)."""
        rows = self.links[self.sigma[k]][self.kept(k)]
        return Graph(name=sc.graphs[self.sigma[k]].name,
                     arcs=tuple((int(j), int(i)) for j, i in rows if j != 0),
                     leader=tuple(int(i) for j, i in rows if j == 0))

    def arrays(self) -> dict[str, np.ndarray]:
        """The record form (module docstring)."""
        return dict(zip(RECORD_KEYS, (self.drops, self.delays, self.absent)))


# ---- construction and validation (one path for planned and recorded realizations) -------------

def graph_link_rows(g: Graph) -> np.ndarray:
    """(L, 2) rows [j, i] of graph g, sorted: leader links [0, i] then the arcs (``Graph.links``)."""
    return np.array(g.links, dtype=np.int64).reshape(-1, 2)


def _base(sc: Scenario) -> int:
    return max(sc.ids, default=0) + 1


def _codes(rows: np.ndarray, base: int) -> np.ndarray:
    """One integer per [j, i] row, in the rows' sort order."""
    return rows[:, 0] * base + rows[:, 1]


def _positions(rows: np.ndarray, sigma: np.ndarray, links: tuple[np.ndarray, ...], base: int) -> np.ndarray:
    """Where the link of each [k, j, i, ...] row sits in links[sigma[k]]; -1 where it is not in use."""
    pos = np.full(len(rows), -1, dtype=np.int64)
    if not len(rows):
        return pos
    graph = sigma[rows[:, 0]]
    for p, L in enumerate(links):
        sel = np.flatnonzero(graph == p)
        if not len(sel) or not len(L):
            continue
        codes = _codes(L, base)
        want = _codes(rows[sel, 1:3], base)
        at = np.minimum(np.searchsorted(codes, want), len(codes) - 1)
        pos[sel] = np.where(codes[at] == want, at, -1)
    return pos


def _check_rows(where: str, rows: np.ndarray, cols: int, T: int, base: int) -> np.ndarray:
    """Integer rows [k, j, i, ...] with 0 <= k < T, strictly increasing in (k, j, i)."""
    a = np.asarray(rows)
    if a.ndim != 2 or a.shape[1] != cols or (a.size and not np.issubdtype(a.dtype, np.integer)):
        raise ScenarioError(where, f"expected an integer array of shape (rows, {cols}), found "
                                   f"{a.dtype} {a.shape}")
    a = a.astype(np.int64)
    bad = np.flatnonzero((a[:, 0] < 0) | (a[:, 0] >= T)) if len(a) else []
    if len(bad):
        raise ScenarioError(where, f"row {bad[0]} {a[bad[0]].tolist()}: step outside [0, {T})")
    bad = np.flatnonzero(np.diff(_step_codes(a, base)) <= 0)
    if len(bad):
        raise ScenarioError(where, f"row {bad[0] + 1} {a[bad[0] + 1].tolist()}: not sorted by (k, j, i) "
                                   "or given twice")
    return a


def _check_absent(where: str, rows: np.ndarray, sc: Scenario, T: int) -> np.ndarray:
    a = np.asarray(rows)
    if a.ndim != 2 or a.shape[1] != 3 or (a.size and not np.issubdtype(a.dtype, np.integer)):
        raise ScenarioError(where, f"expected an integer array of shape (rows, 3), found {a.dtype} {a.shape}")
    a = a.astype(np.int64)
    ids = set(sc.ids)
    for r, (i, start, stop) in enumerate(a.tolist()):
        if i not in ids:
            raise ScenarioError(where, f"row {r} {[i, start, stop]}: unknown follower {i}")
        if not 0 <= start < stop <= T:
            raise ScenarioError(where, f"row {r} {[i, start, stop]}: need 0 <= start < stop <= {T}")
        if r and (a[r - 1, 0] > i or (a[r - 1, 0] == i and a[r - 1, 2] >= start)):
            raise ScenarioError(where, f"row {r} {[i, start, stop]}: not sorted by (i, start), or overlaps "
                                       "or touches the row before")
    return a


def _assemble(sc: Scenario, sigma: np.ndarray, drops: np.ndarray, delays: np.ndarray, absent: np.ndarray,
              source: str) -> FaultRealization:
    """Validate a realization in its canonical (record) form and index it."""
    T, base = len(sigma), _base(sc)
    if len(sigma) and (sigma.min() < 0 or sigma.max() >= len(sc.graphs)):
        raise ScenarioError(f"{source}: sigma", f"graph indices must be in [0, {len(sc.graphs)})")
    links = tuple(graph_link_rows(g) for g in sc.graphs)
    drops = _check_rows(f"{source}: fault_drops", drops, 3, T, base)
    delays = _check_rows(f"{source}: fault_delays", delays, 4, T, base)
    absent = _check_absent(f"{source}: fault_absent", absent, sc, T)
    pos = {name: _positions(rows, sigma, links, base) for name, rows in (("fault_drops", drops),
                                                                           ("fault_delays", delays))}
    for name, rows in (("fault_drops", drops), ("fault_delays", delays)):
        bad = np.flatnonzero(pos[name] < 0)
        if len(bad):
            k, j, i = rows[bad[0], :3].tolist()
            raise ScenarioError(f"{source}: {name}", f"row {bad[0]} {rows[bad[0]].tolist()}: the link {j} -> {i} "
                                                     f"is not in use at step {k} (graph {sc.graphs[sigma[k]].name!r})")
    bad = np.flatnonzero((delays[:, 3] < 1) | (delays[:, 3] > np.minimum(delays[:, 0], MAX_DELAY)))
    if len(bad):
        raise ScenarioError(f"{source}: fault_delays", f"row {bad[0]} {delays[bad[0]].tolist()}: need "
                                                       f"1 <= d <= min(k, MAX_DELAY = {MAX_DELAY})")
    clash = (np.isin(_step_codes(delays, base), _step_codes(drops, base)) | _touches(delays, absent)
             if len(delays) else np.zeros(0, dtype=bool))
    if clash.any():
        r = int(np.flatnonzero(clash)[0])
        raise ScenarioError(f"{source}: fault_delays", f"row {r} {delays[r].tolist()}: the link is not used "
                                                       "at that step (dropped, or its follower absent)")
    steps = np.arange(T + 1)
    return FaultRealization(
        sigma=_frozen_int(sigma, 1).ravel(), links=tuple(_frozen_int(L, 2) for L in links),
        drops=_frozen_int(drops, 3), drop_pos=_frozen_int(pos["fault_drops"], 1).ravel(),
        drop_offsets=_frozen_int(np.searchsorted(drops[:, 0], steps), 1).ravel(),
        delays=_frozen_int(delays, 4), delay_pos=_frozen_int(pos["fault_delays"], 1).ravel(),
        delay_offsets=_frozen_int(np.searchsorted(delays[:, 0], steps), 1).ravel(),
        absent=_frozen_int(absent, 3))


def _step_codes(rows: np.ndarray, base: int) -> np.ndarray:
    """One integer per [k, j, i, ...] row, in (k, j, i) order."""
    return (rows[:, 0] * base + rows[:, 1]) * base + rows[:, 2]


def _touches(rows: np.ndarray, absent: np.ndarray) -> np.ndarray:
    """(R,) bool: row [k, j, i, ...] has j or i absent at step k."""
    hit = np.zeros(len(rows), dtype=bool)
    for i, start, stop in absent.tolist():
        hit |= (rows[:, 0] >= start) & (rows[:, 0] < stop) & ((rows[:, 1] == i) | (rows[:, 2] == i))
    return hit


def cut_record(arrays: Mapping[str, np.ndarray], K: int) -> dict[str, np.ndarray]:
    """The record form (as ``FaultRealization.arrays`` gives it) of the first K steps: drop and delay
    rows of steps k < K, absences cut to [start, min(stop, K)) (a partial record keeps the faults of
    the steps it has)."""
    drops, delays, absent = (np.asarray(a, dtype=np.int64) for a in complete_record(arrays).values())
    absent = absent[absent[:, 1] < K].copy()
    absent[:, 2] = np.minimum(absent[:, 2], K)
    return dict(zip(RECORD_KEYS, (drops[drops[:, 0] < K], delays[delays[:, 0] < K], absent)))


def complete_record(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The record arrays with a missing key as an empty array (none of that kind), as stored."""
    return {k: arrays[k] if k in arrays else np.zeros((0, c), dtype=np.int64)
            for k, c in zip(RECORD_KEYS, RECORD_COLUMNS)}


def realization_from_arrays(arrays: Mapping[str, np.ndarray], sc: Scenario, sigma: np.ndarray,
                            source: str = "trajectory.npz") -> FaultRealization:
    """The inverse of ``FaultRealization.arrays``: a recorded realization (``--faults-from``),
    checked against ``sc`` and ``sigma``. A missing key means none of that kind."""
    return _assemble(sc, np.asarray(sigma, dtype=np.int64), *complete_record(arrays).values(), source=source)


# ---- the seeded realization of a plan --------------------------------------------------------

def _bad_steps(rng: np.random.Generator, W: int, p_enter: float, p_exit: float) -> np.ndarray:
    """(W,) bool: the Gilbert chain is bad at step s of the window (good at s = 0).

    Sojourns alternate good, bad, good, ...; a good one lasts Geometric(p_enter) steps, a bad one
    Geometric(p_exit) (mean 1 / p_exit); a zero probability is a sojourn that never ends."""
    never = np.int64(W + 1)
    lengths: list[np.ndarray] = []
    covered = 0
    while covered < W:
        g = rng.geometric(p_enter, GILBERT_BLOCK) if p_enter > 0 else np.full(GILBERT_BLOCK, never)
        b = rng.geometric(p_exit, GILBERT_BLOCK) if p_exit > 0 else np.full(GILBERT_BLOCK, never)
        pair = np.minimum(np.stack([g, b], axis=1).ravel(), never)
        lengths.append(pair)
        covered += int(pair.sum())
    seq = np.concatenate(lengths) if lengths else np.zeros(0, dtype=np.int64)
    ends = np.minimum(np.cumsum(seq), W)
    lens = np.diff(ends, prepend=0)
    return np.repeat(np.arange(len(seq)) % 2 == 1, lens)


def _losses(f: LinkFault, seed: int, j: int, i: int, W: int) -> np.ndarray:
    """(W,) bool: fault f takes link j -> i at step s of its window (if the link is in use then)."""
    key = [seed, FAULT_STREAM, f.number, *(sorted((j, i)) if f.both else (j, i))]
    if isinstance(f, Bernoulli):
        return np.random.default_rng(key).random(W) < f.p
    if isinstance(f, Gilbert):
        bad = _bad_steps(np.random.default_rng(key + [0]), W, f.p_enter, f.p_exit)
        return np.random.default_rng(key + [1]).random(W) < np.where(bad, f.loss, f.loss_good)
    return np.ones(W, dtype=bool)


def _link_rows(plan: FaultPlan, sc: Scenario, sigma: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(drops, delays): the rows of every link fault, merged (drops unique, the largest d per link
    and step), not yet reconciled with each other or with absences."""
    T, base = len(sigma), _base(sc)
    links = [graph_link_rows(g) for g in sc.graphs]
    codes = np.unique(np.concatenate([_codes(L, base) for L in links] + [np.zeros(0, np.int64)]))
    universe = np.stack([codes // base, codes % base], axis=1)
    in_graph = np.stack([np.isin(codes, _codes(L, base)) for L in links], axis=1)
    index = {(int(j), int(i)): n for n, (j, i) in enumerate(universe.tolist())}
    drops, delays, delay_d = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for f in plan.faults:
        if not isinstance(f, LinkFault):
            continue
        start, stop = f.start, T if f.stop is None else min(f.stop, T)
        if start >= stop:
            continue
        if f.links is not None and not all(link in index for link in f.links):
            raise ScenarioError(f"{plan.source}: fault #{f.number} ({f.kind}): links",
                                "names a link of no graph of this scenario (the plan was made for another)")
        chosen = range(len(universe)) if f.links is None else [index[link] for link in f.links]
        for n in chosen:
            j, i = universe[n].tolist()
            ks = start + np.flatnonzero(_losses(f, seed, j, i, stop - start) & in_graph[n, sigma[start:stop]])
            (delays if isinstance(f, Delay) else drops).append(ks * (base * base) + codes[n])
            if isinstance(f, Delay):
                delay_d.append(np.minimum(ks, f.d))
    drop = np.sort(np.concatenate(drops))  # sort and dedupe: np.unique hashes, slower on millions of codes
    drop = drop[np.append(True, drop[1:] != drop[:-1])[:len(drop)]]
    dc, dd = np.concatenate(delays), np.concatenate(delay_d)
    order = np.lexsort((dd, dc))
    dc, dd = dc[order], dd[order]
    last = np.append(dc[1:] != dc[:-1], True)[:len(dc)]  # the largest d of each (k, j, i)
    return _decode(drop, base), np.column_stack([_decode(dc[last], base), dd[last]])


def _decode(step_codes: np.ndarray, base: int) -> np.ndarray:
    """The rows [k, j, i] of ``_step_codes``."""
    return np.stack([step_codes // (base * base), step_codes // base % base, step_codes % base], axis=1)


def absences(plan: FaultPlan, T: int) -> np.ndarray:
    """(A, 3) rows [i, start, stop] of every crash, cut to T and merged per follower (they depend on
    the plan and T only: the launcher knows them before any realization)."""
    spans = sorted((f.agent, f.step, T if f.restart_after is None else min(f.step + f.restart_after, T))
                   for f in plan.faults if isinstance(f, Crash) and f.step < T)
    merged: list[list[int]] = []
    for i, start, stop in spans:
        if merged and merged[-1][0] == i and start <= merged[-1][2]:
            merged[-1][2] = max(merged[-1][2], stop)
        else:
            merged.append([i, start, stop])
    return np.array(merged, dtype=np.int64).reshape(-1, 3)


def realize(plan: FaultPlan, sc: Scenario, sigma: np.ndarray, seed: int | None = None) -> FaultRealization:
    """The plan's effect at every step of a run with switching signal ``sigma`` (T = len(sigma)),
    drawn from ``seed`` (default: the scenario's) as the module docstring says."""
    sigma = np.asarray(sigma, dtype=np.int64).ravel()
    seed = sc.seed if seed is None else seed
    if seed < 0:
        raise ScenarioError("seed", f"must be >= 0, found {seed}")
    drops, delays = _link_rows(plan, sc, sigma, seed)
    absent = absences(plan, len(sigma))
    base = _base(sc)
    if len(delays):
        used = ~np.isin(_step_codes(delays, base), _step_codes(drops, base)) & ~_touches(delays, absent)
        delays = delays[used & (delays[:, 3] >= 1)]  # d cut to k: nothing is delayed at step 0
    return _assemble(sc, sigma, drops, delays, absent, source=plan.source)


def realize_scenario(sc: Scenario, steps: int | None = None, seed: int | None = None) -> FaultRealization | None:
    """The realization of the scenario's own ``[[fault]]`` tables for a run of ``steps`` (default
    ``sc.steps``) with ``seed`` (default the scenario's), or None when it has none: what a run of
    ``sc`` applies (``simulate(..., faults=realize_scenario(sc, T, seed))``)."""
    if sc.faults is None:
        return None
    return realize(sc.faults, sc, switching_signal(sc, steps, seed), seed)
