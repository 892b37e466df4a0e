"""Keep one Python thread state per zenoh (Rust) thread for the life of the process: the GIL-state pin.

Why: a zenoh thread has no Python thread state of its own. For every sample it delivers to a
Python callback, pyo3's ``PyGILState_Ensure`` creates one (with a fresh frame stack: mmap) and
``PyGILState_Release`` destroys it again (munmap, TLB shoot-down), which shows up as system time
on every step (deploy/RUNTIME.md, Performance, item 5). One extra ``PyGILState_Ensure`` per
thread, never released, keeps that thread's nesting counter above zero, so its state lives on
while the GIL is still released after every callback (CPython's documented nesting of
``PyGILState_Ensure`` / ``PyGILState_Release``).

It is a process-wide effect, so nothing applies it implicitly: a ``ZenohBus`` has a pin only when
its options ask for it (``RuntimeOptions.pin_threads``: the runtime programs' ``--pin-threads``,
on by default there; off for a library user's ``open_bus``).

Why it is safe at shutdown (tests/test_transport.py checks each step on a real session):

1. No callback runs after ``ZenohBus.close``: undeclaring a subscriber does not wait for a
   callback already running, but closing the session does (up to Zenoh's close timeout, 10 s;
   our callbacks never block), and no subscriber is left to start another. ``open_bus`` closes
   in ``finally``, also on SIGINT/SIGTERM (``process.SignalStop``).
2. The zenoh threads outlive the session (Zenoh's runtime is process-wide) but, with nothing of
   ours declared, never enter Python again: nothing touches their pinned states.
3. A pinned state is one of the interpreter's thread states. When the interpreter finalizes,
   ``Py_FinalizeEx`` clears and frees the states of every thread but its own, whatever those
   threads are doing (``_PyThreadState_DeleteExcept``: the way daemon threads' states go), so the
   pinned states go with the interpreter; afterwards only the parked zenoh threads hold stale
   pointers to them, which they never use (2.).
"""

from __future__ import annotations

import ctypes
import threading


class ThreadStatePin:
    """Call at the start of every callback: the first call on a thread pins that thread's state."""

    def __init__(self) -> None:
        self.threads: set[int] = set()
        """``threading.get_ident()`` of the threads pinned so far."""

    def __call__(self) -> None:
        t = threading.get_ident()
        if t not in self.threads:
            self.threads.add(t)
            ctypes.pythonapi.PyGILState_Ensure()
