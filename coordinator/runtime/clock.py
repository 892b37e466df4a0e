"""The clock of a distributed run: time and membership (the program is ``clock_process``).

The clock decides when each step may be computed and who belongs to the run; the math is in
``shared.sim.laws``, run by the agents; the record is kept by ``recorder.Recorder``, which the
clock feeds. What it guarantees:

- **Roll call.** No step is granted before every agent (leader and each follower) holds its
  liveliness token *and* has sent Ready, i.e. has declared its subscribers and sees the token of
  every agent it exchanges with. Nothing is sent to a subscriber that is not yet known.
- **Grants.** The clock grants "publish your state of every step <= upto" with
  ``upto <= last complete step + W``, and a grant carries sigma(k) of every step it opens, so
  topology is decided per step by the clock. Step k is *complete* when the clock holds the state
  of every agent for k. Each follower computes step k+1 from exactly the neighbour states of step
  k (it waits for them), so the values are those of strict lock-step for any W; W only bounds how
  far the fastest agent may run ahead of the slowest (<= W steps) and hides latency. ``W = 1`` is
  strict lock-step: nobody publishes step k+1 before everyone has published step k. A rate
  (``--rate HZ``) implies W = 1 and grants step k no earlier than k / HZ seconds after step 0.
- **Deadline.** If the lowest incomplete step is not complete ``deadline`` seconds after the
  previous one completed (or an agent's token disappears), the run is aborted: the clock sends
  End naming the agent and the step, every agent exits, and the record up to the last complete
  step is written (``summary.json`` says ``"status": "aborted"`` and why).
- **Faults.** Under a fault plan the clock holds its realization (drawn once for the run's
  sigma and seed, ``runtime.faults``) and each grant carries the drops and delays of the steps it
  opens, as sigma; the followers apply them (``agents.links``), so the run is the simulator's
  under the same plan. A grant's link masks take at most ``MAX_GRANT_FAULT_BYTES`` (fewer steps
  if need be).
- **Crashes.** Under a plan with crashes, follower i absent for [a, b) files its row of step a
  (its held state) and is killed; the clock waits for nobody else's leave: i is excused at the
  steps a < k < b, whose record rows are the held one (u = NaN, as the simulator records it), and
  no step >= b is granted before i, restarted with ``--rejoin``, has sent its rejoin Ready, has
  been seen by every agent it hears from (each says so, ``Seen``, when i's new token appears: only
  then is a state it publishes sure to reach i), and has been told (``Rejoin``) to resume at b
  from that held state.
- **Link losses.** A follower under ``--link-timeout`` reports in its record blocks the links it
  gave up on; they go into the record's effective graphs (``Recorder.add_faults``).
- **Integrity.** Every Ready carries the digest of the agent's experiment (``model.digest``); one
  that differs from the clock's own aborts the roll call, naming the agent and the items.
- **Heartbeat.** With nothing new to grant, the clock repeats its grant every
  ``messages.heartbeat_period(deadline)``, so waiting agents know it is alive.

Every time it reads comes from a ``TimeSource``; ``poll(now)`` is one iteration of the main loop,
so a test can drive the clock through any timing in virtual time.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import partial
from typing import Callable

import numpy as np

from poscon.coordinator.runtime.absences import Absences
from poscon.coordinator.runtime.faults import PlannedFaults
from poscon.coordinator.runtime.recorder import Outcome, Recorder
from poscon.shared.cli.args import AGENT_LOSS
from poscon.shared.errors import ProtocolError, RunError, ScenarioError
from poscon.shared.model.digest import differences, experiment_digest
from poscon.shared.model.fault_realization import FaultRealization
from poscon.shared.model.gains import Design
from poscon.shared.model.graphs import possible_neighbours
from poscon.shared.model.scenario import Scenario, agent_name
from poscon.shared.model.seeded import switching_signal
from poscon.shared.timesource import SYSTEM_TIME, TimeSource
from poscon.shared.transport.base import Bus
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import (DEFAULT_WINDOW, MAX_WINDOW, STARTUP_TIMEOUT, VERSION, Drops, End, Grant,
                                         Ready, Rejoin, heartbeat_period)

LOOP_PERIOD = 0.25
"""Longest wait of the main loop once the run has started: how late a deadline may be noticed."""
ROLL_CALL_PERIOD = 0.5
"""Longest wait of the main loop during the roll call."""
PROGRESS_PERIOD = 0.2
"""Seconds between two progress reports (``on_progress``)."""
REPORT_WAIT = 2.0
"""After End, seconds (at most the deadline) to wait for the agents' reports."""


