"""A follower's state machine in a distributed run (the program is ``agents.process``).

The agent holds only its own model (A_i, B_i, C_i), its gains, the leader's A0, mu, and which
agents can be its neighbours in which graph (``model.graphs``). Each step k it

1. sends w_i(k) in one ``ObserverState`` on the key of graph sigma(k) (``keys.observer``), which
   only its out-neighbours of that graph (``graphs.out_neighbours``) subscribe to;
2. forms y_i(k), u_i(k) (``laws.follower_emit``: no neighbour data needed) and files the record
   row of step k in the one row layout (``record.rows``), sent to the clock in ``RecordBlock``s;
   the state itself lives in that row (two rows taking turns, ``state``), stepped in place;
3. waits for w_j(k) of the in-neighbours of the *current* graph G_sigma(k) (and x0(k) when
   a_i0 = 1), and takes the step of ``laws.follower_step`` with them, summed in
   ``graphs.neighbours`` order: the simulator's step (G = 1), so the values are its values; then
   goes on with step k+1 once the clock's grant allows it.

Under a fault plan the grants carry each step's dropped and delayed links (``agents.links``):
step k then waits for and sums only the kept in-links, in the same order, and reads w_j(k - d)
(x0(k - d)) on a delayed one -- the simulator's step under the same realization. A run with
delays (``delays=True``) subscribes to every graph's key of each possible neighbour and keeps the
states of the last ``MAX_DELAY`` steps, since w_j(k - d) went out under graph sigma(k - d); the
states it hears there that no step needs are let go uncounted (they are no fault).

Faults it carries out itself (the launcher passes them from the plan): ``crash_at`` -- at such a
step k it files row k (its held state), sends w(k) to nobody (its links are dropped from k on),
waits until the clock's grants show step k complete, and kills itself with SIGKILL; restarted with
``rejoin``, it waits for the clock's ``Rejoin`` and resumes at the step it names from the held
state. ``freeze_at`` -- at step k, after filing row k, it stops itself (SIGSTOP) and a child
process continues it (SIGCONT) after the given seconds. ``link_timeout`` -- a neighbour state
still missing that many seconds after step k could use it is given up: the step goes on
without that link (a_ij(k) = 0), the loss goes to the clock with the next record rows, and the
state, if it comes later, is counted "late".

Where it decides which neighbours to read: ``_accept`` (what a received state may be used for)
and ``_pump`` (which states step k needs). Anything else that arrives is dropped and counted per
reason (``messages.DROP_REASONS``; a state on a link the plan drops at its step is
"link_dropped"); the counts go to the clock in the final ``Report``.
All the work happens inside the subscriber callbacks (under one lock), on the thread that
received the message: no thread hand-off.
"""

from __future__ import annotations

import os
import signal
import subprocess
from typing import NamedTuple

import numpy as np

from poscon.agents.base import AgentBase
from poscon.agents.links import StepLinks, link_counts, links_for, own_faults, own_links
from poscon.shared.errors import ProtocolError, RunError
from poscon.shared.model.digest import experiment_digest
from poscon.shared.model.faults import MAX_DELAY
from poscon.shared.model.gains import FollowerGains
from poscon.shared.model.graphs import neighbours, out_neighbours, possible_neighbours
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import initial_states
from poscon.shared.record.rows import Shapes
from poscon.shared.sim import laws
from poscon.shared.timesource import SYSTEM_TIME, TimeSource
from poscon.shared.transport.base import Bus, Pub
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import MAX_LOST, MAX_WINDOW, VERSION, Grant, RecordBlock

_EMPTY: dict = {}


