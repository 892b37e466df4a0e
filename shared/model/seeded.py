"""Seeded random choices, in one place so that every consumer draws the same numbers.

The simulator, the agent processes and the run record all call these; each draw comes from its
own ``default_rng([seed, stream])`` (stream 0: initial states, 1: the switching signal), so one
choice never shifts another.
"""

from __future__ import annotations

import numpy as np

from poscon.shared.model.scenario import Scenario


def initial_states(sc: Scenario, seed: int | None = None) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """x0(0) and every x_i(0): the given ones, the others uniform in ``initial_range``.

    Drawn from ``default_rng([seed, 0])`` in the order leader, then followers by id; a given state
    draws nothing, so adding one explicit state does not change the others.
    """
    rng = np.random.default_rng([sc.seed if seed is None else seed, 0])
    lo, hi = sc.initial_range
    x0 = sc.leader.x if sc.leader.x is not None else rng.uniform(lo, hi, sc.leader.n)
    xs = {f.id: (f.x if f.x is not None else rng.uniform(lo, hi, f.n)) for f in sc.followers}
    return np.array(x0, dtype=float), {k: np.array(v, dtype=float) for k, v in xs.items()}


def switching_signal(sc: Scenario, steps: int | None = None, seed: int | None = None) -> np.ndarray:
    """sigma(k) for k = 0..T-1 as indices into ``sc.graphs`` (int64 array of length T).

    periodic: order[(k // dwell) % len(order)]; sequence: the same over the explicit list;
    random: each dwell block draws uniformly from ``order`` with ``default_rng([seed, 1])``.
    """
    T = sc.steps if steps is None else steps
    sw = sc.switching
    idx = np.array([sc.graph_index(n) for n in sw.order], dtype=np.int64)
    blocks = np.arange(T, dtype=np.int64) // sw.dwell
    if sw.kind == "random":
        rng = np.random.default_rng([sc.seed if seed is None else seed, 1])
        nblocks = int(blocks[-1]) + 1 if T else 0
        choice = idx[rng.integers(0, len(idx), nblocks)]
        return choice[blocks]
    return idx[blocks % len(idx)]
