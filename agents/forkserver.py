"""``python -m poscon.agents.forkserver [--run-id ID]``: one process that imports what an agent
needs once (poscon's agent, model and transport modules, and with them numpy, msgpack and zenoh's
module) and then forks the agents of a run on request (``poscon run --spawn fork``).

Why: an agent started by ``exec`` spends ~0.25 s of CPU importing before it does anything, and
101 of them on 2 cores are most of the 20 s to step 0 of a run of 100 followers. A forked agent
starts with all of that done, shares those pages with its siblings (copy on write), and only loads
its scenario and opens its Zenoh session. This process never opens a session, so no thread or
runtime of Zenoh's exists to be lost in a fork: each child starts its own, as if exec'd. (Its one
other thread, OpenBLAS's worker, is not copied; OpenBLAS starts a new one in the child when a
product needs it: seen.)

Protocol (the launcher's ``coordinator/runtime/forked.py`` speaks it), one JSON object per line:
requests on stdin ``{"name": "follower 3", "argv": ["follower", ...]}`` (the ``poscon``
command line, as ``poscon COMMAND ...`` takes it); replies on stdout ``{"pid": P}`` for each
request in order (``{"error": "..."}`` when fork failed), and ``{"exit": P, "status": S}`` when
child P ends (``S`` as ``os.waitpid`` gives it), always after its ``pid`` line. End of stdin
(the launcher is done, or dead) ends it: children still running get SIGTERM, then SIGKILL after
``GRACE_S``. It ignores SIGINT and SIGTERM (the launcher's group signals are for the agents, and
this process must outlive them to report their exits); the group's SIGKILL ends it.

A child is what ``poscon follower ...`` or ``poscon leader ...`` would be: stdin and stdout on
/dev/null, stderr this process's, SIGINT and SIGTERM as at this process's start, a parent-death
signal (SIGTERM if this process dies), its process name (``ps -o comm``, ``pgrep``) set to the
agent's name, the exit code of ``main``. ``ps -f`` shows this process's command line for all.
"""

from __future__ import annotations

import ctypes
import json
import os
import selectors
import signal
import sys
import time
from typing import Any

GRACE_S = 3.0
"""Seconds the children left at the end of stdin have between SIGTERM and SIGKILL."""


def preload() -> None:
    """Import what every agent imports (``poscon follower`` and ``poscon leader``), then freeze
    the collector's view of it: a child's collections then never touch (and copy) these pages."""
    import gc

    # numpy, msgpack and zenoh come with these (zenoh's module only: a session would start threads)
    import poscon.agents.follower  # noqa: F401
    import poscon.agents.leader  # noqa: F401
    import poscon.agents.process  # noqa: F401
    import poscon.shared.cli.exits  # noqa: F401
    import poscon.shared.model.gains  # noqa: F401
    import poscon.shared.model.load  # noqa: F401
    import poscon.shared.transport.acl  # noqa: F401
    import poscon.shared.transport.process  # noqa: F401
    import poscon.shared.transport.zenoh_bus  # noqa: F401
    import poscon.shared.wire.codec  # noqa: F401

    gc.collect()
    gc.freeze()


def _send(obj: dict[str, Any]) -> None:
    """One reply line on fd 1, unbuffered: nothing is left in a buffer for a child to inherit."""
    data = (json.dumps(obj) + "\n").encode()
    while data:
        data = data[os.write(1, data):]


def _set_name(name: str) -> None:
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME: ps -o comm, pgrep, top
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # not Linux: the launcher's process group still covers it
        pass


def _child(name: str, argv: list[str], handlers: dict[int, Any], closing: list[int], parent: int) -> None:
    """In the forked child: become ``poscon ARGV``; never returns."""
    code = 1
    try:
        signal.set_wakeup_fd(-1)
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        for fd in closing:
            os.close(fd)
        null = os.open(os.devnull, os.O_RDWR)
        os.dup2(null, 0)
        os.dup2(null, 1)
        os.close(null)
        _set_name(name)
        if os.getppid() != parent:  # this process died between the fork and the death signal
            os._exit(1)
        sys.argv = ["poscon", *argv]
        code = run_command(argv)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:  # noqa: BLE001 -- what `python -m` would print, then its exit code
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code & 0xFF)