@dataclass(frozen=True, kw_only=True)
class ClockOptions:
    """How the clock paces a run. Validated when built (``ScenarioError`` names the flag)."""

    window: int = DEFAULT_WINDOW
    """W: steps granted beyond the last complete one (1 = strict lock-step)."""
    rate: float | None = None
    """Steps per second to pace the run at (then W = 1), or None: as fast as it goes."""
    startup_timeout: float = STARTUP_TIMEOUT
    """Seconds the roll call may take."""
    on_agent_loss: str = "stop"
    """What a follower lost mid-run does: ``stop`` the run, or let it ``continue`` without it."""

    def __post_init__(self) -> None:
        if isinstance(self.window, bool) or not isinstance(self.window, int) or not 1 <= self.window <= MAX_WINDOW:
            raise ScenarioError("--window", f"must be in 1..{MAX_WINDOW}, found {self.window}")
        if self.rate is not None and not (math.isfinite(self.rate) and self.rate > 0):
            raise ScenarioError("--rate", f"must be a positive number of steps per second, found {self.rate}")
        if self.on_agent_loss not in AGENT_LOSS:
            raise ScenarioError("--on-agent-loss", f"must be one of {', '.join(AGENT_LOSS)}, found {self.on_agent_loss!r}")
        if not (math.isfinite(self.startup_timeout) and self.startup_timeout > 0):
            raise ScenarioError("--startup-timeout", f"must be a positive number of seconds, found "
                                f"{self.startup_timeout}")

    @property
    def grant_window(self) -> int:
        return 1 if self.rate is not None else self.window

    def argv(self) -> list[str]:
        """These options as ``poscon clock`` flags (what the launcher passes on)."""
        out = ["--window", str(self.window), "--startup-timeout", repr(self.startup_timeout),
               "--on-agent-loss", self.on_agent_loss]
        return out + (["--rate", repr(self.rate)] if self.rate is not None else [])


