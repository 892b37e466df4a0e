"""``poscon`` command line: a table of subcommands, each a module with ``main(argv) -> int``.

Only the chosen subcommand's module is imported, so ``poscon follower`` stays light (no cvxpy,
scipy or rerun) and ``poscon --help`` is instant.
"""

from __future__ import annotations

import importlib
import sys
from typing import Sequence

from poscon.shared.cli.exits import EXIT_INVALID, run_main

COMMANDS: dict[str, tuple[str, str]] = {
    "check": ("poscon.coordinator.commands.check", "check every hypothesis of the paper on a scenario"),
    "design": ("poscon.coordinator.commands.design", "compute certified gains (K1, K2, K3) and mu"),
    "simulate": ("poscon.coordinator.commands.simulate", "in-process reference simulation, writes a run record"),
    "generate": ("poscon.coordinator.commands.generate", "write a random scenario that satisfies every hypothesis"),
    "montecarlo": ("poscon.coordinator.commands.montecarlo", "many seeded runs over the initial-condition range"),
    "reproduce": ("poscon.coordinator.commands.reproduce", "reproduce the paper's Sections 4-5 and write REPORT.md"),
    "run": ("poscon.coordinator.runtime.launcher", "distributed run: clock, leader and followers as processes"),
    "clock": ("poscon.coordinator.runtime.clock", "the clock process of a distributed run"),
    "leader": ("poscon.agents.leader", "the leader process of a distributed run"),
    "follower": ("poscon.agents.follower", "one follower process of a distributed run"),
    "replay": ("poscon.coordinator.viz.replay", "stream a recorded run into Rerun"),
}


def _usage() -> str:
    lines = ["usage: poscon COMMAND [options]   (poscon COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:<11} {desc}" for name, (_, desc) in COMMANDS.items()]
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
    module = importlib.import_module(COMMANDS[name][0])
    return run_main(module.main, rest, f"poscon {name}")


if __name__ == "__main__":
    sys.exit(main())