def run_command(argv: list[str]) -> int:
    """``poscon follower ...`` or ``poscon leader ...`` as ``poscon.coordinator.cli`` runs them
    (the same exit codes and messages); nothing else is forked."""
    from poscon.agents.process import follower_main, leader_main
    from poscon.shared.cli.exits import EXIT_INVALID, remembered_interrupts, run_main

    mains = {"follower": follower_main, "leader": leader_main}
    if not argv or argv[0] not in mains:
        print(f"poscon fork server: error: forks only {' and '.join(mains)}, not {argv[:1]}", file=sys.stderr)
        return EXIT_INVALID
    with remembered_interrupts():
        return run_main(mains[argv[0]], argv[1:], f"poscon {argv[0]}")


class ForkServer:
    """The loop: requests from stdin, exits of children, in one thread (a fork copies only the
    thread that calls it: with no other Python thread, no lock of ours or Python's can be caught
    held; numpy's idle OpenBLAS worker is not copied, and OpenBLAS starts another in the child)."""

    def __init__(self) -> None:
        self.children: set[int] = set()
        self.handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD)}
        """The dispositions at start (Python's, or SIGINT ignored as inherited): a child's."""
        self.pending = b""
        self.parent = os.getpid()
        r, w = os.pipe()
        os.set_blocking(r, False)
        os.set_blocking(w, False)
        self.wakeup = (r, w)
        self.sel = selectors.DefaultSelector()

    def serve(self) -> int:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGCHLD, lambda *_: None)  # a handler, so that the wakeup fd is written
        signal.set_wakeup_fd(self.wakeup[1])
        self.sel.register(0, selectors.EVENT_READ, "stdin")
        self.sel.register(self.wakeup[0], selectors.EVENT_READ, "child")
        _send({"ready": os.getpid()})
        while True:
            for key, _ in self.sel.select():
                if key.data == "child":
                    self._drain_wakeup()
                    self._reap()
                elif not self._read_requests():
                    self._reap()
                    self._end_children()
                    return 0
            self._reap()  # an exit whose SIGCHLD came while a request was served

    def _drain_wakeup(self) -> None:
        try:
            while os.read(self.wakeup[0], 512):
                pass
        except BlockingIOError:
            pass

    def _read_requests(self) -> bool:
        """Serve every complete request line on stdin; False at its end."""
        data = os.read(0, 65536)
        if not data:
            return False
        self.pending += data
        *lines, self.pending = self.pending.split(b"\n")
        for line in lines:
            if line.strip():
                req = json.loads(line)
                self._fork(str(req["name"]), [str(a) for a in req["argv"]])
        return True

    def _fork(self, name: str, argv: list[str]) -> None:
        closing = [self.sel.fileno(), *self.wakeup]
        try:
            pid = os.fork()
        except OSError as e:
            _send({"error": f"fork failed: {e}"})
            return
        if pid == 0:
            _child(name, argv, self.handlers, closing, self.parent)
        self.children.add(pid)
        _send({"pid": pid})

    def _reap(self) -> None:
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            self.children.discard(pid)
            _send({"exit": pid, "status": status})

    def _end_children(self) -> None:
        """stdin ended: nobody waits for the children any more; end them, bounded."""
        for sig, wait in ((signal.SIGTERM, GRACE_S), (signal.SIGKILL, GRACE_S)):
            for pid in list(self.children):
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            end = time.monotonic() + wait
            while self.children and time.monotonic() < end:
                try:
                    pid, _ = os.waitpid(-1, os.WNOHANG)
                except ChildProcessError:
                    self.children.clear()
                    break
                if pid:
                    self.children.discard(pid)
                else:
                    time.sleep(0.02)
            if not self.children:
                return


def main() -> int:
    """Its arguments (``--run-id ID``, put there by the launcher) are only for ``ps -f`` to show."""
    preload()
    try:
        return ForkServer().serve()
    except BrokenPipeError:  # the launcher is gone: the group's signals end the children
        return 0


if __name__ == "__main__":
    sys.exit(main())
