"""How every poscon program ends: exit codes and error messages, in one place.

0 success; 1 a check failed, a follower cannot be designed, or a run could not complete;
2 invalid input (file, field, agent named in the message); 130 interrupted (Ctrl-C).
No traceback for any ``PosconError``: the message says what is wrong and where.
"""

from __future__ import annotations

import sys
from typing import Callable, Sequence

from poscon.shared.errors import DesignError, PosconError, RunError, ScenarioError

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_INVALID = 2
EXIT_INTERRUPTED = 130


def run_main(main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None, prog: str) -> int:
    """Call ``main(argv)`` and turn poscon's errors into an exit code and a one-line message."""
    try:
        return int(main(argv) or 0)
    except ScenarioError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return EXIT_INVALID
    except (DesignError, RunError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return EXIT_FAILED
    except PosconError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
