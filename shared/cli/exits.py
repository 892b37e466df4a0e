"""How every poscon program ends: exit codes and error messages, in one place.

0 success; 1 a check failed, a follower cannot be designed, or a run could not complete;
2 invalid input (file, field, agent named in the message); 130 interrupted (Ctrl-C).
No traceback for any ``PosconError``: the message says what is wrong and where.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from contextlib import contextmanager
from typing import Callable, Iterator, Sequence

from poscon.shared.errors import PosconError, ScenarioError

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_INVALID = 2
EXIT_INTERRUPTED = 130


RESEND_S = 0.01
"""How long after Python dropped a KeyboardInterrupt the SIGINT comes again (``remembered_interrupts``)."""


class _Interrupt:
    """Whether a SIGINT reached this process through ``on_sigint`` (``remembered_interrupts``)."""

    seen = False


def on_sigint(_signum: int, _frame: object) -> None:
    """Python's own SIGINT handler (raise KeyboardInterrupt), remembering that it ran."""
    _Interrupt.seen = True
    raise KeyboardInterrupt


@contextmanager
def remembered_interrupts() -> Iterator[None]:
    """Around the ``poscon`` program: Ctrl-C still raises KeyboardInterrupt, and is remembered,
    for two ways it can go astray on its way up, which ``run_main`` then reports as the
    interruption they were (exit 130):

    - a library turns it into another error: numpy's C-extension import does (a Ctrl-C while numpy
      loads becomes "ImportError: Importing the numpy C-extensions failed");
    - Python drops it: raised inside a callback whose errors Python only reports ("Exception
      ignored in ..."; importlib's module-lock callbacks, a ``__del__``), the command would go on.
      Instead of that report, the SIGINT is sent again a moment later, from a thread: were it
      sent from the hook, its KeyboardInterrupt would come inside the hook and be dropped too;
      this way it comes in the command's own code.

    A SIGINT handler set by someone else, or a call off the main thread, is left alone; the
    previous handler and unraisable hook are back on the way out."""
    _Interrupt.seen = False
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    hook = sys.unraisablehook
    pending: list[threading.Timer] = []

    def again(u: "sys.UnraisableHookArgs") -> None:
        if isinstance(u.exc_type, type) and issubclass(u.exc_type, KeyboardInterrupt):
            t = threading.Timer(RESEND_S, os.kill, (os.getpid(), signal.SIGINT))
            t.daemon = True
            pending.append(t)
            t.start()
        else:
            hook(u)

    signal.signal(signal.SIGINT, on_sigint)
    sys.unraisablehook = again
    try:
        yield
    finally:
        for t in pending:  # a command that ended meanwhile is reported by the flag: no SIGINT after it
            t.cancel()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.unraisablehook = hook


def interrupt_taken() -> None:
    """For a command that ends normally on Ctrl-C (``poscon replay`` serving its viewer): the
    KeyboardInterrupt it caught is its own, not an interruption to report."""
    _Interrupt.seen = False


def run_main(main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None, prog: str) -> int:
    """Call ``main(argv)`` and turn poscon's errors into an exit code and a one-line message; an
    interruption is exit 130, also when it came back as another error or not at all
    (``remembered_interrupts``)."""
    try:
        code = int(main(argv) or 0)
    except KeyboardInterrupt:
        return _interrupted(prog)
    except Exception as e:
        if _Interrupt.seen:
            return _interrupted(prog)
        if isinstance(e, ScenarioError):
            print(f"{prog}: error: {e}", file=sys.stderr)
            return EXIT_INVALID
        if isinstance(e, PosconError):  # DesignError, RunError and the rest: a one-line message
            print(f"{prog}: {e}", file=sys.stderr)
            return EXIT_FAILED
        raise
    return _interrupted(prog) if _Interrupt.seen else code


def _interrupted(prog: str) -> int:
    print(f"{prog}: interrupted", file=sys.stderr)
    return EXIT_INTERRUPTED
