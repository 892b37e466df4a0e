"""Where the runtime reads time: an injectable clock, as trio's ``Clock``.

The clock process and the agents read every deadline, heartbeat, roll-call and start-up timeout
through a ``TimeSource`` and wait for their wake-up events through it. Programs use
``SystemTime``; protocol tests use ``VirtualTime``, in which protocol time passes only when every
participating thread waits and nothing is in flight, so an abort after a 60 s roll call or a
deadline test runs in milliseconds, without sleeping and without racing the real clock.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable, Protocol


class TimeSource(Protocol):
    """Monotonic time, wall time, and waiting for an event with a timeout (both in seconds)."""

    def monotonic(self) -> float:
        """Seconds on a clock that never goes back (differences are durations)."""
        ...

    def wall(self) -> float:
        """Seconds since the epoch (timestamps written into a record)."""
        ...

    def wait(self, event: threading.Event, timeout: float | None) -> bool:
        """Block until ``event`` is set or ``timeout`` seconds have passed; True if it is set."""
        ...


class SystemTime:
    """The machine's clocks: ``time.monotonic``, ``time.time``, ``Event.wait``."""

    def monotonic(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()

    def wait(self, event: threading.Event, timeout: float | None) -> bool:
        return event.wait(timeout)


SYSTEM_TIME = SystemTime()
"""The default time source of every runtime object (it holds no state)."""


class VirtualTime:
    """Protocol time for tests: it moves by ``advance`` or, with actors, by jumping ahead.

    An *actor* is a thread whose progress matters (a clock loop, an agent's wait loop): each is
    registered with ``actor()`` before any of them starts. When every actor is inside ``wait``
    with its event not set and ``quiet()`` holds (nothing in flight: e.g. a settled in-memory
    network), time jumps to the earliest deadline of the waiters, as trio's ``MockClock`` with
    ``autojump_threshold = 0``. Whatever moves things along without time passing (a delivery)
    should call ``poke()`` so that waiters re-check at once; a waiter also re-checks every
    ``RECHECK`` real seconds, for events set by code that does not poke.
    """

    RECHECK = 0.05
    """Real seconds between a waiter's re-checks when nobody pokes (a safety net, not a pace)."""

    def __init__(self, start: float = 0.0, *, wall_at_start: float = 1.7e9,
                 quiet: Callable[[], bool] | None = None) -> None:
        self._now = float(start)
        self._wall_offset = wall_at_start - start
        self._quiet = quiet or (lambda: True)
        self._cond = threading.Condition()
        self._waiters: dict[int, tuple[float, threading.Event]] = {}
        self._actors = 0
        self._next_waiter = 0
        self.jumps = 0
        """How many times time jumped ahead on its own."""

    def monotonic(self) -> float:
        with self._cond:
            return self._now

    def wall(self) -> float:
        return self._wall_offset + self.monotonic()

    def wait(self, event: threading.Event, timeout: float | None) -> bool:
        with self._cond:
            if timeout is None:
                deadline = math.inf
            else:
                # at least one representable step ahead, so that a waiter whose due time rounds
                # to "now" still lets time move (a loop waiting for `now >= due` cannot spin)
                deadline = max(self._now + max(0.0, timeout), math.nextafter(self._now, math.inf)) \
                    if timeout > 0 else self._now
            me = self._next_waiter
            self._next_waiter += 1
            self._waiters[me] = (deadline, event)
            try:
                while True:
                    if event.is_set():
                        return True
                    if self._now >= deadline:
                        return False
                    if not self._jump_locked():
                        self._cond.wait(self.RECHECK)
            finally:
                del self._waiters[me]

    def advance(self, seconds: float) -> None:
        """Move time ahead by ``seconds`` (>= 0) and wake the waiters that are due."""
        if seconds < 0:
            raise ValueError(f"time cannot go back ({seconds} s)")
        with self._cond:
            self._now += seconds
            self._cond.notify_all()

    def poke(self) -> None:
        """Something happened that waiters may be waiting for: let them re-check now."""
        with self._cond:
            self._cond.notify_all()

    def actor(self) -> "_Actor":
        """Register one actor now (before its thread starts); the thread's body runs inside the
        returned context manager, whose exit retires the actor (also when the body raises)."""
        with self._cond:
            self._actors += 1
        return _Actor(self)

    def _retire(self) -> None:
        with self._cond:
            self._actors -= 1
            self._cond.notify_all()

    def _jump_locked(self) -> bool:
        """Jump to the earliest waiter's deadline if every actor waits, no waiter's event is set
        and ``quiet()`` holds. Caller holds the condition."""
        if self._actors == 0 or len(self._waiters) < self._actors:
            return False
        if any(ev.is_set() for _, ev in self._waiters.values()) or not self._quiet():
            return False
        nxt = min(d for d, _ in self._waiters.values())
        if not math.isfinite(nxt) or nxt <= self._now:
            return False
        self._now = nxt
        self.jumps += 1
        self._cond.notify_all()
        return True


class _Actor:
    """The registration of one ``VirtualTime`` actor, retired when the context exits."""

    def __init__(self, vt: VirtualTime) -> None:
        self._vt = vt
        self._done = False

    def __enter__(self) -> "_Actor":
        return self

    def __exit__(self, *_exc: object) -> None:
        if not self._done:
            self._done = True
            self._vt._retire()