class _RowViews(NamedTuple):
    """Views of one row of ``FollowerAgent.state`` (step k) and of the other (step k + 1), made once:
    the laws write into them with ``out=``."""

    row: np.ndarray      # (width,) the whole row of step k: what is filed
    head: np.ndarray     # (1, head) [w | x | eta] of step k: what ``follower_emit`` reads
    yu: np.ndarray       # (1, q + m) [y | u] of step k: where it writes
    tail: np.ndarray     # (1, width - n0) [x | eta | y | u] of step k: what ``plant_step`` reads
    w: np.ndarray        # (1, n0) w(k)
    w_vec: np.ndarray    # (n0,) w(k), for the wire
    w_next: np.ndarray   # (1, n0) w(k+1) in the other row
    w_next_vec: np.ndarray  # (n0,) w(k+1), for the wire
    xe_next: np.ndarray  # (1, n (+ n)) [x | eta](k+1) in the other row

    @staticmethod
    def of(state: np.ndarray, at: int, fb: laws.FollowerBatch) -> "_RowViews":
        n0, head, nxt = fb.n0, fb.head, 1 - at
        r, o = state[at:at + 1], state[nxt:nxt + 1]
        return _RowViews(row=state[at], head=r[:, :head], yu=r[:, head:], tail=r[:, n0:], w=r[:, :n0],
                         w_vec=state[at, :n0], w_next=o[:, :n0], w_next_vec=state[nxt, :n0], xe_next=o[:, n0:head])


HEARD_STEPS = 64
"""Steps a follower remembers the states it heard, to tell a duplicate from a forgery."""
REPEAT_STEPS = 16
"""After its rejoin, a follower keeps the states it sends for this many steps and sends them again
while it is stuck (``idle``): a peer's first states over links just made have, rarely, not arrived
(deploy/RUNTIME.md, "Rejoin: the other direction"); a copy that did is counted a duplicate."""


