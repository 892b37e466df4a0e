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

from poscon.coordinator.runtime.faults import PlannedFaults
from poscon.coordinator.runtime.recorder import Outcome, Recorder
from poscon.shared.errors import ProtocolError, RunError, ScenarioError
from poscon.shared.model.fault_realization import FaultRealization
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import switching_signal
from poscon.shared.timesource import SYSTEM_TIME, TimeSource
from poscon.shared.transport.base import Bus
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import (DEFAULT_WINDOW, MAX_WINDOW, STARTUP_TIMEOUT, Drops, End, Grant,
                                         heartbeat_period)

LOOP_PERIOD = 0.25
"""Longest wait of the main loop once the run has started: how late a deadline may be noticed."""
ROLL_CALL_PERIOD = 0.5
"""Longest wait of the main loop during the roll call."""
PROGRESS_PERIOD = 0.2
"""Seconds between two progress reports (``on_progress``)."""
REPORT_WAIT = 2.0
"""After End, seconds (at most the deadline) to wait for the agents' reports."""


def agent_name(a: int) -> str:
    return "leader" if a == keys.LEADER_ID else f"follower {a}"


@dataclass(frozen=True, kw_only=True)
class ClockOptions:
    """How the clock paces a run. Validated when built (``ScenarioError`` names the flag)."""

    window: int = DEFAULT_WINDOW
    """W: steps granted beyond the last complete one (1 = strict lock-step)."""
    rate: float | None = None
    """Steps per second to pace the run at (then W = 1), or None: as fast as it goes."""
    startup_timeout: float = STARTUP_TIMEOUT
    """Seconds the roll call may take."""

    def __post_init__(self) -> None:
        if isinstance(self.window, bool) or not isinstance(self.window, int) or not 1 <= self.window <= MAX_WINDOW:
            raise ScenarioError("--window", f"must be in 1..{MAX_WINDOW}, found {self.window}")
        if self.rate is not None and not (math.isfinite(self.rate) and self.rate > 0):
            raise ScenarioError("--rate", f"must be a positive number of steps per second, found {self.rate}")
        if not (math.isfinite(self.startup_timeout) and self.startup_timeout > 0):
            raise ScenarioError("--startup-timeout", f"must be a positive number of seconds, found "
                                f"{self.startup_timeout}")

    @property
    def grant_window(self) -> int:
        return 1 if self.rate is not None else self.window

    def argv(self) -> list[str]:
        """These options as ``poscon clock`` flags (what the launcher passes on)."""
        out = ["--window", str(self.window), "--startup-timeout", repr(self.startup_timeout)]
        return out + (["--rate", repr(self.rate)] if self.rate is not None else [])


