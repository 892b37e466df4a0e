"""What the leader and every follower share: start-up (the roll call), grants, end and report.

    declare subscribers -> declare token alive/agent/I -> see the tokens of the clock and of every
    agent we exchange with -> put Ready -> (clock: everyone ready) Grant ... End -> put Report -> exit

    and, whenever the token of a follower we exchange with appears after our Ready (it was
    restarted): put Seen naming it

A token seen implies the subscribers declared before it are known on that link, so nothing
published after Ready is lost to a late subscriber. Every callback runs under ``self.lock``, on
the transport's thread that received the message; the main thread only waits (``wait``) for the
end, for the clock's disappearance, or for a signal, reading time through a ``TimeSource``.
"""

from __future__ import annotations

import os
import sys
import threading

from poscon.shared.cli.exits import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from poscon.shared.errors import ProtocolError, RunError
from poscon.shared.timesource import SYSTEM_TIME, TimeSource
from poscon.shared.transport.base import Bus
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import (AGENT_STARTUP_TIMEOUT, MAX_WINDOW, Drops, End, Grant, Ready, Report, Seen,
                                         clock_silence_limit)

WAIT_PERIOD = 0.25
"""Longest wait of an agent's main loop (or a quarter of the deadline, if shorter): how late it
may notice that the clock went silent, and how long a follower holds unsent rows when stuck."""