class FollowerAgent(AgentBase):
    """One follower's state machine. Its state: two record rows taking turns (``state``, views of
    them in ``views``); everything G = 1."""

    role = "follower"

    def __init__(self, sc: Scenario, gains: FollowerGains, mu: float, fid: int, bus: Bus, run_id: str,
                 T: int, seed: int | None, deadline: float, *, delays: bool = False,
                 link_timeout: float | None = None, crash_at: tuple[int, ...] = (),
                 freeze_at: tuple[tuple[int, float], ...] = (), rejoin: bool = False,
                 time: TimeSource = SYSTEM_TIME) -> None:
        super().__init__(bus, run_id, T, deadline, time=time)
        f = sc.follower(fid)
        self.agent_id = fid
        self.name = f"follower {fid}"
        self.shapes = Shapes.of(sc)
        self.n_graphs = len(sc.graphs)
        self.of = sc.controller == "output"
        K3 = gains.K3 if self.of else np.zeros((f.n, f.q))
        self.fb = laws.FollowerBatch.stack([(f.A, f.B, f.C, gains.K1, gains.K2, K3)], self.of)
        self.A0 = np.ascontiguousarray(sc.leader.A)
        self.mu = float(mu)
        self.nbrs: tuple[tuple[int, ...], ...] = tuple(neighbours(g, fid) for g in sc.graphs)
        """In-neighbours per graph, in summation order (leader 0 first when a_i0 = 1)."""
        self.need = tuple(tuple((j, p) for j in nb if j != keys.LEADER_ID) for p, nb in enumerate(self.nbrs))
        """Inbox entries step k needs when sigma(k) = p."""
        self.hears_leader = tuple(keys.LEADER_ID in nb for nb in self.nbrs)
        self.own = own_links(sc.graphs, fid)
        """Our in-links as bits of each graph's link masks (the grants' drops and delays)."""
        self.link_counts = link_counts(sc.graphs)
        self.possible = possible_neighbours(sc, fid)
        self.outs = tuple(out_neighbours(g, fid) for g in sc.graphs)
        """Who listens to us in each graph."""
        self.peers = frozenset(self.possible) | frozenset().union(*self.outs)
        _, xs = initial_states(sc, seed)
        self.k = 0
        width = self.shapes.row_width(fid)
        self.state = np.zeros((2, width))
        """The rows of steps k and k + 1 (record layout, ``record.rows``), taking turns: the state is
        kept in the row and stepped in place (``laws``), row ``self.at`` holds step k."""
        self.at = 0
        self.state[0, self.shapes.row_slices(fid).x] = xs[fid]  # x_i(0); eta_i(0) = 0, w_i(0) = 0
        self.views = (_RowViews.of(self.state, 0, self.fb), _RowViews.of(self.state, 1, self.fb))
        self.published = False
        self.keep = MAX_DELAY if delays else 0
        """Steps a received state is kept after its own: MAX_DELAY in a run with delays, else 0."""
        self.links_at: dict[int, StepLinks] = {}
        """step -> its in-links, for the steps where the plan drops or delays one (kept as sigma)."""
        self.links_cache: dict = {}
        """The shared ``StepLinks`` of steps with drops only (``links.links_for``)."""
        self.inbox: dict[int, dict[tuple[int, int], np.ndarray]] = {}
        """step -> {(sender, graph of its key): w (1, n0)}."""
        self.heard: dict[int, dict[int, np.ndarray]] = {}
        """step -> {sender: the first w heard}, for the last HEARD_STEPS steps: a second, different
        state of one sender and step is a forgery (``_second_copy``)."""
        self.lead: dict[int, np.ndarray] = {}
        """step -> x0(step), from the leader's blocks."""
        self.rows = np.empty((MAX_WINDOW, width))
        self.nrec = 0
        self.rec_first = 0
        self.flush_every = 1
        self.flushed_at = -1
        self.sent = -1
        """Last step whose w has been sent."""
        self.digest = experiment_digest(sc, steps=T, seed=seed, run_id=run_id, protocol=VERSION, gains=gains, mu=mu)
        self.link_timeout = link_timeout
        if link_timeout is not None:
            self.poll_period = link_timeout / 4
        self.blocked: tuple[int, float] | None = None
        """(k, since when) while step k waits for a neighbour state (``--link-timeout`` only)."""
        self.lost_at: dict[int, frozenset[int]] = {}
        """step -> the in-neighbours given up on at that step."""
        self.per_step = (self.sigma, self.links_at, self.lost_at)
        self.lost: list[tuple[int, int]] = []
        """(k, j) given up on and not yet sent to the clock."""
        self.crash_at = frozenset(crash_at)
        self.freeze_at = dict(freeze_at)
        self.dying: int | None = None
        """The crash step once its row is filed: the process waits for the clock to have it, then dies."""
        self.rejoining = rejoin
        self.repeat_until = -1
        """After a rejoin: the steps before this one keep their sent states in ``repeats``."""
        self.repeats: dict[int, tuple[Pub, bytes]] = {}
        """step -> (publisher, payload) of a state sent since the rejoin, until its step's successor
        is complete at the clock (then nobody can wait for it)."""
        self.told_wait = -1
        """The step whose waits we last reported to the clock (``idle``)."""

    def _declare(self) -> None:
        rid, fid = self.run_id, self.agent_id
        self.record_pub = self.bus.publisher(keys.record(rid, fid))
        heard = frozenset().union(*self.outs)
        self.obs_pub = {p: self.bus.publisher(keys.observer(rid, fid, p))
                        for p in range(self.n_graphs) if self.outs[p] or (self.keep and heard)}
        for p, nb in enumerate(self.nbrs):
            for j in (self.possible if self.keep else nb):
                if j != keys.LEADER_ID:
                    self.bus.subscribe(keys.observer(rid, j, p), self._make_on_obs(j, p))
        if keys.LEADER_ID in self.possible:
            self.bus.subscribe(keys.leader(rid), self._on_leader)
        if self.rejoining:
            self.bus.subscribe(keys.rejoin(rid, fid), self._on_rejoin)

    def _on_rejoin(self, payload: bytes) -> None:
        """Resume at the clock's step from the held state of our crash (w, x, eta of its row)."""
        m = codec.decode_or_drop(self.drops, codec.decode_rejoin, payload, self.shapes, self.run_id, self.agent_id)
        if m is None:
            return
        with self.lock:
            if not self.rejoining:
                self.drops.add("duplicate")
                return
            head = self.fb.head
            self.state[self.at, :head] = m.row[:head]  # w, x, eta (y and u: its own, once it emits)
            self.k = self.last_step = m.step
            self.sent = m.step - 1
            self.published = False
            self.nrec = 0
            for box in (self.inbox, self.lead):
                for s in [s for s in box if s < m.step - self.keep]:
                    del box[s]
            for s in [s for s in self.heard if s < m.step - HEARD_STEPS]:
                del self.heard[s]
            self._forget_sigma(m.step - MAX_WINDOW)
            self.rejoining = False
            self.repeat_until = m.step + REPEAT_STEPS
            self._pump()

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
            if b.first + len(b.x0) <= self.k - self.keep - MAX_WINDOW:
                self.drops.add("wrong_step")  # older than any block the leader sends a run like ours
                return
            took = False
            for s, row in zip(b.steps, b.x0):
                if s > (self.upto if self.rejoining else self.k) + self.window:
                    self.drops.add("wrong_step")  # beyond any grant: the leader never sends that far
                    return
                if self.k - self.keep <= s < self.T and s not in self.lead:
                    self.lead[s] = row
                    took = True
            if took:
                self._pump()

    def _cut(self, j: int, s: int) -> bool:
        """Whether the plan drops link j -> us at step s (known once sigma(s) is)."""
        sl = self.links_at.get(s)
        return sl is not None and j in sl.cut

    def _read_at(self, j: int, p: int, s: int) -> bool:
        """Whether step s (graph p) waited for w_j(s) itself (not dropped, not delayed)."""
        sl = self.links_at.get(s)
        if sl is None:
            return j in self.nbrs[p]
        return (j, s) in sl.reads if sl.reads is not None else j in sl.nb

    def _accept(self, j: int, p: int, s: int, w: np.ndarray) -> bool:
        """File w_j(s), sent for graph p, while a step may use it; else count why not. A state of
        a passed step on a link the plan dropped there is "link_dropped" (kept under delays: a
        later step may read it), on a link given up on is "late"; one heard only for delays that
        no step needs is let go uncounted. States of steps still to come are filed as they are,
        and sorted out when their step is taken (``_sort_out``). Holds the lock."""
        if self.lost_at and s < self.k and j in self.lost_at.get(s, ()):
            self.drops.add("late")  # we went on without it (--link-timeout)
            return False
        # a rejoiner is not stepping yet (k = 0): it keeps the states of the steps granted, one
        # of which the clock's Rejoin names (a neighbour's may come in before the Rejoin does)
        if s >= self.T or s > (self.upto if self.rejoining else self.k) + self.window:
            self.drops.add("wrong_step")
            return False
        q = self.sigma.get(s)
        if s < self.k and q is None:
            self.drops.add("wrong_step")  # too old to tell
            return False
        if q is not None and q != p:
            self.drops.add("not_neighbour")  # sent for a graph that is not the one of step s
            return False
        box = self.inbox.get(s)
        if box is not None and (j, p) in box:
            self._second_copy(j, s, w)
            return False
        if s < self.k:  # its step has been taken
            old = s < self.k - self.keep  # and no later step reads it (its box is gone)
            if self._cut(j, s):
                self.drops.add("link_dropped")  # the step went on without it, as planned
            elif old and self._read_at(j, p, s):
                self._second_copy(j, s, w)  # the step waited for this state: a second copy
            if old:
                return False
        if box is None:
            box = self.inbox[s] = {}
        box[(j, p)] = w
        heard = self.heard.get(s)
        if heard is None:
            heard = self.heard[s] = {}
        heard[j] = w
        return True

    def _second_copy(self, j: int, s: int, w: np.ndarray) -> None:
        """A second state of follower j for step s: a duplicate if it is the same, else one of
        the two is not j's -- someone else published on j's key (no ``--secure``). We may have
        used either, so the run cannot be trusted: the follower fails, naming both. Lock held."""
        first = self.heard.get(s, _EMPTY).get(j)
        if first is None or np.array_equal(first, w):
            self.drops.add("duplicate")
            return
        self.drops.add("forged")
        self._fail(RunError(f"{self.name}: two different states of follower {j} for step {s} arrived on its key: "
                            "one was published by someone else (without --secure anyone on the network can); "
                            "the run's values cannot be trusted", agent=self.name, step=s))

    def _take_faults(self, g: Grant) -> None:
        """File the grant's drops and delays of our in-links, as ``StepLinks`` per step. A repeated
        step keeps what the first grant said (as sigma), but for links the clock drops later
        because their follower was lost (``--on-agent-loss continue``): a step not yet taken adds
        them; one taken with such a link is counted "revoked" (the record differs there)."""
        if self.agent_id in g.gone and not self.rejoining:
            e = RunError(f"{self.name}: the clock declared this follower lost (--on-agent-loss continue) and went "
                         "on without it; start it again with --rejoin to rejoin the run", agent=self.name,
                         step=self.last_step)
            self._fail(e)
            raise e
        if not g.drops and not g.delays:
            return
        faults = own_faults(g, self.own, self.sigma_floor)
        if not self.keep and any(late for _, late in faults.values()):
            e = RunError(f"{self.name}: the clock's fault plan delays links, and this follower was started "
                         "without --delays (it keeps no earlier states)", agent=self.name,
                         step=min(k for k, (_, late) in faults.items() if late))
            self._fail(e)
            raise e  # the grant is not used: no step may run without its delays
        for k, (cut, late) in faults.items():
            old = self.links_at.get(k)
            if old is not None and old.cut.issuperset(cut):
                continue  # the usual repeat
            if k < self.k:  # taken: a link dropped after we used it
                for _ in set(cut) - (old.cut if old is not None else set()) - self.lost_at.get(k, frozenset()):
                    self.drops.add("revoked")
                continue
            p = g.sigma[k - g.first]
            if old is not None:
                cut = sorted(old.cut.union(cut))
            self.links_at[k] = links_for(self.links_cache, self.nbrs[p], p, k, cut, late)

    def _on_grant_locked(self) -> None:
        self.flush_every = max(1, self.window // 4)
        if self.dying is not None:
            if self.grant_first > self.dying:  # the clock holds our row of the crash step
                os.kill(os.getpid(), signal.SIGKILL)
            return
        if not self.rejoining:
            self._pump()

    def _pump(self) -> None:
        """Publish and advance as far as grants and received states allow; flush the record rows
        when enough have gathered or when waiting for a grant. Caller holds the lock."""
        if self.dying is not None or self.rejoining:
            return  # dying: nothing more; rejoining: not stepping before the Rejoin says where
        while True:
            k = self.k
            if not self.published:
                if k > self.upto:
                    break
                self._emit(k)
                if k in self.crash_at or k in self.freeze_at:
                    self._carry_out(k)
                    if self.dying is not None:
                        return
            if k >= self.T:
                break
            p = self.sigma[k]
            sl = self.links_at.get(k) if self.links_at else None
            if sl is None:
                nb, need, hears = self.nbrs[p], self.need[p], self.hears_leader[p]
            elif sl.reads is None:  # links dropped at step k: the kept ones
                nb, need, hears = sl.nb, sl.need, sl.hears_leader
            else:  # links delayed at step k: states of earlier steps
                vals = self._gather(sl)
                if vals is None:
                    break
                self._advance(k, p, sl.nb, vals, sl)
                continue
            box = self.inbox.get(k, _EMPTY)
            lead = self.lead.get(k)
            if lead is None and hears:
                break
            for key in need:
                if key not in box:
                    break
            else:
                vals = [lead[None] if j == keys.LEADER_ID else box[(j, p)] for j in nb] if hears else \
                    [box[key] for key in need]  # need is nb without the leader, in its order
                self._advance(k, p, nb, vals, sl)
                continue
            break  # a neighbour's w(k) is still missing
        if self.link_timeout is not None and self.k < self.T and self.published and (
                self.blocked is None or self.blocked[0] != self.k):
            self.blocked = (self.k, self.time.monotonic())
        if self.nrec and (self.nrec >= self.flush_every or self.k > self.upto or self.k >= self.T or self.lost):
            self._flush()

    def _carry_out(self, k: int) -> None:
        """The plan's crash or freeze at step k, row k filed: flush it, then freeze, or wait to die."""
        if self.nrec:
            self._flush()
        if k in self.freeze_at:
            seconds = self.freeze_at.pop(k)
            # a child continues us: a stopped process cannot; it stays in our process group, so
            # the launcher's clean-up reaches it
            subprocess.Popen(["/bin/sh", "-c", f"sleep {seconds!r}; kill -CONT {os.getpid()}"],
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            os.kill(os.getpid(), signal.SIGSTOP)
        if k in self.crash_at:
            self.dying = k
            if self.grant_first > k:
                os.kill(os.getpid(), signal.SIGKILL)

    def _give_up(self, now: float) -> None:
        """``--link-timeout``: go on without the states step k still waits for. Lock held."""
        k, since = self.blocked
        if k != self.k or not self.published or now - since < self.link_timeout or self.dying is not None:
            return
        missing = self._missing(k)
        if not missing:
            return
        p = self.sigma[k]
        sl = self.links_at.get(k)
        cut = sorted(set(missing) | (set() if sl is None else sl.cut))
        self.links_at[k] = links_for(self.links_cache, self.nbrs[p], p, k, cut, {})
        self.lost_at[k] = frozenset(missing)
        self.lost += [(k, j) for j in missing]
        self.blocked = None
        self._pump()

    def _missing(self, k: int) -> list[int]:
        """The in-neighbours whose state step k still waits for (0: the leader's x0). Lock held."""
        p = self.sigma.get(k)
        if p is None:
            return []
        sl = self.links_at.get(k)
        if sl is not None and sl.reads is not None:  # delayed links read states of earlier steps
            return [j for j, s in sl.reads if (self.lead.get(s) is None if j == keys.LEADER_ID
                                               else (j, self.sigma.get(s)) not in self.inbox.get(s, _EMPTY))]
        nb = self.nbrs[p] if sl is None else sl.nb
        box, lead = self.inbox.get(k, _EMPTY), self.lead.get(k)
        return [j for j in nb if (lead is None if j == keys.LEADER_ID else (j, p) not in box)]

    def _send_w(self, k: int, w: np.ndarray) -> None:
        """w(k), (n0,), to the listeners of graph sigma(k): the only thing on the critical path."""
        if k < self.T and self.sent < k:
            if k in self.crash_at:  # our links are dropped from our crash on: nobody waits for it
                self.sent = k
                return
            pub = self.obs_pub.get(self.sigma[k])
            if pub is not None:
                payload = codec.encode_observer_state(self.run_id, self.agent_id, k, w)
                pub.put(payload)
                if k < self.repeat_until:
                    self.repeats[k] = (pub, payload)
            self.sent = k

    def _emit(self, k: int) -> None:
        """w(k) out first; then y(k), u(k) into the row of step k (``laws.follower_emit``), which is
        then complete and filed."""
        v = self.views[self.at]
        self._send_w(k, v.w_vec)
        laws.follower_emit(self.fb, v.head, out=v.yu)
        if self.nrec == 0:
            self.rec_first = k
        n = self.nrec
        self.rows[n] = v.row
        self.nrec = n + 1
        if self.nrec == MAX_WINDOW:
            self._flush()
        self.published = True
        self.last_step = k

    def _gather(self, sl: StepLinks) -> list[np.ndarray] | None:
        """The (1, n0) rows a step with delays reads on its kept links (of step k, or k - d), or
        None while one is missing."""
        vals = []
        for j, s in sl.reads:
            if j == keys.LEADER_ID:
                v = self.lead.get(s)
                if v is None:
                    return None
                vals.append(v[None])
            else:
                v = self.inbox.get(s, _EMPTY).get((j, self.sigma[s]))
                if v is None:
                    return None
                vals.append(v)
        return vals

    def _sort_out(self, k: int, p: int, sl: StepLinks | None) -> None:
        """Count what step k's box holds that it does not use: states that arrived before sigma(k)
        (and its faults) were known."""
        box = self.inbox.get(k)
        if not box or (sl is None and len(box) == len(self.need[p])):
            return  # just the states the step read
        wrong = []
        for key in box:
            if key[1] != p:
                self.drops.add("not_neighbour")
                wrong.append(key)
            elif sl is not None and key[0] in sl.cut:
                self.drops.add("link_dropped")
        for key in wrong:
            del box[key]  # never read: a delayed read asks for (j, sigma(k))

    def _advance(self, k: int, p: int, nb: tuple[int, ...], vals: list[np.ndarray], sl: StepLinks | None) -> None:
        """State k -> k+1, the step the simulator takes (the laws of ``laws.follower_step``, G = 1),
        from the rows ``vals`` of the neighbours ``nb``, into the other row of ``state``. w(k+1) is
        sent as soon as it exists, before the plant update. ``sl``: the step's links when a grant
        changed them."""
        self._sort_out(k, p, sl)
        self.inbox.pop(k - self.keep, None)
        self.heard.pop(k - HEARD_STEPS, None)
        self.lead.pop(k - self.keep, None)
        self._forget_sigma(k + 1 - MAX_WINDOW)
        v = self.views[self.at]
        if nb:
            # one (1, n0) row per neighbour, in summation order: the simulator's sum, bit for bit
            wv = laws.consensus_term(v.w, vals)
        else:
            wv = np.zeros_like(v.w)
        laws.distributed_observer_step(self.A0, self.mu, v.w, wv, out=v.w_next)
        if k + 1 <= self.upto:
            self._send_w(k + 1, v.w_next_vec)
        laws.plant_step(self.fb, v.tail, out=v.xe_next)
        self.at ^= 1
        self.k = k + 1
        self.published = False

    def _flush(self, wait: tuple[int, tuple[int, ...]] | None = None) -> None:
        lost, self.lost = tuple(self.lost[:MAX_LOST]), self.lost[MAX_LOST:]
        blk = RecordBlock(run_id=self.run_id, sender=self.agent_id, first=self.rec_first,
                          rows=self.rows[: self.nrec], lost=lost, wait=wait)
        self.record_pub.put(codec.encode(blk))
        self.rec_first += self.nrec
        self.nrec = 0

    def idle(self) -> None:
        """Called by the main loop between waits: when stuck at a step since the last call, send
        the rows held and whom the step waits for (the clock's diagnosis of a stalled step names
        the links that do not deliver)."""
        with self.lock:
            if self.rejoining:  # waiting for the Rejoin: the states of the last MAX_WINDOW steps
                for box in (self.inbox, self.lead, self.heard):
                    for s in [s for s in box if s < self.upto - MAX_WINDOW]:
                        del box[s]
            if self.blocked is not None:
                self._give_up(self.time.monotonic())
            stuck = self.flushed_at == self.k
            if stuck and self.published and self.k < self.T and self.dying is None and not self.rejoining \
                    and self.told_wait != self.k:
                self.told_wait = self.k
                self._flush(wait=(self.k, tuple(self._missing(self.k))))
            elif self.nrec and stuck:
                self._flush()
            if stuck and self.repeats:
                self._repeat()
            self.flushed_at = self.k

    def _repeat(self) -> None:
        """Send again the states kept since the rejoin that someone may still wait for: of the steps
        from the last complete one on (a step after it complete means every follower has used
        our state of the step before). Lock held."""
        done = self.grant_first - 1
        for s in [s for s in self.repeats if s < done]:
            del self.repeats[s]
        for pub, payload in self.repeats.values():
            pub.put(payload)