class Clock:
    """Roll call, grants, step completion, deadline, heartbeat, end. Callbacks run under ``self.lock``."""

    def __init__(self, sc: Scenario, bus: Bus, run_id: str, T: int, seed: int | None, *, deadline: float,
                 options: ClockOptions = ClockOptions(), recorder: Recorder | None = None,
                 time: TimeSource = SYSTEM_TIME, on_progress: Callable[[int, int], None] | None = None,
                 faults: FaultRealization | None = None, design: Design | None = None,
                 freezes: tuple[tuple[int, int, float], ...] = ()) -> None:
        """``faults``: the run's fault realization (``runtime.faults.run_realization``), given to
        the recorder as well (a recorder made here gets it). ``design``: the run's, whose
        followers' parts their Ready digests must match (None: not compared). ``freezes``: the
        plan's (follower, step, seconds), told to the Rerun sink's events as their steps complete."""
        self.freezes = sorted(freezes, key=lambda f: f[1])
        self.sc, self.bus, self.run_id, self.T, self.seed = sc, bus, run_id, T, seed
        self.deadline, self.rate, self.startup_timeout = deadline, options.rate, options.startup_timeout
        self.window = options.grant_window
        self.half = max(1, self.window // 2)
        self.time, self.on_progress = time, on_progress
        self.recorder = recorder if recorder is not None else Recorder(sc, T, faults=faults)
        self.shapes = self.recorder.shapes
        self.agents: tuple[int, ...] = (keys.LEADER_ID, *sc.ids)
        self.col = {a: c for c, a in enumerate(self.agents)}
        self.sigma = switching_signal(sc, T, seed, dtype=np.int16 if len(sc.graphs) < 2**15 else np.int64)
        """sigma(k) of every step (int16: 2 bytes a step, a long run's largest array)."""
        self.faults = None if faults is None else PlannedFaults(faults, sc, T, self.sigma)
        self.ring = MAX_WINDOW + 1
        """Steps kept per open-step table (``got``, ``count``, ``recent``): more than any window."""
        self.design = design
        self.on_loss = options.on_agent_loss
        if self.on_loss == "continue" and self.faults is None:
            # the links of a lost follower are dropped through the grants' masks: an empty plan's
            from poscon.shared.model.fault_realization import realization_from_arrays
            self.faults = PlannedFaults(realization_from_arrays({}, sc, self.sigma, source="no plan"), sc, T, self.sigma)
        self.away = Absences(self.shapes, T, self.ring, None if faults is None else faults.absent, self.agents,
                             keep_recent=self.on_loss == "continue")
        """Crashes, losses and rejoins: who is excused at which steps, and what they are held at."""
        self.seen: dict[int, set[int]] = {}
        """follower -> the agents that have seen its current token after their Ready (``Seen``,
        or a rejoin Ready of theirs, which waits for its peers' tokens); emptied when it goes."""
        self.feeds: dict[int, tuple[int, ...]] = {}
        """rejoiner -> the agents it may hear (``possible_neighbours``): who must have seen it."""
        self.waits: dict[int, tuple[int, tuple[int, ...]]] = {}
        """follower -> (k, js): the step it last said it was stuck at, and whose states it waited for."""
        self._digests: dict[int, tuple[tuple[str, str], ...]] = {}
        # which agents delivered each open step: a ring over the at most W open steps
        self.got = np.zeros((self.ring, len(self.agents)), dtype=bool)
        self.count = np.zeros(self.ring, dtype=np.int64)
        self.full = len(self.agents)
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.present: set[int] = set()
        self.ready: set[int] = set()
        self.reports: dict[int, dict[str, int]] = {}
        self.drops = Drops()
        self.started = False
        self.upto = -1
        self.last_complete = -1
        self.done = False
        self.error: RunError | None = None
        self.t_open = time.monotonic()
        self.t_start: float | None = None
        self.t_start_wall: float | None = None
        self.t_done: float | None = None
        self.last_progress = self.t_open
        self.last_report = -math.inf
        self.grants_sent = 0
        self.t_grant = self.t_open
        bus.on_error = self._callback_error

    # -- wiring --------------------------------------------------------------------------------

    def start(self) -> None:
        rid = self.run_id
        # every agent's expected digest now, on this thread, not in the Ready callbacks: a few ms
        # each (the scenario's TOML is hashed), all in the roll call's last moments, on the
        # transport's thread, which must keep the links alive within their lease
        for a in self.agents:
            self._expected_digest(a)
        self.grant_pub = self.bus.publisher(keys.grant(rid))
        self.end_pub = self.bus.publisher(keys.end(rid))
        self.bus.subscribe(keys.leader(rid), self._on_leader)
        for a in self.sc.ids:
            self.bus.subscribe(keys.record(rid, a), partial(self._on_record, a))
        self.bus.subscribe_keyed(keys.ready_sub(rid), self._on_ready)
        rejoiners = self.sc.ids if self.on_loss == "continue" else {s[0] for s in self.away.spans}
        self.rejoin_pub = {i: self.bus.publisher(keys.rejoin(rid, i)) for i in rejoiners}
        self.feeds = {i: possible_neighbours(self.sc, i) for i in rejoiners}
        self.bus.subscribe_keyed(keys.seen_sub(rid), self._on_seen)
        self.bus.subscribe_keyed(keys.report_sub(rid), self._on_report)
        self.bus.token(keys.alive_clock(rid))
        self.bus.watch(keys.alive_sub(rid), self._on_alive)

    def _callback_error(self, e: BaseException) -> None:
        self._abort(f"internal error in the clock: {e!r}", None)

    def _abort(self, message: str, agent: str | None) -> None:
        if self.error is None and not self.done:
            self.error = RunError(message, agent=agent, step=self.last_complete + 1)
        self.wake.set()

    def _agent_message(self, kind: str, decode: Callable, key: str, payload: bytes) -> tuple[int, object] | None:
        """(agent, message) of a payload on an agent's own key ``kind/I``, or None (counted)."""
        try:
            a = keys.parse_agent_key(self.run_id, kind, key)
            return a, decode(payload, self.run_id, sender=a)
        except ProtocolError as e:
            self.drops.add(e.reason)
            return None

    # -- roll call -----------------------------------------------------------------------------

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            who = keys.parse_alive(self.run_id, key)
        except ProtocolError:
            return
        if who is None or who not in self.col:
            return
        with self.lock:
            if alive:
                self.present.add(who)
                self._maybe_rejoin(who)  # if its rejoin Ready came before its token
                self._maybe_start()
            else:
                self.present.discard(who)
                self.seen.pop(who, None)  # its next incarnation must be seen afresh
                self.waits.pop(who, None)  # whom a process that ended said it waits for: moot now
                if (self.on_loss == "continue" and who != keys.LEADER_ID) or self.away.away(who, self.last_complete):
                    return  # its crash: the plan excuses it
                if not self.done:
                    s = self.last_complete + 1
                    when = f"at step {s}" if self.started else "during the roll call"
                    self._abort(f"{agent_name(who)} left the run {when} (liveliness token deleted: "
                                "the process ended or is unreachable)", agent_name(who))

    def _on_ready(self, key: str, payload: bytes) -> None:
        got = self._agent_message("ready", codec.decode_ready, key, payload)
        if got is not None:
            a, m = got
            with self.lock:
                if a not in self.col:
                    self.drops.add("wrong_sender")  # no such agent in this run
                    return
                if self.started and not m.rejoin:
                    self.drops.add("duplicate")  # the roll call is over: a Ready now changes nothing
                    return
                if not self._digest_ok(a, m):
                    return
                if m.rejoin and not self.started:
                    self._abort(f"{agent_name(a)} asked to rejoin (--rejoin) during the roll call: a run "
                                "that has not started is joined without --rejoin", agent_name(a))
                elif m.rejoin:
                    # its Ready waited for its peers' tokens: it has seen every rejoiner it feeds
                    for x, feeds in self.feeds.items():
                        if a in feeds and x in self.present:  # (x's current token, if it has one)
                            self.seen.setdefault(x, set()).add(a)
                    self.away.rejoin_ready.add(a)
                    self._maybe_rejoin_all()  # a's, and those that waited for a to see them
                else:
                    self.ready.add(a)
                    self._maybe_start()

    def _expected_digest(self, a: int) -> tuple[tuple[str, str], ...]:
        d = self._digests.get(a)
        if d is None:
            gains = self.design.for_follower(a) if self.design is not None and a != keys.LEADER_ID else None
            d = self._digests[a] = experiment_digest(self.sc, steps=self.T, seed=self.seed, run_id=self.run_id,
                                                     protocol=VERSION, gains=gains,
                                                     mu=None if gains is None else self.design.mu)
        return d

    def _digest_ok(self, a: int, m: Ready) -> bool:
        """Whether agent a computes the clock's experiment; if not, the roll call is aborted
        naming it and what differs. Lock held."""
        theirs = m.digest if self.design is not None or a == keys.LEADER_ID else tuple(
            kv for kv in m.digest if kv[0] != "design")
        diff = differences(self._expected_digest(a), theirs)
        if not diff:
            return True
        self.drops.add("digest")
        if self.started:  # a rejoin of another experiment: refused, the run goes on
            return False
        what = {"design": "its gains or mu (design.json)", "scenario": "its scenario", "steps": "its --steps",
                "seed": "its --seed", "run": "its run id", "protocol": "its protocol version"}
        self._abort(f"{agent_name(a)} refused at the roll call: {', '.join(what.get(d, d) for d in diff)} "
                    f"differ{'s' if len(diff) == 1 else ''} from the clock's (experiment digest items: "
                    f"{', '.join(diff)})", agent_name(a))
        return False

    def _maybe_start(self) -> None:
        if self.started or self.error is not None:
            return
        if len(self.ready) == self.full and len(self.present) == self.full:
            self.started = True
            self.t_start = self.last_progress = self.time.monotonic()
            self.t_start_wall = self.time.wall()
            self._grant()

    # -- crashes and rejoins -------------------------------------------------------------------

    def _on_seen(self, key: str, payload: bytes) -> None:
        got = self._agent_message("seen", codec.decode_seen, key, payload)
        if got is None:
            return
        j, m = got
        with self.lock:
            if j not in self.col or m.agent not in self.feeds:
                self.drops.add("wrong_sender")  # no such agent, or about one that cannot rejoin
                return
            # kept even before we see that token ourselves (it may reach j first); the token's
            # deletion empties the set, long before a restart's new token can be seen
            self.seen.setdefault(m.agent, set()).add(j)
            self._maybe_rejoin(m.agent)

    def _unseen(self, a: int) -> list[int]:
        """The agents follower a hears from that are here and have not seen its token. Lock held."""
        have = self.seen.get(a, set())
        return [j for j in self.feeds.get(a, ()) if j in self.present and j not in have
                and not (j != keys.LEADER_ID and self.away.away(j, self.last_complete))]

    def _maybe_rejoin(self, a: int) -> None:
        """Tell follower a where to resume once its rejoin Ready is in, its token seen by us and by
        every agent it hears from (else a state one of them publishes may not reach it). Lock held."""
        if a not in self.away.rejoin_ready or a not in self.present or self._unseen(a):
            return
        got = self.away.rejoin(a, self.last_complete, self.upto)
        if got is None:
            return
        b, lost = got
        if lost:
            self.faults.back(a, b)
        self.rejoin_pub[a].put(codec.encode(Rejoin(run_id=self.run_id, sender=a, step=b, row=self.away.held[a])))
        self._event(b, "rejoin", f"{agent_name(a)} rejoins from its held state")
        if self.started:
            self._grant()

    def _maybe_rejoin_all(self) -> None:
        """``_maybe_rejoin`` for every follower whose rejoin Ready is in. Lock held."""
        for a in sorted(self.away.rejoin_ready):
            self._maybe_rejoin(a)

    def _event(self, k: int, kind: str, text: str) -> None:
        """A line in the Rerun view's events (``RerunSink.fault_event``: thread-safe) for what the
        record does not hold."""
        sink = self.recorder.sink
        if sink is not None and hasattr(sink, "fault_event"):
            sink.fault_event(k, kind, text)

    def _declare_lost(self, i: int, s: int) -> None:
        """``--on-agent-loss continue``: follower i, whose row of step s is missing past the
        deadline, is absent from s on, held at the state its step s - 1 led to. Lock held."""
        if self.design is None:
            self._abort(f"{agent_name(i)} was lost at step {s}, and the clock has no design to hold its "
                        "state with (--on-agent-loss continue needs --design)", agent_name(i))
            return
        from poscon.coordinator.runtime.held import held_row
        from poscon.shared.model.graphs import neighbours

        k = s - 1
        p = int(self.sigma[k])
        cut = {int(j) for j, r in self.faults.real.dropped(k).tolist() if r == i} if self.faults is not None else set()
        cut |= set(self.away.excused_ids(k)) | self.away.lost_seen.get((k, i), set())
        used = [j for j in neighbours(self.sc.graphs[p], i) if j not in cut]
        prev, nbr_w = self.away.inputs_of_step(i, k, used)
        self.away.declare_lost(i, s, held_row(self.sc, self.shapes, self.design.for_follower(i), self.design.mu, i,
                                              prev, nbr_w))
        self.faults.lose(i, s)
        self._event(s, "crash", f"{agent_name(i)} lost (no state past the deadline): the run goes on without it "
                                "(--on-agent-loss continue)")

    # -- steps ---------------------------------------------------------------------------------

    def _grant(self, again: bool = False) -> None:
        """Open steps up to last_complete + W (W = 1 under a rate). Caller holds the lock.

        ``again``: repeat the current grant even if it opens nothing new (the heartbeat)."""
        upto = min(self.T, self.last_complete + self.window)
        if self.rate is not None and again:
            upto = self.upto
        first = self.last_complete + 1
        if self.faults is not None:
            upto = self.faults.limit(first, upto)
            if self.away:
                upto = self.away.cap(upto)
        if upto <= self.upto and self.grants_sent and not again:
            return
        self.t_grant = self.time.monotonic()
        last_sigma = min(upto, self.T - 1)
        sig = tuple(int(p) for p in self.sigma[first:last_sigma + 1])
        drops, delays = ((), ()) if self.faults is None or last_sigma < first else self.faults.masks(first, last_sigma)
        new = max(first, self.upto + 1)
        if new <= last_sigma:
            self.recorder.granted(new, sig[new - first:])
        self.upto = upto
        self.grants_sent += 1
        self.grant_pub.put(codec.encode(Grant(run_id=self.run_id, upto=upto, first=first, sigma=sig,
                                              window=self.window, drops=drops, delays=delays,
                                              gone=tuple(sorted(self.away.gone)))))

    def _take(self, a: int, s: int) -> bool:
        """Whether agent a's state of step s belongs to the run (else it is counted). Lock held."""
        if self.error is not None:
            return False  # aborted: the record stops where the run failed
        if s > self.upto:
            self.drops.add("wrong_step")  # beyond every grant: a protocol violation
            return False
        c, r = self.col[a], s % self.ring
        if s <= self.last_complete or self.got[r, c]:
            self.drops.add("duplicate")
            return False
        self.got[r, c] = True
        self.count[r] += 1
        return True

    def _file(self, a: int, first: int, rows: np.ndarray, store: Callable[[int, np.ndarray], None]) -> None:
        """Store the steps of agent a's block (rows of steps first ..) that belong; advance. Lock held."""
        keep = [i for i in range(len(rows)) if self._take(a, first + i)]
        if len(keep) == len(rows):
            store(first, rows)
        else:
            for i in keep:
                store(first + i, rows[i:i + 1])
        self.away.remember(a, first, rows, keep)
        s = self.last_complete + 1
        if s <= self.T and self.count[s % self.ring] == self.full - self.away.excused(s):
            self._completed()

    def _on_record(self, fid: int, payload: bytes) -> None:
        m = codec.decode_or_drop(self.drops, codec.decode_record_block, payload, self.shapes, self.run_id, fid)
        if m is not None:
            with self.lock:
                if m.wait is not None and fid in self.present:
                    # (a report that arrives after its sender's token went is that of a process
                    # that ended: it waits for nothing any more, and is silent)
                    self.waits[fid] = m.wait
                if m.lost and self.error is None and self._fresh(fid, m.first, len(m.rows)):
                    # before the rows: a step's losses are in the record before the step completes
                    self._file_losses(fid, m.lost)
                rows = m.rows
                if self.away:
                    rows, took = self.away.hold(fid, m.first, rows)
                    if took and self.away.rejoin_ready:
                        self._maybe_rejoin(fid)
                self._file(fid, m.first, rows, partial(self.recorder.add_rows, fid))

    def _fresh(self, a: int, first: int, n: int) -> bool:
        """Whether rows first .. first+n-1 of agent a would all be taken (none held already, none
        beyond every grant): a block of the agent's own, not a replay or a forgery. Lock held."""
        c = self.col[a]
        return all(self.last_complete < s <= self.upto and not self.got[s % self.ring, c]
                   for s in range(first, first + n))

    def _file_losses(self, fid: int, lost: tuple[tuple[int, int], ...]) -> None:
        """The links follower fid gave up on, into the record: only steps still open to a loss
        (a step's losses come no later than the follower's next row) and real in-links of it at
        that step, so a forged block adds no phantom drop. Lock held."""
        from poscon.shared.model.graphs import neighbours

        rows = []
        for k, j in lost:
            if self.last_complete <= k <= min(self.upto, self.T - 1) and \
                    j in neighbours(self.sc.graphs[int(self.sigma[k])], fid):
                rows.append((k, j, fid))
            else:
                self.drops.add("wrong_step")
        if rows:
            self.recorder.add_faults(drops=np.array(rows, dtype=np.int64))
            self.away.remember_losses(fid, rows)

    def _on_leader(self, payload: bytes) -> None:
        b = codec.decode_or_drop(self.drops, codec.decode_leader_block, payload, self.shapes, self.run_id)
        if b is not None:
            with self.lock:
                self._file(keys.LEADER_ID, b.first, b.x0, self.recorder.add_leader)

    def _completed(self) -> None:
        """Advance last_complete over every complete step; grant or finish. Caller holds the lock."""
        k = self.last_complete
        away = self.away
        while k < self.T and self.count[(k + 1) % self.ring] == self.full - (away.excused(k + 1) if away.spans else 0):
            k += 1
            self.count[k % self.ring] = 0
            self.got[k % self.ring] = False
            if away.spans:
                for i in away.excused_ids(k):  # absent: its held row (the simulator's record)
                    self.recorder.add_rows(i, k, away.held_nan[i][None])
                    if i in away.declared and k < self.T:  # a planned absence is in the realization
                        self.recorder.add_faults(absent=np.array([[i, k, k + 1]], dtype=np.int64))
            if away.lost_seen:
                away.forget_losses(k)
        self.last_complete = k
        self.last_progress = self.time.monotonic()
        if k == self.T:
            self.done = True
            self.t_done = self.last_progress
            self.wake.set()
            return
        if away.rejoin_ready:  # a rejoiner whose Ready came before its loss was declared rejoins
            self._maybe_rejoin_all()  # once the step it was declared lost at is complete
        if self.rate is not None:
            self.wake.set()  # the main thread paces the grants
        elif self.last_complete + self.window - self.upto >= self.half:
            self._grant()
        if self.recorder.wants(k - 1):
            self.wake.set()  # the main thread feeds the sink, or streams the record to disk

    def _on_report(self, key: str, payload: bytes) -> None:
        got = self._agent_message("report", codec.decode_report, key, payload)
        if got is not None:
            with self.lock:
                if got[0] in self.col:
                    self.reports[got[0]] = got[1].dropped
                else:
                    self.drops.add("wrong_sender")
            self.wake.set()

    # -- main thread ---------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Drive the run to its end; afterwards ``error`` says why it was aborted (after End)."""
        while True:
            self.time.wait(self.wake, self._timeout(self.time.monotonic()))
            self.wake.clear()
            if stop.is_set():
                self._abort("the clock was interrupted", "clock")
            if self.poll(self.time.monotonic()):
                break
        self._finish()

    def _timeout(self, now: float) -> float:
        """How long the main loop may wait: until the next timing rule is due, LOOP_PERIOD at most."""
        return max(0.0, min(LOOP_PERIOD if self.started else ROLL_CALL_PERIOD, self._next_due() - now))

    def _next_due(self) -> float:
        """When the next timing rule of ``_check`` falls due (reads without the lock: a stale
        value only makes the loop wake early or at its period)."""
        if not self.started:
            return self.t_open + self.startup_timeout
        due = self.t_grant + heartbeat_period(self.deadline)
        if self.last_complete < self.upto:
            return min(due, self.last_progress + self.deadline)
        if self.rate is not None:
            return min(due, self._due())
        return due

    def _due(self) -> float:
        """When the step after ``upto`` may be granted under the rate."""
        return self.t_start + (self.upto + 1) / self.rate

    def poll(self, now: float) -> bool:
        """One iteration of the main loop at time ``now``: roll-call timeout, deadline, paced
        grant, heartbeat; the recorder fed up to the last complete step; progress. True once
        the run is over (completed or aborted)."""
        with self.lock:
            if self.error is None and not self.done:
                self._check(now)
            done, over = self.done, self.done or self.error is not None
            lc = self.last_complete
        # one step held back while the run goes: a follower's link losses of step k come with its
        # row of step k + 1, and the recorder writes no fault row of a step it has passed
        self.recorder.completed(lc if over else lc - 1)
        while self.freezes and self.freezes[0][1] <= lc:
            i, k, s = self.freezes.pop(0)
            self._event(k, "freeze", f"{agent_name(i)} stopped (SIGSTOP) for {s:g} s")
        if self.on_progress is not None and self.started and (done or now - self.last_report > PROGRESS_PERIOD):
            self.on_progress(lc, self.T)
            self.last_report = now
        return over

    def _check(self, now: float) -> None:
        """The timing rules at time ``now``. Caller holds the lock."""
        if not self.started:
            if now >= self.t_open + self.startup_timeout:
                self._abort_roll_call()
        elif self.last_complete < self.upto and now >= self.last_progress + self.deadline:
            s = self.last_complete + 1
            away = self.away.excused_ids(s)
            missing = [a for a in self.agents if not self.got[s % self.ring, self.col[a]] and a not in away]
            # a follower stuck at s - 1 said whose states it waits for; one that said nothing is
            # gone (dead, frozen, or cut off from the clock)
            stuck = {a: self.waits[a][1] for a in missing if a in self.waits and self.waits[a][0] == s - 1}
            silent = [a for a in missing if a not in stuck and a != keys.LEADER_ID]
            if self.on_loss == "continue" and silent and keys.LEADER_ID not in missing and s >= 1:
                for a in silent:
                    self._declare_lost(a, s)
                self.last_progress = now
                if self.error is None:
                    self._grant(again=True)  # the others learn it at once: masks and ``gone``
                    if self.count[s % self.ring] == self.full - self.away.excused(s):
                        self._completed()
                return
            names = ", ".join(agent_name(a) for a in missing)
            why = "".join(f"; {agent_name(a)} waits for the state of step {s - 1} of "
                          f"{', '.join(agent_name(j) for j in js)} ({', '.join(f'link {j} -> {a}' for j in js)} "
                          "does not deliver: cut, or its sender gone?)" for a, js in stuck.items() if js)
            hint = " (--link-timeout S lets a follower go on without a link that does not deliver)" if (
                self.on_loss == "continue" and stuck and not silent) else ""
            culprit = silent[0] if silent else (missing[0] if missing else None)
            self._abort(f"step {s} did not complete within {self.deadline:g} s: "
                        f"no state from {names}{why}{hint}", None if culprit is None else agent_name(culprit))
        elif self.rate is not None and self.last_complete == self.upto and now >= self._due():
            self._grant()
            self.last_progress = now
        elif self._rejoin_overdue(now):
            pass
        elif now >= self.t_grant + heartbeat_period(self.deadline):
            self._grant(again=True)

    def _rejoin_overdue(self, now: float) -> bool:
        """Abort if the run waits at a crashed follower's resume step longer than a roll call may take."""
        if not self.away or self.last_complete != self.upto or now < self.last_progress + self.startup_timeout:
            return False
        late = self.away.overdue(self.upto + 1)
        if late:
            a = late[0]
            unseen = self._unseen(a) if a in self.away.rejoin_ready and a in self.present else []
            why = (f": {', '.join(agent_name(j) for j in unseen)} did not see it (no Seen: not linked to it?)"
                   if unseen else "")
            self._abort(f"{agent_name(a)} did not rejoin at step {self.upto + 1} within "
                        f"{self.startup_timeout:g} s of its planned restart{why}", agent_name(a))
        return bool(late)

    def _abort_roll_call(self) -> None:
        absent = [a for a in self.agents if a not in self.present]
        unready = [a for a in self.agents if a in self.present and a not in self.ready]
        parts = ([f"{', '.join(agent_name(a) for a in absent)} not present"] if absent else []) + (
            [f"{', '.join(agent_name(a) for a in unready)} present but not ready (not linked to "
             "every peer: check that each one listens on an endpoint the others can reach)"]
            if unready else [])
        self._abort(f"roll call incomplete after {self.startup_timeout:g} s: " + "; ".join(parts),
                    agent_name((absent + unready)[0]))

    def _finish(self) -> None:
        """Send End and collect the agents' reports (bounded)."""
        with self.lock:
            err = self.error
            end = End(run_id=self.run_id, ok=err is None, step=self.last_complete,
                      agent=None if err is None else err.agent,
                      message="done" if err is None else str(err))
            # Every agent present at End reports before it leaves; its token's DELETE (a
            # declaration, sent at a higher priority than data) can overtake that report, so
            # an agent that leaves after End is still waited for (bounded below).
            expected = set(self.present)
        self.end_pub.put(codec.encode(end))
        limit = self.time.monotonic() + min(self.deadline, REPORT_WAIT)
        while True:
            with self.lock:
                waiting = [a for a in expected if a not in self.reports]
            left = limit - self.time.monotonic()
            if not waiting or left <= 0:
                break
            self.time.wait(self.wake, left)
            self.wake.clear()
        with self.lock:
            late = {a: d.get("late", 0) for a, d in self.reports.items() if d.get("late")}
        for a, n in sorted(late.items()):
            self._event(self.last_complete, "late", f"{agent_name(a)} discarded {n} neighbour state(s) that came "
                                                    "after it had gone on without them (--link-timeout)")

    def outcome(self) -> Outcome:
        """What the run's record needs to know from the clock (after ``run``)."""
        with self.lock:
            dropped: dict[str, dict[str, int] | None] = {"clock": self.drops.nonzero()}
            for a in self.agents:
                dropped[agent_name(a)] = dict(self.reports[a]) if a in self.reports else None
            run_s = (self.t_done - self.t_start) if (self.t_done is not None and self.t_start is not None) else None
            return Outcome(error=self.error, last_complete=self.last_complete, agents=len(self.agents),
                           window=self.window, rate=self.rate, deadline=self.deadline, grants=self.grants_sent,
                           dropped=dropped,
                           roll_call_s=None if self.t_start is None else self.t_start - self.t_open,
                           step0_wall_time=self.t_start_wall, run_s=run_s)
