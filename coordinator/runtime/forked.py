"""The launcher's side of ``poscon.agents.forkserver`` (``poscon run --spawn fork``): start it,
ask it for agents, and follow them through ``ForkedProcess`` objects that answer what the launcher
asks of a ``subprocess.Popen`` (``pid``, ``poll``, ``wait``, ``returncode``, ``send_signal``).

The agents are the fork server's children, not the launcher's: their exit statuses come from the
fork server's ``{"exit": ...}`` lines, read by one thread here. Should the fork server itself die,
its children get SIGTERM (their parent-death signal), and each one still unreported counts as ended
by that signal once it is gone.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from typing import IO, Callable

from poscon.shared.errors import RunError

READY_TIMEOUT_S = 60.0
"""Seconds the fork server may take to import everything (it is ~0.3 s unloaded)."""


class ForkServerClient:
    """One running fork server and the agents it forked."""

    def __init__(self, spawn: Callable[[list[str]], subprocess.Popen], run_id: str) -> None:
        """``spawn(argv)``: starts the fork server's process (the launcher's ``_popen``, so it is in
        the run's process group) with stdin and stdout as pipes. ``run_id`` goes on its command
        line, where ``ps -f`` shows it for every agent it forks."""
        self.proc = spawn([sys.executable, "-m", "poscon.agents.forkserver", "--run-id", run_id])
        self.cond = threading.Condition()
        self.replies: list[dict] = []
        self.status: dict[int, int] = {}
        self.ended = False
        with selectors.DefaultSelector() as sel:  # bounded: a fork server that hangs is an error too
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            first = self._read_line(self.proc.stdout) if sel.select(timeout=READY_TIMEOUT_S) else None
        if first is None or "ready" not in first:
            self.proc.kill()
            self.proc.wait()
            raise RunError(f"the fork server did not start within {READY_TIMEOUT_S:g} s (its message, if it "
                           "said one, is above); run with --spawn exec", agent="fork server", step=-1)
        self.reader = threading.Thread(target=self._read, name="forkserver-reader", daemon=True)
        self.reader.start()

    @staticmethod
    def _read_line(stream: IO[bytes]) -> dict | None:
        """The next protocol line (None at the end); any other line (a library's log, as Zenoh's
        under RUST_LOG) is passed on to stderr."""
        while raw := stream.readline():
            if raw.startswith(b"{"):
                try:
                    return json.loads(raw)
                except ValueError:
                    pass
            sys.stderr.write(raw.decode(errors="replace"))
        return None

    def _read(self) -> None:
        try:
            while True:
                msg = self._read_line(self.proc.stdout)
                if msg is None:
                    break
                with self.cond:
                    if "exit" in msg:
                        self.status[int(msg["exit"])] = os.waitstatus_to_exitcode(int(msg["status"]))
                    else:
                        self.replies.append(msg)
                    self.cond.notify_all()
        except OSError:
            pass
        with self.cond:
            self.ended = True
            self.cond.notify_all()

    def spawn(self, name: str, argv: list[str]) -> "ForkedProcess":
        """Fork ``poscon ARGV`` as agent ``name``; raises ``RunError`` if the fork server cannot."""
        with self.cond:
            try:
                self.proc.stdin.write((json.dumps({"name": name, "argv": argv}) + "\n").encode())
                self.proc.stdin.flush()
            except (OSError, ValueError):
                raise RunError("the fork server has ended", agent=name, step=-1) from None
            if not self.cond.wait_for(lambda: self.replies or self.ended, timeout=READY_TIMEOUT_S) or not self.replies:
                raise RunError("the fork server did not answer", agent=name, step=-1)
            reply = self.replies.pop(0)
        if "pid" not in reply:
            raise RunError(f"the fork server could not start it: {reply.get('error')}", agent=name, step=-1)
        return ForkedProcess(int(reply["pid"]), self)

    def returncode_of(self, pid: int) -> int | None:
        """Its exit code as the fork server reported it; once the fork server has ended, a child that
        is gone without a report counts as ended by SIGTERM (its parent-death signal)."""
        rc = self.status.get(pid)
        if rc is None and self.ended and not _exists(pid):
            rc = self.status[pid] = -signal.SIGTERM
        return rc

    def close(self, timeout: float = 10.0) -> None:
        """End of stdin: the fork server ends what is left (SIGTERM, then SIGKILL) and exits."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.reader.join(timeout=1.0)


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie of a dead fork server's is reparented and reaped; until then it is gone for us
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except OSError:
        return False


class ForkedProcess:
    """An agent forked by the fork server, seen as the launcher sees a ``subprocess.Popen``."""

    stdout = None

    def __init__(self, pid: int, server: ForkServerClient) -> None:
        self.pid = pid
        self.server = server
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            with self.server.cond:
                self.returncode = self.server.returncode_of(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        with self.server.cond:
            while self.poll() is None:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
                # the fork server's end is noticed by polling: a dead child of its sends no line
                self.server.cond.wait(timeout=0.2 if left is None else min(left, 0.2))
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)
