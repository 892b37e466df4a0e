"""What a runtime program (agent or clock) sets up for its own process, explicitly, in ``main``:
its Linux scheduling policy, Zenoh's thread layout, signals and the garbage collector.

None of this happens at import or inside the bus: a library user's process keeps its own policy,
environment and collector unless it calls these.
"""

from __future__ import annotations

import os
import signal
import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from poscon.shared.cli.options import RuntimeOptions

ONE_THREAD_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), "
                      "rx: (handover: app), net: (handover: app))")
"""ZENOH_RUNTIME for runtime processes: every zenoh pool hands its tasks over to one app thread.

Measured on 2 cores (deploy/RUNTIME.md): context switches per step fall ~6x against one worker
per pool, because receiving, routing, our callback and sending all run on that one thread."""


def prepare_runtime_process(opts: "RuntimeOptions") -> None:
    """First thing in a runtime program's ``main``, before zenoh or Rerun start threads (they
    inherit both): the scheduling policy ``opts.sched``, and Zenoh's one-thread layout
    (``ONE_THREAD_RUNTIME``) unless the user set ``ZENOH_RUNTIME`` (zenoh reads it when its first
    session starts)."""
    apply_sched(opts.sched)
    os.environ.setdefault("ZENOH_RUNTIME", ONE_THREAD_RUNTIME)


def apply_sched(policy: str) -> bool:
    """Put this thread (and the threads it starts later) under ``policy``; False where the OS
    has no such policy (not Linux), which changes nothing else. The runtime programs call it
    first thing in ``main`` (``RuntimeOptions.sched``), before zenoh or Rerun start threads;
    ``open_bus`` does not, so a library user's process keeps its policy.

    ``batch`` is SCHED_BATCH: same priority and share of the CPU as normal, but a process woken
    by a message does not preempt the one running. Each agent works ~0.1 ms per wake-up and then
    blocks, so the woken one waits at most that long, and no agent is interrupted mid-step with
    its caches cold on return. Measured at N = 5 on 2 cores, four interleaved sets: medians
    +5 % to +14 % steps/s, involuntary context switches per step 0.18 -> 0.003 (deploy/RUNTIME.md)."""
    want = {"batch": getattr(os, "SCHED_BATCH", None), "normal": getattr(os, "SCHED_OTHER", None)}[policy]
    if want is None or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, want, os.sched_param(0))
    except OSError:
        return False
    return True


class SignalStop:
    """SIGINT and SIGTERM set ``event`` (and ``signum``) instead of killing the main thread mid-call.

    Use as a context manager in ``main``; the previous handlers are restored on exit.
    """

    def __init__(self, event: threading.Event) -> None:
        self.event = event
        self.signum: int | None = None
        self._old: dict[int, object] = {}
        self._also: list[threading.Event] = []

    def also_wake(self, event: threading.Event) -> None:
        """Set ``event`` too on a signal (e.g. the event a main loop waits on)."""
        self._also.append(event)

    def _handler(self, signum: int, _frame: object) -> None:
        self.signum = signum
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
    """Move everything built at start-up out of the collector's sight and collect rarely: a step
    allocates only short-lived acyclic objects, and each collection costs a step's worth of time
    (measured: -13 % CPU per step)."""
    import gc

    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 20)