class Clock:
    """Roll call, grants, step completion, deadline, heartbeat, end. Callbacks run under ``self.lock``."""

    def __init__(self, sc: Scenario, bus: Bus, run_id: str, T: int, seed: int | None, *, deadline: float,
                 options: ClockOptions = ClockOptions(), recorder: Recorder | None = None,
                 time: TimeSource = SYSTEM_TIME, on_progress: Callable[[int, int], None] | None = None,
                 faults: FaultRealization | None = None) -> None:
        """``faults``: the run's fault realization (``runtime.faults.run_realization``), given to
        the recorder as well (a recorder made here gets it)."""
        self.sc, self.bus, self.run_id, self.T, self.seed = sc, bus, run_id, T, seed
        self.deadline, self.rate, self.startup_timeout = deadline, options.rate, options.startup_timeout
        self.window = options.grant_window
        self.half = max(1, self.window // 2)
        self.time, self.on_progress = time, on_progress
        self.recorder = recorder if recorder is not None else Recorder(sc, T, faults=faults)
        self.shapes = self.recorder.shapes
        self.agents: tuple[int, ...] = (keys.LEADER_ID, *sc.ids)
        self.col = {a: c for c, a in enumerate(self.agents)}
        self.sigma = switching_signal(sc, T, seed)
        self.faults = None if faults is None else PlannedFaults(faults, sc, T, self.sigma)
        # which agents delivered each open step: a ring over the at most W open steps
        self.ring = MAX_WINDOW + 1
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
        self.grant_pub = self.bus.publisher(keys.grant(rid))
        self.end_pub = self.bus.publisher(keys.end(rid))
        self.bus.subscribe(keys.leader(rid), self._on_leader)
        for a in self.sc.ids:
            self.bus.subscribe(keys.record(rid, a), partial(self._on_record, a))
        self.bus.subscribe_keyed(keys.ready_sub(rid), self._on_ready)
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
                self._maybe_start()
            else:
                self.present.discard(who)
                if not self.done:
                    s = self.last_complete + 1
                    when = f"at step {s}" if self.started else "during the roll call"
                    self._abort(f"{agent_name(who)} left the run {when} (liveliness token deleted: "
                                "the process ended or is unreachable)", agent_name(who))

    def _on_ready(self, key: str, payload: bytes) -> None:
        got = self._agent_message("ready", codec.decode_ready, key, payload)
        if got is not None:
            with self.lock:
                if got[0] in self.col:
                    self.ready.add(got[0])
                    self._maybe_start()

    def _maybe_start(self) -> None:
        if self.started or self.error is not None:
            return
        if len(self.ready) == self.full and len(self.present) == self.full:
            self.started = True
            self.t_start = self.last_progress = self.time.monotonic()
            self.t_start_wall = self.time.wall()
            self._grant()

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
                                              window=self.window, drops=drops, delays=delays)))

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
        s = self.last_complete + 1
        if s <= self.T and self.count[s % self.ring] == self.full:
            self._completed()

    def _on_record(self, fid: int, payload: bytes) -> None:
        m = codec.decode_or_drop(self.drops, codec.decode_record_block, payload, self.shapes, self.run_id, fid)
        if m is not None:
            with self.lock:
                self._file(fid, m.first, m.rows, partial(self.recorder.add_rows, fid))

    def _on_leader(self, payload: bytes) -> None:
        b = codec.decode_or_drop(self.drops, codec.decode_leader_block, payload, self.shapes, self.run_id)
        if b is not None:
            with self.lock:
                self._file(keys.LEADER_ID, b.first, b.x0, self.recorder.add_leader)

    def _completed(self) -> None:
        """Advance last_complete over every complete step; grant or finish. Caller holds the lock."""
        k = self.last_complete
        while k < self.T and self.count[(k + 1) % self.ring] == self.full:
            k += 1
            self.count[k % self.ring] = 0
            self.got[k % self.ring] = False
        self.last_complete = k
        self.last_progress = self.time.monotonic()
        if k == self.T:
            self.done = True
            self.t_done = self.last_progress
            self.wake.set()
            return
        if self.rate is not None:
            self.wake.set()  # the main thread paces the grants
        elif self.last_complete + self.window - self.upto >= self.half:
            self._grant()
        if self.recorder.sink is not None:
            self.wake.set()  # the main thread feeds the sink

    def _on_report(self, key: str, payload: bytes) -> None:
        got = self._agent_message("report", codec.decode_report, key, payload)
        if got is not None:
            with self.lock:
                if got[0] in self.col:
                    self.reports[got[0]] = got[1].dropped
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
        self.recorder.completed(lc)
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
            missing = [a for a in self.agents if not self.got[s % self.ring, self.col[a]]]
            names = ", ".join(agent_name(a) for a in missing)
            self._abort(f"step {s} did not complete within {self.deadline:g} s: "
                        f"no state from {names}", agent_name(missing[0]) if missing else None)
        elif self.rate is not None and self.last_complete == self.upto and now >= self._due():
            self._grant()
            self.last_progress = now
        elif now >= self.t_grant + heartbeat_period(self.deadline):
            self._grant(again=True)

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
