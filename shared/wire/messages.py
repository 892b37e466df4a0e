"""The wire messages of a distributed run: frozen, versioned, typed records.

Every message carries the protocol ``VERSION`` (checked by the codec) and the run id; every
per-agent message carries its sender, which must equal the agent id in its key. Vectors are
float64 arrays of exact, scenario-determined lengths (the codec checks them against a
``record.rows.Shapes``). Who sends what, on which key (see ``keys``):

    follower -> nbrs ObserverState                  obs/I/P      one per step (w_i(k) only)
    follower -> clock RecordBlock                   record/I     every few steps, and when idle
    leader -> all    LeaderBlock                    leader       one per grant
    clock  -> agents Grant                          ctl/grant    every W/2 completed steps (with
                                                                 the planned faults of its steps)
    clock  -> agents End                            ctl/end      once
    agent  -> clock  Ready                          ready/I      once, at start-up (and at a rejoin)
    agent  -> clock  Seen                           seen/I       when it sees a (rejoining) follower's
                                                                 token after its own Ready
    clock  -> fol. I Rejoin                         ctl/rejoin/I once per rejoin: resume step, held state
    agent  -> clock  Report                         report/I     once, after End

Room for later issues: a new record type takes a new ``TAG``; a changed layout bumps ``VERSION``.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # vectors are numpy arrays; the records need no numpy to be defined (--help stays light)
    import numpy as np

VERSION = 4
"""Protocol version: the first element of every payload (and the ``v4`` of every key, ``keys.ROOT``).
2: the Grant carries the planned link faults of its steps (``drops``, ``delays``).
3: RecordBlock carries the links its follower gave up on (``lost``, ``--link-timeout``); Ready
carries the experiment's digest and whether the agent rejoins; the clock answers a rejoin with
``Rejoin``.
4: an agent says (``Seen``) when it sees a follower's token appear after its own Ready, and the
clock resumes a rejoiner only once everyone it hears from has seen it."""

MAX_WINDOW = 256
"""Upper bound on any grant window and leader block length (steps)."""
DEFAULT_WINDOW = 64
"""Grant window W when none is given: the rate stops rising beyond it (deploy/RUNTIME.md)."""
MAX_GRANT_FAULT_BYTES = 1 << 18
"""Most bytes of link masks one Grant carries (256 kB): the clock grants fewer steps at once
rather than send more, so a grant stays below the codec's payload limit whatever the graphs."""
MAX_STEPS = 10**9
"""Upper bound on any step number on the wire."""
STARTUP_TIMEOUT = 60.0
"""Seconds the clock waits for every agent's token and Ready (the roll call) before it aborts the
run. Long enough for a follower started without a design to compute its gains. An agent waits
twice as long for its first grant (``AGENT_STARTUP_TIMEOUT``), so that the clock, which can name
who is missing, is the one that reports a failed start."""
AGENT_STARTUP_TIMEOUT = 2 * STARTUP_TIMEOUT
"""Seconds an agent waits for its first grant before it gives up on the clock."""


def heartbeat_period(deadline: float) -> float:
    """The clock repeats its grant when it has sent none for this long (``deadline`` / 2), so that
    an agent waiting between slow steps (``--rate``) knows the clock is alive."""
    return deadline / 2


def clock_silence_limit(deadline: float) -> float:
    """An agent that has heard nothing from the clock for this long (four heartbeats and a
    second of slack) takes it for gone and exits."""
    return 2 * deadline + 1.0


class Tag:
    """Record type codes (second element of every payload)."""

    OBSERVER_STATE = 1
    LEADER_BLOCK = 2
    GRANT = 3
    END = 4
    READY = 5
    REPORT = 6
    RECORD_BLOCK = 7
    REJOIN = 8
    SEEN = 9


@dataclass(frozen=True, slots=True, eq=False)
class ObserverState:
    """w_i(k), what follower i's neighbours need from it at step k (sent on the key of graph
    sigma(k), to the neighbours of that graph only)."""

    run_id: str
    sender: int
    """Follower id, >= 1; equals the id in the key."""
    step: int
    """k."""
    w: np.ndarray
    """(n0,) distributed-observer state w_i(k)."""


@dataclass(frozen=True, slots=True, eq=False)
class RecordBlock:
    """Follower ``sender``'s signals of steps first .. first+S-1, for the run record.

    ``rows[s]`` = [w(n0) | x(n_i) | eta(n_i), output feedback only | y(q) | u(m_i)] of step first+s
    (``record.rows.Shapes``); all of it known before step k's exchange, so the follower sends rows
    in blocks to the clock without delaying its neighbours.
    """

    run_id: str
    sender: int
    first: int
    rows: np.ndarray
    """(S, width), 0 <= S <= MAX_WINDOW (0: a block that only says what the follower waits for)."""
    lost: tuple[tuple[int, int], ...] = ()
    """(k, j): at step k the follower gave up waiting for w_j(k) (x0(k) for j = 0) after
    ``--link-timeout`` and went on without it (a_ij(k) = 0). Every loss of a step k < first + S
    is in this block or an earlier one: a follower decides step k's losses before it files row
    k + 1, and sends them with the next rows (at most MAX_LOST per block)."""
    wait: tuple[int, tuple[int, ...]] | None = None
    """(k, js): the follower has been stuck at step k, waiting for the states of js (0: the
    leader's x0). Sent when it stays stuck (then S may be 0), for the clock's diagnosis."""

    @property
    def steps(self) -> range:
        return range(self.first, self.first + self.rows.shape[0])


