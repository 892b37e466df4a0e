"""Ctrl-C is exit 130 whatever shape it takes on its way up (``shared/cli/exits.py``).

Each case runs in a fresh interpreter: a real SIGINT, sent by the process to itself, reaches
the handler ``remembered_interrupts`` installs, as it would from a terminal.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

PRELUDE = """
import os, signal, sys
from poscon.shared.cli.exits import interrupt_taken, remembered_interrupts, run_main

def ctrl_c():
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(10**7):  # the handler runs at the next bytecode boundary: here
        pass
    raise SystemExit("the SIGINT never arrived")

def as_poscon(main):  # run main as the poscon program runs a command, exit with its code
    with remembered_interrupts():
        sys.exit(run_main(main, [], "poscon x"))
"""


def run(body: str) -> subprocess.CompletedProcess:
    code = PRELUDE + textwrap.dedent(body)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)


def test_a_ctrl_c_that_a_library_turned_into_another_error_is_exit_130():
    # what numpy's C-extension import does with a KeyboardInterrupt that arrives while it loads
    p = run("""
    def main(argv):
        try:
            ctrl_c()
        except KeyboardInterrupt:
            raise ImportError("Importing the numpy C-extensions failed") from None
    as_poscon(main)
    """)
    assert p.returncode == 130, p.stderr
    assert p.stderr.strip() == "poscon x: interrupted"


def test_a_ctrl_c_that_python_dropped_in_a_callback_still_stops_the_command():
    # a KeyboardInterrupt raised inside __del__ is only reported ("Exception ignored in ..."), and
    # the command would go on to its end: it must stop at its next bytecode instead
    p = run("""
    class Dropping:
        def __del__(self):
            ctrl_c()
    def main(argv):
        Dropping()
        for _ in range(10**7):
            pass
        print("went on")
        return 0
    as_poscon(main)
    """)
    assert p.returncode == 130, p.stderr
    assert p.stdout == ""
    assert p.stderr.strip() == "poscon x: interrupted"


def test_a_command_that_ends_on_ctrl_c_keeps_its_own_exit_code():
    p = run("""
    def main(argv):
        try:
            ctrl_c()
        except KeyboardInterrupt:
            interrupt_taken()  # poscon replay serving its viewer: Ctrl-C is how it stops
        return 0
    as_poscon(main)
    """)
    assert (p.returncode, p.stderr) == (0, "")


def test_without_a_ctrl_c_errors_keep_their_codes_and_the_handler_is_restored():
    p = run("""
    from poscon.shared.errors import RunError, ScenarioError
    with remembered_interrupts():
        assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler
        codes = [run_main(lambda argv: (_ for _ in ()).throw(e), [], "poscon x")
                 for e in (ScenarioError("f.toml: steps", "must be >= 1"), RunError("stalled"))]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    try:
        with remembered_interrupts():
            run_main(lambda argv: 1 / 0, [], "poscon x")
    except ZeroDivisionError:
        codes.append("raised")
    print(codes)
    """)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[2, 1, 'raised']"
    assert "poscon x: error: f.toml: steps: must be >= 1" in p.stderr and "poscon x: stalled" in p.stderr


@pytest.mark.parametrize("where", ["import", "main"])
def test_poscon_interrupted_while_its_command_loads_or_runs_is_exit_130(tmp_path, where):
    # the subcommand's module is imported inside run_main: a Ctrl-C while it loads is 130 too
    mod = tmp_path / "slow_command.py"
    mod.write_text(PRELUDE + ("ctrl_c()\n" if where == "import" else "") + "def main(argv):\n    ctrl_c()\n")
    p = run(f"""
    sys.path.insert(0, {str(tmp_path)!r})
    from poscon.coordinator import cli
    cli.COMMANDS["slow"] = ("slow_command", "main", "a command that is interrupted")
    sys.exit(cli.main(["slow"]))
    """)
    assert p.returncode == 130, p.stderr
    assert p.stderr.strip() == "poscon slow: interrupted"
