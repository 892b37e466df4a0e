"""The state a lost follower is held at: its step k-1 -> k, computed by the clock from the record.

Under ``--on-agent-loss continue`` a follower whose row of step k never comes is declared absent
from k on. The model (the simulator's, ``fault_realization``): an absent follower holds the state
of its absence's first step, computed by its ordinary step from k - 1. The follower did not send
that state, so the clock computes it as the follower would: the same laws
(``laws.consensus_term``, then ``laws.follower_step``) with G = 1, from its record row of step
k - 1 and the w(k-1) of the in-neighbours it used then -- the same bits. The row of step k is
then what the follower would have filed (u included; the record shows u = NaN while it is
absent, as the simulator's does).
"""

from __future__ import annotations

import numpy as np

from poscon.shared.model.gains import FollowerGains
from poscon.shared.model.scenario import Scenario
from poscon.shared.record.rows import Shapes
from poscon.shared.sim import laws


def held_row(sc: Scenario, shapes: Shapes, gains: FollowerGains, mu: float, fid: int, prev: np.ndarray,
             nbr_w: list[np.ndarray]) -> np.ndarray:
    """Follower fid's record row of step k from its row ``prev`` of step k - 1 and ``nbr_w``, the
    (n0,) w(k-1) (x0(k-1) for the leader) of each in-neighbour it used at k - 1, in
    ``graphs.neighbours`` order."""
    f = sc.follower(fid)
    of = sc.controller == "output"
    K3 = gains.K3 if of else np.zeros((f.n, f.q))
    fb = laws.FollowerBatch.stack([(f.A, f.B, f.C, gains.K1, gains.K2, K3)], of)
    row = prev[None].copy()
    w = row[:, shapes.row_slices(fid).w]
    wv = laws.consensus_term(w, [v[None, :] for v in nbr_w]) if nbr_w else np.zeros_like(w)
    return laws.follower_step(fb, np.ascontiguousarray(sc.leader.A), float(mu), row, wv)[0]
