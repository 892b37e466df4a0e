"""What a runtime program (agent or clock) sets up for its own process, explicitly, in ``main``:
its Linux scheduling policy, Zenoh's thread layout, signals and the garbage collector.

None of this happens at import or inside the bus: a library user's process keeps its own policy,
environment, signal handlers and collector unless it calls these. The measurements behind each
choice are in deploy/RUNTIME.md (Performance).
"""

from __future__ import annotations

import os
import signal
import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from poscon.shared.transport.options import RuntimeOptions

ONE_THREAD_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), "
                      "rx: (handover: app), net: (handover: app))")
"""ZENOH_RUNTIME for runtime processes: every zenoh pool hands its tasks over to one app thread,
so receiving, routing, our callback and sending run on that one thread: a message costs no
thread hand-off, and a step far fewer context switches, on a machine with fewer cores than
processes."""


ROUTER_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), "
                  "rx: (worker_threads: 1), net: (handover: app))")
"""ZENOH_RUNTIME for a process whose session routes (a router of its own, or the clock in router
mode): ``ONE_THREAD_RUNTIME`` but the rx pool on a thread of its own. A router forwards each
sample on the rx thread that received it, and a sample published with BLOCK congestion control
(all of poscon's) waits there while the outgoing link's transmit queue is full. That queue is
drained by the tx pool, woken by the IO driver of the app thread: were the waiting thread that
app thread, nothing could drain it; Zenoh waits out ``wait_before_close`` (5 s), closes the link,
and every liveliness token behind it is deleted. A slow reader fills a router's queue in a burst
(the clock taking the record blocks of 100 followers through a router process on 2 cores:
tests/test_launch_router.py). The tx pool on a thread of its own instead leaves the stall
(measured with that test)."""


def runtime_layout(opts: "RuntimeOptions", *, hub: bool = False) -> str:
    """The ZENOH_RUNTIME a runtime program gets unless the user set one: ``ROUTER_RUNTIME`` for
    a session in router mode or a ``hub`` (the clock, whatever its mode: every agent talks to
    it, and its callbacks must not hold up its keep-alives past the link lease),
    ``ONE_THREAD_RUNTIME`` otherwise."""
    return ROUTER_RUNTIME if hub or opts.mode == "router" else ONE_THREAD_RUNTIME


def prepare_runtime_process(opts: "RuntimeOptions", *, hub: bool = False) -> None:
    """First thing in a runtime program's ``main``, before zenoh or Rerun start threads, because
    both settings are inherited or read once: threads inherit the scheduling policy
    ``opts.sched``, and zenoh reads ``ZENOH_RUNTIME`` when its first session starts (set to
    ``runtime_layout(opts, hub=hub)`` unless the user set it: a value of theirs wins)."""
    apply_sched(opts.sched)
    os.environ.setdefault("ZENOH_RUNTIME", runtime_layout(opts, hub=hub))


def apply_sched(policy: str) -> bool:
    """Put this thread (and the threads it starts later) under ``policy``; False where the OS
    has no such policy (not Linux), which changes nothing else.

    ``batch`` is SCHED_BATCH: same priority and share of the CPU as normal, but a process woken
    by a message does not preempt the one running. Each agent works a fraction of a millisecond
    per wake-up and then blocks, so the woken one waits at most that long, and no agent is
    interrupted mid-step and resumed with its caches cold."""
    want = {"batch": getattr(os, "SCHED_BATCH", None), "normal": getattr(os, "SCHED_OTHER", None)}[policy]
    if want is None or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, want, os.sched_param(0))
    except OSError:
        return False
    return True


class SignalStop:
    """SIGINT and SIGTERM set ``event`` instead of raising in (or killing) the main thread.

    A ``KeyboardInterrupt`` could land anywhere, inside a zenoh call or between two halves of a
    record write; as a flag, the main loop sees it at its next wait and leaves the normal way,
    through ``open_bus``'s ``finally`` (a process that exits with its session open can hang:
    field notes) and the clock's record writes. Use as a context manager in ``main``; the
    previous handlers are restored on exit.
    """

    def __init__(self, event: threading.Event) -> None:
        self.event = event
        self._old: dict[int, object] = {}
        self._also: list[threading.Event] = []

    def also_wake(self, event: threading.Event) -> None:
        """Set ``event`` too on a signal (e.g. the event a main loop waits on)."""
        self._also.append(event)

    def _handler(self, _signum: int, _frame: object) -> None:
        self.event.set()
        for e in self._also:
            e.set()

    def __enter__(self) -> "SignalStop":
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *_exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)  # type: ignore[arg-type]


def quiet_gc() -> None:
    """Once start-up is done: move everything built so far out of the collector's sight and
    collect rarely. A step allocates only short-lived acyclic objects, which reference counting
    frees; the collector would only rescan the long-lived start-up objects, at a step's worth of
    time each pass."""
    import gc

    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 20)
