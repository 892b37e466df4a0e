"""A follower's state machine in a distributed run (the program is ``agents.process``).

The agent holds only its own model (A_i, B_i, C_i), its gains, the leader's A0, mu, and which
agents can be its neighbours in which graph (``model.graphs``). Each step k it

1. sends w_i(k) in one ``ObserverState`` on the key of graph sigma(k) (``keys.observer``), which
   only its out-neighbours of that graph (``graphs.out_neighbours``) subscribe to;
2. forms y_i(k), u_i(k) (``laws.follower_emit``: no neighbour data needed) and files the record
   row of step k in the one row layout (``record.rows``), sent to the clock in ``RecordBlock``s;
3. waits for w_j(k) of the in-neighbours of the *current* graph G_sigma(k) (and x0(k) when
   a_i0 = 1), and takes the step ``laws.follower_advance`` with them, summed in
   ``graphs.neighbours`` order: the simulator's step (G = 1), so the values are its values; then
   goes on with step k+1 once the clock's grant allows it.

Where it decides which neighbours to read: ``_accept`` (what a received state may be used for)
and ``_pump`` (which states step k needs). Anything else that arrives is dropped and counted per
reason (``messages.DROP_REASONS``); the counts go to the clock in the final ``Report``.
All the work happens inside the subscriber callbacks (under one lock), on the thread that
received the message: no thread hand-off.
"""

from __future__ import annotations

import numpy as np

from poscon.agents.base import AgentBase
from poscon.shared.errors import ProtocolError
from poscon.shared.model.gains import FollowerGains
from poscon.shared.model.graphs import neighbours, out_neighbours, possible_neighbours
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import initial_states
from poscon.shared.record.rows import Shapes
from poscon.shared.sim import laws
from poscon.shared.timesource import SYSTEM_TIME, TimeSource
from poscon.shared.transport.base import Bus
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import MAX_WINDOW, RecordBlock

_EMPTY: dict = {}


