"""Leader process of a distributed run: ``poscon leader SCENARIO [--steps T] [--seed S] [flags]``.

The leader (agent 0) needs no inputs: x0(k+1) = A0 x0(k) (``laws.leader_step``, G = 1, as in the
simulator). So on every grant it publishes one ``LeaderBlock`` with x0 and y0 = C0 x0 for every
newly granted step at once -- one message per grant instead of one per step. The followers with
a_i0 = 1 read x0(k) from it; the clock records it.
"""

from __future__ import annotations

import sys
from typing import Sequence

import numpy as np

from poscon.agents.follower import AgentBase, agent_parser, run_agent
from poscon.shared.sim import laws
from poscon.shared.cli.options import runtime_options
from poscon.shared.errors import ScenarioError
from poscon.shared.model.graphs import possible_neighbours
from poscon.shared.wire import codec, keys
from poscon.shared.record.rows import Shapes
from poscon.shared.wire.messages import MAX_WINDOW, LeaderBlock
from poscon.shared.model.scenario import Scenario, initial_states, load_scenario
from poscon.shared.transport.base import Bus


class LeaderAgent(AgentBase):
    role = "leader"
    needs_sigma = False

    def __init__(self, sc: Scenario, bus: Bus, run_id: str, T: int, seed: int | None, deadline: float) -> None:
        super().__init__(bus, run_id, T, deadline)
        self.agent_id = keys.LEADER_ID
        self.name = "leader"
        self.n_graphs = len(sc.graphs)
        self.shapes = Shapes.of(sc)
        self.A0 = np.ascontiguousarray(sc.leader.A)
        self.C0 = np.ascontiguousarray(sc.leader.C)
        x0, _ = initial_states(sc, seed)
        self.x0 = x0[None, :].copy()
        """x0(next), shape (1, n0)."""
        self.next = 0
        self.peers = frozenset(i for i in sc.ids if keys.LEADER_ID in possible_neighbours(sc, i))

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
            ys = xs @ self.C0.T
            self.pub.put(codec.encode(LeaderBlock(run_id=self.run_id, first=self.next, x0=xs, y0=ys)))
            self.next += S
            self.last_step = self.next - 1


def main(argv: Sequence[str] | None = None) -> int:
    args = agent_parser("poscon leader", False).parse_args(argv)
    opts = runtime_options(args)
    sc = load_scenario(args.scenario)
    T = sc.steps if args.steps is None else args.steps
    if T < 1:
        raise ScenarioError("--steps", f"must be >= 1, found {T}")
    return run_agent(lambda bus: LeaderAgent(sc, bus, opts.run_id, T, args.seed, opts.deadline), opts)


if __name__ == "__main__":
    sys.exit(main())
