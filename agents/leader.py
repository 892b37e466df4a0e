"""The leader's state machine in a distributed run (the program is ``agents.process``).

The leader (agent 0) needs no inputs: x0(k+1) = A0 x0(k) (``laws.leader_step``, G = 1, as in the
simulator). So on every grant it publishes one ``LeaderBlock`` with x0 and y0 = C0 x0 for every
newly granted step at once -- one message per grant instead of one per step. The followers with
a_i0 = 1 read x0(k) from it; the clock records it.
"""

from __future__ import annotations

import numpy as np

from poscon.agents.base import AgentBase
from poscon.agents.links import link_counts
from poscon.shared.model.digest import experiment_digest
from poscon.shared.model.graphs import possible_neighbours
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import initial_states
from poscon.shared.record.derived import leader_output
from poscon.shared.sim import laws
from poscon.shared.timesource import SYSTEM_TIME, TimeSource
from poscon.shared.transport.base import Bus
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import MAX_WINDOW, VERSION, LeaderBlock


class LeaderAgent(AgentBase):
    role = "leader"
    needs_sigma = False

    def __init__(self, sc: Scenario, bus: Bus, run_id: str, T: int, seed: int | None, deadline: float, *,
                 time: TimeSource = SYSTEM_TIME) -> None:
        super().__init__(bus, run_id, T, deadline, time=time)
        self.agent_id = keys.LEADER_ID
        self.name = "leader"
        self.n_graphs = len(sc.graphs)
        self.link_counts = link_counts(sc.graphs)
        self.A0 = np.ascontiguousarray(sc.leader.A)
        self.C0 = np.ascontiguousarray(sc.leader.C)
        x0, _ = initial_states(sc, seed)
        self.x0 = x0[None, :].copy()
        """x0(next), shape (1, n0)."""
        self.next = 0
        self.peers = frozenset(i for i in sc.ids if keys.LEADER_ID in possible_neighbours(sc, i))
        self.digest = experiment_digest(sc, steps=T, seed=seed, run_id=run_id, protocol=VERSION)

    def _declare(self) -> None:
        self.pub = self.bus.publisher(keys.leader(self.run_id))

    def _on_grant_locked(self) -> None:
        while self.next <= self.upto:
            S = min(self.upto - self.next + 1, MAX_WINDOW)
            xs = np.empty((S, self.A0.shape[0]))
            for s in range(S):
                xs[s] = self.x0[0]
                if self.next + s < self.T:
                    self.x0 = laws.leader_step(self.A0, self.x0)
            self.pub.put(codec.encode(LeaderBlock(run_id=self.run_id, first=self.next, x0=xs,
                                                  y0=leader_output(self.C0, xs))))
            self.next += S
            self.last_step = self.next - 1