class FollowerAgent(AgentBase):
    """One follower's state machine. Shapes: x, eta (1, n); w (1, n0); everything G = 1."""

    role = "follower"

    def __init__(self, sc: Scenario, gains: FollowerGains, mu: float, fid: int, bus: Bus, run_id: str,
                 T: int, seed: int | None, deadline: float, *, time: TimeSource = SYSTEM_TIME) -> None:
        super().__init__(bus, run_id, T, deadline, time=time)
        f = sc.follower(fid)
        self.agent_id = fid
        self.name = f"follower {fid}"
        self.shapes = Shapes.of(sc)
        self.n_graphs = len(sc.graphs)
        self.of = sc.controller == "output"
        K3 = gains.K3 if self.of else np.zeros((f.n, f.q))
        self.fb = laws.FollowerBatch.stack([(f.A, f.B, f.C, gains.K1, gains.K2, K3)])
        self.A0 = np.ascontiguousarray(sc.leader.A)
        self.mu = float(mu)
        self.nbrs: tuple[tuple[int, ...], ...] = tuple(neighbours(g, fid) for g in sc.graphs)
        """In-neighbours per graph, in summation order (leader 0 first when a_i0 = 1)."""
        self.need = tuple(tuple((j, p) for j in nb if j != keys.LEADER_ID) for p, nb in enumerate(self.nbrs))
        """Inbox entries step k needs when sigma(k) = p."""
        self.hears_leader = tuple(keys.LEADER_ID in nb for nb in self.nbrs)
        self.possible = possible_neighbours(sc, fid)
        self.outs = tuple(out_neighbours(g, fid) for g in sc.graphs)
        """Who listens to us in each graph."""
        self.peers = frozenset(self.possible) | frozenset().union(*self.outs)
        _, xs = initial_states(sc, seed)
        self.k = 0
        self.x = xs[fid][None, :].copy()
        self.eta = np.zeros((1, f.n))
        self.w = np.zeros((1, sc.leader.n))
        self.out: laws.StepOut | None = None
        self.published = False
        self.inbox: dict[int, dict[tuple[int, int], np.ndarray]] = {}
        """step -> {(sender, graph of its key): w (1, n0)}."""
        self.lead: dict[int, np.ndarray] = {}
        """step -> x0(step), from the leader's blocks."""
        self.rows = np.empty((MAX_WINDOW, self.shapes.row_width(fid)))
        self.nrec = 0
        self.rec_first = 0
        self.flush_every = 1
        self.flushed_at = -1
        self.sent = -1
        """Last step whose w has been sent."""

    def _declare(self) -> None:
        rid, fid = self.run_id, self.agent_id
        self.record_pub = self.bus.publisher(keys.record(rid, fid))
        self.obs_pub = {p: self.bus.publisher(keys.observer(rid, fid, p))
                        for p in range(self.n_graphs) if self.outs[p]}
        for p, nb in enumerate(self.nbrs):
            for j in nb:
                if j != keys.LEADER_ID:
                    self.bus.subscribe(keys.observer(rid, j, p), self._make_on_obs(j, p))
        if keys.LEADER_ID in self.possible:
            self.bus.subscribe(keys.leader(rid), self._on_leader)

    def _make_on_obs(self, j: int, p: int):
        shapes, rid, lock, drops, decode = self.shapes, self.run_id, self.lock, self.drops, codec.decode_observer

        def on_obs(payload: bytes) -> None:
            # the hot path, so ``codec.decode_or_drop`` written out: one call less per message
            try:
                _, _, s, w = decode(payload, shapes, rid, j)
            except ProtocolError as e:
                drops.add(e.reason)
                return
            with lock:
                if self._accept(j, p, s, w):
                    self._pump()

        return on_obs

    def _on_leader(self, payload: bytes) -> None:
        b = codec.decode_or_drop(self.drops, codec.decode_leader_block, payload, self.shapes, self.run_id)
        if b is None:
            return
        with self.lock:
            took = False
            for s, row in zip(b.steps, b.x0):
                if self.k <= s < self.T and s not in self.lead:
                    self.lead[s] = row
                    took = True
            if took:
                self._pump()

    def _accept(self, j: int, p: int, s: int, w: np.ndarray) -> bool:
        """File w_j(s), sent for graph p, if it can be used; else count the drop. Holds the lock."""
        if s < self.k:
            q = self.sigma.get(s)  # None: too old to tell
            self.drops.add("wrong_step" if q is None else "not_neighbour" if q != p else "duplicate")
            return False
        if s >= self.T or s > self.k + self.window:
            self.drops.add("wrong_step")
            return False
        q = self.sigma.get(s)
        if q is not None and q != p:
            self.drops.add("not_neighbour")  # sent for a graph that is not the one of step s
            return False
        box = self.inbox.get(s)
        if box is None:
            box = self.inbox[s] = {}
        elif (j, p) in box:
            self.drops.add("duplicate")
            return False
        box[(j, p)] = w
        return True

    def _on_grant_locked(self) -> None:
        self.flush_every = max(1, self.window // 4)
        self._pump()

    def _pump(self) -> None:
        """Publish and advance as far as grants and received states allow; flush the record rows
        when enough have gathered or when waiting for a grant. Caller holds the lock."""
        while True:
            k = self.k
            if not self.published:
                if k > self.upto:
                    break
                self._emit(k)
            if k >= self.T:
                break
            p = self.sigma[k]
            box = self.inbox.get(k, _EMPTY)
            lead = self.lead.get(k)
            if lead is None and self.hears_leader[p]:
                break
            for key in self.need[p]:
                if key not in box:
                    break
            else:
                self._advance(k, p, self.nbrs[p], box, lead)
                continue
            break  # a neighbour's w(k) is still missing
        if self.nrec and (self.nrec >= self.flush_every or self.k > self.upto or self.k >= self.T):
            self._flush()

    def _send_w(self, k: int) -> None:
        """w(k) to the listeners of graph sigma(k): the only thing on the critical path."""
        if k < self.T and self.sent < k:
            pub = self.obs_pub.get(self.sigma[k])
            if pub is not None:
                pub.put(codec.encode_observer_state(self.run_id, self.agent_id, k, self.w[0]))
            self.sent = k

    def _send_next(self, w_next: np.ndarray) -> None:
        """``on_w`` of the step k -> k+1: w(k+1) to the listeners of graph sigma(k+1)."""
        self.w = w_next
        self._send_w(self.k + 1)

    def _emit(self, k: int) -> None:
        """w(k) out first; then y(k), u(k) (``laws.follower_emit``) and the record row of step k."""
        self._send_w(k)
        out = self.out = laws.follower_emit(self.fb, self.of, self.x, self.eta, self.w)
        if self.nrec == 0:
            self.rec_first = k
        n = self.nrec
        # the row of step k in the one record layout (``record.rows``), in one copy
        np.concatenate(self.shapes.row_parts(self.w, self.x, self.eta, out.y, out.u), axis=1,
                       out=self.rows[n:n + 1])
        self.nrec = n + 1
        if self.nrec == MAX_WINDOW:
            self._flush()
        self.published = True
        self.last_step = k

    def _advance(self, k: int, p: int, nb: tuple[int, ...], box: dict, lead: np.ndarray | None) -> None:
        """State k -> k+1 by ``laws.follower_advance``, the step the simulator takes (G = 1).
        w(k+1) is sent as soon as it exists, before the plant update (``on_w``)."""
        for (j, q) in box:
            if q != p or j not in nb:
                self.drops.add("not_neighbour")  # arrived before sigma(k) was known
        self.inbox.pop(k, None)
        self.lead.pop(k, None)
        self._forget_sigma(k + 1 - MAX_WINDOW)
        if nb:
            # one (1, n0) row per neighbour, in summation order: the simulator's sum, bit for bit
            wv = laws.consensus_term(self.w, [lead[None] if j == keys.LEADER_ID else box[(j, p)] for j in nb])
        else:
            wv = np.zeros_like(self.w)
        send = self._send_next if k + 1 <= self.upto else None
        self.x, self.eta, self.w = laws.follower_advance(self.fb, self.of, self.A0, self.mu, self.x, self.eta,
                                                         self.w, self.out, wv, on_w=send)
        self.k = k + 1
        self.published = False

    def _flush(self) -> None:
        blk = RecordBlock(run_id=self.run_id, sender=self.agent_id, first=self.rec_first,
                          rows=self.rows[: self.nrec])
        self.record_pub.put(codec.encode(blk))
        self.rec_first += self.nrec
        self.nrec = 0

    def idle(self) -> None:
        """Called by the main loop between waits: send rows held while stuck (for the clock's
        diagnosis of which agent a stalled step waits for)."""
        with self.lock:
            if self.nrec and self.flushed_at == self.k:
                self._flush()
            self.flushed_at = self.k
