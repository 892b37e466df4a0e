"""Follower process of a distributed run: ``poscon follower SCENARIO --id I [--design FILE] [flags]``.

The process holds only its own model (A_i, B_i, C_i), its gains, the leader's A0, mu, and which
agents can be its neighbours in which graph. Each step k it

1. sends w_i(k) in one ``ObserverState`` on the key of graph sigma(k) (``keys.observer``), which
   only the neighbours of that graph subscribe to;
2. forms y_i(k), u_i(k) (``laws.follower_emit``: no neighbour data needed) and files the record
   row of step k (w, x, eta, y, u), sent to the clock in ``RecordBlock``s;
3. waits for w_j(k) of the neighbours of the *current* graph G_sigma(k) (and x0(k) when
   a_i0 = 1), sums them in ``graphs.neighbours`` order and advances with the same ``laws`` calls
   as the simulator (G = 1), then goes on with step k+1 once the clock's grant allows it.

Anything else that arrives is dropped and counted per reason (``messages.DROP_REASONS``); the
counts go to the clock in a ``Report`` at the end, and from there into ``summary.json``.

All the work happens inside the subscriber callbacks (under one lock), on the zenoh thread that
received the message: no thread hand-off. The main thread only waits for the end, for the clock's
disappearance (liveliness DELETE), or for a signal. This module also holds ``AgentBase``, the
start-up and shutdown protocol the leader shares:

    declare subscribers -> declare token alive/agent/I -> see the tokens of the clock and of every
    agent we exchange with -> put Ready -> (clock: everyone ready) Grant ... End -> put Report -> exit

A token seen implies the subscribers declared before it are known on that link, so nothing
published after Ready is lost to a late subscriber.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from poscon.shared.sim import laws
from poscon.shared.cli.options import RuntimeOptions, add_runtime_args, runtime_options
from poscon.shared.cli.exits import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from poscon.shared.errors import ProtocolError, RunError, ScenarioError
from poscon.shared.model.gains import Design, FollowerGains, read_design
from poscon.shared.model.graphs import neighbours, out_neighbours, possible_neighbours
from poscon.shared.wire import codec, keys
from poscon.shared.record.rows import Shapes
from poscon.shared.wire.messages import DROP_REASONS, MAX_WINDOW, End, Ready, RecordBlock, Report
from poscon.shared.model.scenario import Scenario, initial_states, load_scenario
from poscon.shared.transport.base import Bus
from poscon.shared.transport.process import SignalStop, prepare_runtime_process, quiet_gc
from poscon.shared.transport.zenoh_bus import open_bus

_EMPTY: dict = {}

STARTUP_TIMEOUT = 120.0
"""Seconds an agent waits for the first grant before giving up (the launcher's bound is lower)."""


class AgentBase:
    """Start-up, grant bookkeeping, end and report: what leader and follower share.

    Subclasses implement ``_declare()`` (subscribers and publisher), ``_on_grant_locked()`` and
    set ``self.last_step``. Every callback runs under ``self.lock``.
    """

    agent_id: int
    needs_sigma = True
    """Whether this agent keeps sigma(k) from the grants (the leader's laws do not use it)."""
    peers: frozenset[int]
    """Agents whose tokens must be seen before Ready (those we publish to or receive from)."""

    def __init__(self, bus: Bus, run_id: str, T: int, deadline: float) -> None:
        self.bus, self.run_id, self.T, self.deadline = bus, run_id, T, deadline
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.present: set[int] = set()
        self.clock_present = False
        self.clock_seen = False
        self.ready_sent = False
        self.upto = -1
        self.window = MAX_WINDOW
        self.sigma: dict[int, int] = {}
        """step -> graph, for the open steps and the last MAX_WINDOW ones (``_forget_sigma``)."""
        self.sigma_floor = 0
        self.started_at: float | None = None
        self.last_heard = time.monotonic()
        self.end: End | None = None
        self.failure: BaseException | None = None
        self.last_step = -1
        self.bus.on_error = self._fail

    # -- plumbing ------------------------------------------------------------------------------

    def _fail(self, e: BaseException) -> None:
        if self.failure is None:
            self.failure = e
        self.wake.set()

    def start(self) -> None:
        rid = self.run_id
        self._declare()
        self.bus.subscribe(keys.grant(rid), self._on_grant)
        self.bus.subscribe(keys.end(rid), self._on_end)
        self.ready_pub = self.bus.publisher(keys.ready(rid, self.agent_id))
        self.report_pub = self.bus.publisher(keys.report(rid, self.agent_id))
        self.bus.token(keys.alive_agent(rid, self.agent_id))
        self.bus.watch(keys.alive_sub(rid), self._on_alive)

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            who = keys.parse_alive(self.run_id, key)
        except ProtocolError:
            return
        with self.lock:
            if who is None:
                self.clock_present = alive
                self.clock_seen |= alive
                if not alive:
                    self.wake.set()  # the clock is gone: the main loop ends the process
            elif alive:
                self.present.add(who)
            else:
                self.present.discard(who)
            if not self.ready_sent and self.clock_present and self.peers <= self.present:
                self.ready_sent = True
                self.ready_pub.put(codec.encode(Ready(run_id=self.run_id, sender=self.agent_id, pid=os.getpid())))

    def _on_grant(self, payload: bytes) -> None:
        try:
            g = codec.decode_grant(payload, self.run_id, self.n_graphs)
        except ProtocolError as e:
            self.dropped[e.reason] = self.dropped.get(e.reason, 0) + 1
            return
        with self.lock:
            self.last_heard = time.monotonic()
            if self.started_at is None:
                self.started_at = self.last_heard
            self.window = g.window
            if self.needs_sigma:
                floor = self.sigma_floor
                for j, p in enumerate(g.sigma):
                    if g.first + j >= floor:
                        self.sigma.setdefault(g.first + j, p)
            if g.upto > self.upto:
                self.upto = min(g.upto, self.T)
            self._on_grant_locked()

    def _forget_sigma(self, before: int) -> None:
        """Forget sigma(s) for s < before, also when a later grant repeats it: memory stays O(W)
        whatever T (a dict entry per step grew a follower by ~50 bytes per step)."""
        for s in range(self.sigma_floor, before):
            self.sigma.pop(s, None)
        self.sigma_floor = max(self.sigma_floor, before)

    def _on_end(self, payload: bytes) -> None:
        try:
            e = codec.decode_end(payload, self.run_id)
        except ProtocolError as err:
            self.dropped[err.reason] = self.dropped.get(err.reason, 0) + 1
            return
        with self.lock:
            self.end = e
        self.wake.set()

    # -- main thread ---------------------------------------------------------------------------

    def wait(self, stop: threading.Event) -> int:
        """Block until End, the clock's disappearance, a failure, a signal or a timeout."""
        while True:
            self.wake.wait(timeout=min(0.25, self.deadline / 4))
            self.wake.clear()
            self.idle()
            if stop.is_set():
                self._send_report()
                return EXIT_INTERRUPTED
            if self.failure is not None:
                raise RunError(f"{self.name}: internal error in a callback: {self.failure!r}",
                               agent=self.name, step=self.last_step)
            if self.end is not None:
                self._send_report()
                if self.end.ok:
                    return EXIT_OK
                print(f"poscon {self.role}: run aborted by the clock: {self.end.message}", file=sys.stderr)
                return EXIT_FAILED
            now = time.monotonic()
            if self.clock_seen and not self.clock_present:
                raise RunError(f"{self.name}: the clock left the run (liveliness token deleted) "
                               f"at step {self.last_step}", agent="clock", step=self.last_step)
            if self.started_at is None and now - self.last_heard > STARTUP_TIMEOUT:
                raise RunError(f"{self.name}: no grant from the clock within {STARTUP_TIMEOUT:g} s",
                               agent="clock", step=-1)
            if self.started_at is not None and now - self.last_heard > 2 * self.deadline + 1.0:
                raise RunError(f"{self.name}: no word from the clock for {now - self.last_heard:.1f} s "
                               f"(deadline {self.deadline:g} s) at step {self.last_step}",
                               agent="clock", step=self.last_step)

    def idle(self) -> None:
        """Hook for the main loop between waits."""

    def _send_report(self) -> None:
        try:
            with self.lock:
                r = Report(run_id=self.run_id, sender=self.agent_id, last_step=self.last_step,
                           dropped={k: v for k, v in self.dropped.items() if v})
            self.report_pub.put(codec.encode(r))
        except Exception:  # noqa: BLE001 -- a report is best effort; exit regardless
            pass


class FollowerAgent(AgentBase):
    """One follower's state machine. Shapes: x, eta (1, n); w (1, n0); everything G = 1."""

    role = "follower"

    def __init__(self, sc: Scenario, gains: FollowerGains, mu: float, fid: int, bus: Bus, run_id: str,
                 T: int, seed: int | None, deadline: float) -> None:
        super().__init__(bus, run_id, T, deadline)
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

    def _drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def _make_on_obs(self, j: int, p: int):
        shapes, rid, lock, decode = self.shapes, self.run_id, self.lock, codec.decode_observer_w

        def on_obs(payload: bytes) -> None:
            try:
                s, w = decode(payload, shapes, rid, j)
            except ProtocolError as e:
                with lock:
                    self._drop(e.reason)
                return
            with lock:
                if self._accept(j, p, s, w):
                    self._pump()

        return on_obs

    def _on_leader(self, payload: bytes) -> None:
        try:
            b = codec.decode_leader_block(payload, self.shapes, self.run_id)
        except ProtocolError as e:
            with self.lock:
                self._drop(e.reason)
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
            self._drop("wrong_step" if q is None else "not_neighbour" if q != p else "duplicate")
            return False
        if s >= self.T or s > self.k + self.window:
            self._drop("wrong_step")
            return False
        q = self.sigma.get(s)
        if q is not None and q != p:
            self._drop("not_neighbour")  # sent for a graph that is not the one of step s
            return False
        box = self.inbox.get(s)
        if box is None:
            box = self.inbox[s] = {}
        elif (j, p) in box:
            self._drop("duplicate")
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
                self._drop("not_neighbour")  # arrived before sigma(k) was known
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


# -- command line --------------------------------------------------------------------------------


def agent_parser(prog: str, with_id: bool) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0] if with_id else None)
    p.add_argument("scenario", help="scenario file or built-in name (paper, ...)")
    if with_id:
        p.add_argument("--id", type=int, required=True, help="this follower's id")
        p.add_argument("--design", type=Path, default=None,
                       help="design.json to read the gains from (default: compute them here)")
    p.add_argument("--steps", type=int, default=None, help="T (default: the scenario's)")
    p.add_argument("--seed", type=int, default=None, help="seed of the initial states (default: the scenario's)")
    add_runtime_args(p)
    return p