MAX_LOST = 512
"""Most lost links one RecordBlock carries (a follower flushes when it has gathered this many)."""


@dataclass(frozen=True, slots=True, eq=False)
class LeaderBlock:
    """The leader's x0 and y0 for steps first .. first+S-1 (the leader needs no inputs, so it
    publishes every granted step at once)."""

    run_id: str
    first: int
    x0: np.ndarray
    """(S, n0), 1 <= S <= MAX_WINDOW."""
    y0: np.ndarray
    """(S, q)."""

    @property
    def steps(self) -> range:
        return range(self.first, self.first + self.x0.shape[0])


@dataclass(frozen=True, slots=True)
class Grant:
    """Agents may publish their state of every step <= ``upto``.

    ``sigma[j]`` is sigma(first + j), the graph index used from step first+j to first+j+1; the
    clock repeats every step not yet complete, so a late or restarted agent catches up from any
    one grant. ``first + len(sigma) - 1 <= upto``; steps below ``first`` are complete. The planned
    link faults of those steps come with them (``drops``, ``delays``), decided by the clock from
    the run's fault plan, so every follower applies the realization the simulator applies.
    """

    run_id: str
    upto: int
    first: int
    sigma: tuple[int, ...]
    window: int
    """W: the clock never grants more than W steps beyond the last complete one (1 = lock-step)."""
    drops: tuple[int, ...] = ()
    """Empty (no drop), or one mask per entry of ``sigma``: bit b of the mask of step k set = the
    fault plan drops link b of graph sigma(k) at step k, links numbered as
    ``fault_realization.graph_link_rows`` sorts them ((j, i): leader links [0, i] first): i
    neither waits for nor uses w_j(k) (x0(k))."""
    delays: tuple[tuple[int, tuple[int, ...]], ...] = ()
    """Empty (no delay), or one (mask, d) per entry of ``sigma``: at step k, i uses w_j(k - d[n])
    (x0(k - d[n]) for j = 0) on link b, the n-th set bit of the mask; 1 <= d <= min(k, MAX_DELAY).
    No link is both dropped and delayed."""
    gone: tuple[int, ...] = ()
    """Followers the clock has declared lost (``--on-agent-loss continue``) and not seen rejoin: their
    links count as dropped from their loss on; one that hears itself named knows the run went on
    without it."""


@dataclass(frozen=True, slots=True)
class End:
    """The run is over: ``ok`` after the last step, else aborted at ``step`` because of ``agent``."""

    run_id: str
    ok: bool
    step: int
    """Last complete step (-1: none)."""
    agent: str | None
    """Who the failure concerns, e.g. "follower 3", or None."""
    message: str


@dataclass(frozen=True, slots=True)
class Ready:
    """Agent ``sender`` has declared every subscriber and sees every agent it exchanges with."""

    run_id: str
    sender: int
    pid: int
    digest: tuple[tuple[str, str], ...] = ()
    """(item, hex digest) of what the agent computes with (``model.digest.experiment_digest``):
    the clock refuses an agent whose items differ from its own, naming them."""
    rejoin: bool = False
    """A follower restarted after a crash (``poscon follower --rejoin``): it waits for ``Rejoin``."""


@dataclass(frozen=True, slots=True)
class Seen:
    """Agent ``sender`` sees the liveliness token of follower ``agent``, which appeared after
    ``sender``'s own Ready (a restarted follower's): from now on it knows that follower's
    subscribers (a token comes after the subscribers declared before it), so what it publishes
    reaches it. Before that, a state it publishes may not (seen: a neighbour's state of the resume
    step published 4 ms before it saw the rejoiner's token never arrived)."""

    run_id: str
    sender: int
    agent: int


@dataclass(frozen=True, slots=True, eq=False)
class Rejoin:
    """The clock to follower ``sender`` after its rejoin Ready: resume at ``step`` from ``row``,
    the record row of its held state (``record.rows`` layout; w, x and eta are used)."""

    run_id: str
    sender: int
    step: int
    row: np.ndarray


@dataclass(frozen=True, slots=True)
class Report:
    """What agent ``sender`` dropped, per reason, and the last step it computed."""

    run_id: str
    sender: int
    last_step: int
    dropped: dict[str, int] = field(default_factory=dict)




# Reasons a message is dropped (the counter keys of summary.json "dropped").
DROP_REASONS = (
    "foreign_run",    # run id in the payload is not this run's
    "wrong_sender",   # sender field differs from the id in the key
    "wrong_step",     # a step already passed, or beyond what any grant can allow
    "duplicate",      # a second message for a (sender, step) already held
    "not_neighbour",  # the sender is not a neighbour in the graph of that step (or sent for another graph)
    "link_dropped",   # a state of a step at which the fault plan drops that link (never used for that step)
    "late",           # a state that came after its receiver gave up on it (--link-timeout)
    "digest",         # a Ready whose experiment digest differs from the clock's (the agent is refused)
    "revoked",        # a link the clock dropped (its follower lost) after this follower had used it
    "forged",         # a second, different state of one sender and step: someone else used its key
    "malformed",      # not a valid record (type, schema, length, size), or on a key no agent has
    "non_finite",     # NaN or infinity in a vector
    "version",        # another protocol version
)


class Drops:
    """Messages dropped, counted per reason (``DROP_REASONS``); safe from any callback thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(DROP_REASONS, 0)

    def add(self, reason: str) -> None:
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1

    def nonzero(self) -> dict[str, int]:
        """The reasons counted at least once: the ``summary.json`` form."""
        with self._lock:
            return {k: v for k, v in self._counts.items() if v}
