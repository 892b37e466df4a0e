"""``poscon launch PLACEMENT.toml [--out DIR] [--run-id ID] [--check] [--quiet] [--rerun ...]``:
one distributed run over the hosts of a placement file (format: deploy/README.md).

``--check`` validates the file and probes every host (its command prefix, its address, poscon
there), prints where each process would run, and starts nothing. Exit codes as ``poscon run``:
0 done, 1 the run failed, 2 a bad placement (nothing started), 130 interrupted.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Sequence

from poscon.coordinator.viz.options import add_rerun_args, options_from_args, rerun_argv
from poscon.shared.cli.exits import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID, EXIT_OK


def launch_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="poscon launch", description="Run a scenario distributed over the hosts "
                                "of a placement file: each process on its host, started through the host's "
                                "command prefix (ssh, ip netns exec, or nothing for this machine).")
    p.add_argument("placement", type=Path, help="placement file (TOML; see deploy/placement-example.toml)")
    p.add_argument("--out", type=Path, default=None,
                   help="run directory on this machine (default: the file's `out`, else runs/<scenario>-<run id>)")
    p.add_argument("--run-id", default=None, help="run id (default: the file's, else a fresh unique one)")
    p.add_argument("--check", action="store_true", help="validate the file and probe the hosts; start nothing")
    p.add_argument("--quiet", action="store_true", help="no progress, only the summary")
    add_rerun_args(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    t0 = time.time()
    args = launch_parser().parse_args(argv)
    from poscon.coordinator.launch.launch import PlacedLaunch, describe, finish, plan_placement, probe_hosts, stage_inputs
    from poscon.coordinator.launch.placement import load_placement
    from poscon.coordinator.runtime.launcher import drive, print_summary

    pl = load_placement(args.placement)
    plan, where = plan_placement(pl, out=args.out, run_id=args.run_id, rerun_argv=tuple(rerun_argv(args)),
                                 quiet=args.quiet)
    options_from_args(args, plan.out)  # the --rerun flags are the clock's: checked here first
    probe_hosts(pl, where)
    print(describe(plan, pl, where), flush=True)
    if args.check:
        return EXIT_OK
    launch = PlacedLaunch(plan, pl, where, stage_inputs(pl, plan))
    launch.t0 = t0
    rc = finish(launch, drive(launch))
    print_summary(plan, t0, rc)
    return rc if rc in (EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID) else EXIT_FAILED