def _gains(sc: Scenario, design_path: Path | None, fid: int) -> tuple[FollowerGains, float]:
    if design_path is not None:
        d: Design = read_design(design_path, sc)
    else:  # lazy: only a follower started without a design pays for the solvers
        from poscon.shared.theory.design import resolve_design
        d = resolve_design(sc)
    return d.for_follower(fid), d.mu


def run_agent(agent_factory, opts: RuntimeOptions) -> int:
    """Open the bus, run the agent to its end, close everything (also on SIGINT/SIGTERM)."""
    stop = threading.Event()
    prepare_runtime_process(opts)  # before zenoh starts its threads: they inherit the policy
    with SignalStop(stop) as sig:
        with open_bus(opts) as bus:
            agent = agent_factory(bus)
            sig.also_wake(agent.wake)
            agent.start()
            quiet_gc()
            return agent.wait(stop)


def main(argv: Sequence[str] | None = None) -> int:
    args = agent_parser("poscon follower", True).parse_args(argv)
    opts = runtime_options(args)
    sc = load_scenario(args.scenario)
    if args.id not in sc.ids:
        raise ScenarioError(sc.source, f"no follower with id {args.id} (ids: {list(sc.ids)})")
    T = sc.steps if args.steps is None else args.steps
    if T < 1:
        raise ScenarioError("--steps", f"must be >= 1, found {T}")
    gains, mu = _gains(sc, args.design, args.id)
    return run_agent(lambda bus: FollowerAgent(sc, gains, mu, args.id, bus, opts.run_id, T, args.seed,
                                                opts.deadline), opts)


if __name__ == "__main__":
    sys.exit(main())
