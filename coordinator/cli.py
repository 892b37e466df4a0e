"""``poscon`` command line: a table of subcommands, each a function ``main(argv) -> int`` of a module.

Only the chosen subcommand's module is imported, so ``poscon follower`` stays light (no cvxpy,
scipy or rerun) and ``poscon --help`` is instant.
"""

from __future__ import annotations

import importlib
import sys
from typing import Sequence

from poscon.shared.cli.exits import EXIT_INVALID, remembered_interrupts, run_main

COMMANDS: dict[str, tuple[str, str, str]] = {
    "check": ("poscon.coordinator.commands.check", "main", "check every hypothesis of the paper on a scenario"),
    "design": ("poscon.coordinator.commands.design", "main", "compute certified gains (K1, K2, K3) and mu"),
    "simulate": ("poscon.coordinator.commands.simulate", "main", "in-process reference simulation, writes a run record"),
    "generate": ("poscon.coordinator.commands.generate", "main", "write a random scenario that satisfies every hypothesis"),
    "montecarlo": ("poscon.coordinator.commands.montecarlo", "main", "many seeded runs over the initial-condition range"),
    "reproduce": ("poscon.coordinator.commands.reproduce", "main", "reproduce the paper's Sections 4-5 and write REPORT.md"),
    "run": ("poscon.coordinator.runtime.launcher", "main", "distributed run: clock, leader and followers as processes"),
    "clock": ("poscon.coordinator.runtime.clock_process", "main", "the clock process of a distributed run"),
    "leader": ("poscon.agents.process", "leader_main", "the leader process of a distributed run"),
    "follower": ("poscon.agents.process", "follower_main", "one follower process of a distributed run"),
    "replay": ("poscon.coordinator.viz.replay", "main", "stream a recorded run into Rerun"),
    "launch": ("poscon.coordinator.commands.launch", "main", "a distributed run placed over several hosts (PLACEMENT.toml)"),
    "certs": ("poscon.coordinator.commands.certs", "main", "certificates of a --secure run (CA and one per process)"),
}
"""name -> (module, its ``main(argv) -> int`` function, one-line description)."""


def _usage() -> str:
    lines = ["usage: poscon COMMAND [options]   (poscon COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:<11} {desc}" for name, (_, _, desc) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0 if args else EXIT_INVALID
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"poscon: error: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return EXIT_INVALID
    module, function, _ = COMMANDS[name]

    def command(argv: Sequence[str] | None) -> int:  # imported in here: a Ctrl-C meanwhile is exit 130 too
        return getattr(importlib.import_module(module), function)(argv)

    with remembered_interrupts():
        return run_main(command, rest, f"poscon {name}")


if __name__ == "__main__":
    sys.exit(main())