class AgentBase:
    """Start-up, grant bookkeeping, end and report: what leader and follower share.

    Subclasses set ``agent_id``, ``name``, ``role``, ``n_graphs`` and ``peers``, implement
    ``_declare()`` (subscribers and publishers) and ``_on_grant_locked()``, and keep
    ``last_step`` up to date.
    """

    agent_id: int
    name: str
    role: str
    n_graphs: int
    needs_sigma = True
    """Whether this agent keeps sigma(k) from the grants (the leader's laws do not use it)."""
    link_counts: tuple[int, ...]
    """The number of links of each graph: the width of the grants' link masks."""
    peers: frozenset[int]
    """Agents whose tokens must be seen before Ready (those we publish to or receive from)."""
    digest: tuple[tuple[str, str], ...] = ()
    """The experiment digest our Ready carries (``model.digest``), set by the subclass."""
    rejoining = False
    """A follower restarted after its crash: its Ready says so, and it waits for the clock's Rejoin."""
    connect_to: tuple[str, ...] = ()
    """The endpoints the process connects to (set by its program), for a start-up error."""

    def __init__(self, bus: Bus, run_id: str, T: int, deadline: float, *, time: TimeSource = SYSTEM_TIME) -> None:
        self.bus, self.run_id, self.T, self.deadline, self.time = bus, run_id, T, deadline, time
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.drops = Drops()
        self.present: set[int] = set()
        self.clock_present = False
        self.clock_seen = False
        self.clock_gone_at = 0.0
        """When the clock's token was last deleted."""
        self.ready_sent = False
        self.upto = -1
        self.grant_first = 0
        """``first`` of the latest grant: every step before it is complete at the clock."""
        self.window = MAX_WINDOW
        self.sigma: dict[int, int] = {}
        """step -> graph, for the open steps and the last MAX_WINDOW ones (``_forget_sigma``)."""
        self.sigma_floor = 0
        self.per_step: tuple[dict, ...] = (self.sigma,)
        """The step-keyed dicts ``_forget_sigma`` trims with sigma (a subclass adds its own)."""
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
        self.seen_pub = self.bus.publisher(keys.seen(rid, self.agent_id))
        self.report_pub = self.bus.publisher(keys.report(rid, self.agent_id))
        self.bus.token(keys.alive_agent(rid, self.agent_id))
        self.bus.watch(keys.alive_sub(rid), self._on_alive)

    def _declare(self) -> None:
        raise NotImplementedError

    def _on_grant_locked(self) -> None:
        raise NotImplementedError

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
                    self.clock_gone_at = self.time.monotonic()
                    self.wake.set()  # the clock may be gone: the main loop decides
            elif alive:
                self.present.add(who)
                if self.ready_sent and who != keys.LEADER_ID and who in self.peers:
                    # a follower's token after our Ready: a restarted one. Seeing it, we know its
                    # subscribers; the clock resumes it only once all it hears from say so
                    self.seen_pub.put(codec.encode(Seen(run_id=self.run_id, sender=self.agent_id, agent=who)))
            else:
                self.present.discard(who)
            if not self.ready_sent and self.clock_present and self.peers <= self.present:
                self.ready_sent = True
                self.ready_pub.put(codec.encode(Ready(run_id=self.run_id, sender=self.agent_id, pid=os.getpid(),
                                                      digest=self.digest, rejoin=self.rejoining)))

    def _on_grant(self, payload: bytes) -> None:
        g = codec.decode_or_drop(self.drops, codec.decode_grant, payload, self.run_id, self.n_graphs, self.link_counts)
        if g is None:
            return
        with self.lock:
            if g.first < self.grant_first:
                self.drops.add("wrong_step")  # an earlier grant again: a replay (the clock's only move on)
                return
            self._take_faults(g)
            self.last_heard = self.time.monotonic()
            if self.started_at is None:
                self.started_at = self.last_heard
            self.window = g.window
            self.grant_first = max(self.grant_first, g.first)
            if self.needs_sigma:
                floor = self.sigma_floor
                for j, p in enumerate(g.sigma):
                    if g.first + j >= floor:
                        self.sigma.setdefault(g.first + j, p)
            if g.upto > self.upto:
                self.upto = min(g.upto, self.T)
            self._on_grant_locked()

    def _take_faults(self, g: Grant) -> None:
        """Hook: file the planned faults of the grant's steps that concern this agent, before
        anything else of the grant is used."""

    def _forget_sigma(self, before: int) -> None:
        """Forget sigma(s) for s < before (and what ``per_step`` holds of those steps), also when a
        later grant repeats it: memory stays O(W) whatever T (a dict entry per step would grow with
        the run). Called every step by a follower: one step at a time, a few dict pops."""
        per_step = self.per_step
        for s in range(self.sigma_floor, before):
            for d in per_step:
                d.pop(s, None)
        self.sigma_floor = max(self.sigma_floor, before)

    def _on_end(self, payload: bytes) -> None:
        e = codec.decode_or_drop(self.drops, codec.decode_end, payload, self.run_id)
        if e is None:
            return
        with self.lock:
            self.end = e
        self.wake.set()

    # -- main thread ---------------------------------------------------------------------------

    def wait(self, stop: threading.Event) -> int:
        """Block until End, the clock's disappearance, a failure, a signal or a timeout."""
        period = min(WAIT_PERIOD, self.deadline / 4, self.poll_period)
        silence = clock_silence_limit(self.deadline)
        while True:
            self.time.wait(self.wake, period)
            self.wake.clear()
            self.idle()
            if stop.is_set():
                self._send_report()
                return EXIT_INTERRUPTED
            if isinstance(self.failure, RunError):
                raise self.failure  # a failure the agent diagnosed itself: its own message
            if self.failure is not None:
                raise RunError(f"{self.name}: internal error in a callback: {self.failure!r}",
                               agent=self.name, step=self.last_step)
            if self.end is not None:
                self._send_report()
                if self.end.ok and self.rejoining:
                    print(f"poscon {self.role}: the run ended before {self.name} could rejoin it (--rejoin): "
                          "its states from the crash on are the clock's held ones", file=sys.stderr)
                    return EXIT_FAILED
                if self.end.ok:
                    return EXIT_OK
                print(f"poscon {self.role}: run aborted by the clock: {self.end.message}", file=sys.stderr)
                return EXIT_FAILED
            now = self.time.monotonic()
            # A token's DELETE means dead *or unreachable*, and a peer can lose the clock's token
            # through a cut elsewhere while the clock still reaches it: gone once, in addition,
            # nothing has come from it for a deadline (its heartbeat comes every half deadline)
            if self.clock_seen and not self.clock_present and now - self.clock_gone_at >= self.deadline \
                    and now - self.last_heard >= self.deadline:
                raise RunError(f"{self.name}: the clock left the run (liveliness token deleted, and no word "
                               f"from it for {self.deadline:g} s) at step {self.last_step}", agent="clock",
                               step=self.last_step)
            if not self.clock_seen and now - self.last_heard > AGENT_STARTUP_TIMEOUT:
                missing = sorted(self.peers - self.present)
                where = f"connecting to {', '.join(self.connect_to)}" if self.connect_to else "no --connect given"
                raise RunError(f"{self.name}: never reached the clock within {AGENT_STARTUP_TIMEOUT:g} s (its "
                               f"liveliness token never seen; {where}: check that the clock listens there)"
                               + (f"; agents not seen either: {', '.join(map(str, missing))}" if missing else ""),
                               agent="clock", step=-1)
            if self.started_at is None and now - self.last_heard > AGENT_STARTUP_TIMEOUT:
                raise RunError(f"{self.name}: no grant from the clock within {AGENT_STARTUP_TIMEOUT:g} s",
                               agent="clock", step=-1)
            if self.started_at is not None and now - self.last_heard > silence:
                raise RunError(f"{self.name}: no word from the clock for {now - self.last_heard:.1f} s "
                               f"(deadline {self.deadline:g} s) at step {self.last_step}",
                               agent="clock", step=self.last_step)

    poll_period = WAIT_PERIOD
    """Longest wait of the main loop a subclass needs (a follower under --link-timeout: a quarter of it)."""

    def idle(self) -> None:
        """Hook for the main loop between waits."""

    def _send_report(self) -> None:
        try:
            with self.lock:
                r = Report(run_id=self.run_id, sender=self.agent_id, last_step=self.last_step,
                           dropped=self.drops.nonzero())
            self.report_pub.put(codec.encode(r))
        except Exception:  # noqa: BLE001 -- a report is best effort; exit regardless
            pass
