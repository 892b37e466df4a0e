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


SIGNAL_CHUNK = 1 << 16
"""Steps of sigma made at a time: a long run's signal costs its own array, no temporaries of T."""


def switching_signal(sc: Scenario, steps: int | None = None, seed: int | None = None,
                     dtype: type = np.int64) -> np.ndarray:
    """sigma(k) for k = 0..T-1 as indices into ``sc.graphs`` (an array of length T, int64 unless
    ``dtype`` says otherwise: the clock of a long run keeps int16).

    periodic: order[(k // dwell) % len(order)]; sequence: the same over the explicit list;
    random: each dwell block draws uniformly from ``order`` with ``default_rng([seed, 1])``
    (drawn a chunk of blocks at a time from the one generator: the same values as one draw).
    """
    T = sc.steps if steps is None else steps
    sw = sc.switching
    idx = np.array([sc.graph_index(n) for n in sw.order], dtype=np.int64)
    out = np.empty(T, dtype=dtype)
    rng = np.random.default_rng([sc.seed if seed is None else seed, 1]) if sw.kind == "random" else None
    drawn = np.empty(0, dtype=np.int64)  # the block choices drawn so far beyond the last chunk
    first_block = 0
    for a in range(0, T, SIGNAL_CHUNK):
        blocks = np.arange(a, min(T, a + SIGNAL_CHUNK), dtype=np.int64) // sw.dwell
        if rng is None:
            out[a:a + len(blocks)] = idx[blocks % len(idx)]
            continue
        need = int(blocks[-1]) + 1 - first_block
        if need > len(drawn):
            drawn = np.concatenate([drawn, rng.integers(0, len(idx), need - len(drawn))])
        out[a:a + len(blocks)] = idx[drawn[blocks - first_block]]
        keep = int(blocks[-1]) - first_block  # the last block may go on into the next chunk
        drawn, first_block = drawn[keep:], first_block + keep
    return out
