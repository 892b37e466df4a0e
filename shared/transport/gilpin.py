"""Keep one Python thread state per zenoh (Rust) thread for the life of the process: the GIL-state pin.

A zenoh thread has no Python thread state of its own. For every sample it delivers to a Python
callback, pyo3's ``PyGILState_Ensure`` creates one (and mmaps a frame stack for it) and
``PyGILState_Release`` destroys it again (munmap, TLB shoot-down). One extra ``PyGILState_Ensure``
per thread, never released, keeps that thread's counter above zero, so its state lives on while
the GIL is still released after every callback (CPython's documented nesting of
``PyGILState_Ensure`` / ``PyGILState_Release``). Measured: -40 % system time per follower step,
+14 % steps/s at N = 5 (deploy/RUNTIME.md, item 5).

It is a process-wide effect, so nothing applies it implicitly: a ``ZenohBus`` uses a pin only when
its options ask for it (``RuntimeOptions.pin_threads``, the runtime programs' ``--pin-threads``,
on by default there, off for a library user's ``open_bus``).

Why it is safe at shutdown: a pinned state belongs to a thread that only ever runs our callbacks.
``ZenohBus.close`` undeclares every subscriber and closes the session before the program returns,
so no callback runs after that; the leaked states are then freed with the interpreter (CPython
clears every thread state of the interpreter at finalization), and a zenoh thread that outlived the
session never enters Python again.
"""

from __future__ import annotations

import ctypes
import threading


class ThreadStatePin:
    """Call at the start of every callback: the first call on a thread pins that thread's state."""

    def __init__(self) -> None:
        self.threads: set[int] = set()
        """Idents of the threads pinned so far."""

    def __call__(self) -> None:
        t = threading.get_ident()
        if t not in self.threads:
            self.threads.add(t)
            ctypes.pythonapi.PyGILState_Ensure()
