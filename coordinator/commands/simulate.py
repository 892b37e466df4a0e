"""``poscon simulate``: the in-process reference run, written as a run directory."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

from poscon._inputs import named_as

FLAGS = {"steps": "--steps", "seed": "--seed", "faults_from": "--faults-from"}
"""API argument -> the flag that sets it, for error messages."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="poscon simulate", description=__doc__)
    p.add_argument("scenario", help="scenario file, or a built-in name (paper, paper-repaired, ...)")
    p.add_argument("--steps", type=int, help="number of steps T (default: the scenario's)")
    p.add_argument("--seed", type=int, help="seed for initial states and random switching (default: the scenario's)")
    p.add_argument("--controller", choices=["state", "output"], help="override the scenario's controller")
    p.add_argument("--design", type=Path, help="use gains from this design.json instead of designing")
    p.add_argument("--faults", type=Path, metavar="PLAN",
                   help="apply this fault plan ([[fault]] tables; default: the scenario's own)")
    p.add_argument("--faults-from", type=Path, metavar="RUN_DIR",
                   help="apply the faults a run recorded (its effective graphs): the run again, bit for bit")
    p.add_argument("--out", type=Path, help="run directory (default: runs/simulate-<name>-<time>)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--json", action="store_true", help="print summary.json instead of the table")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import poscon
    from poscon.coordinator.commands.progress import ProgressBar
    from poscon.shared.record.rundir import default_run_dir

    with named_as(FLAGS):
        sc = poscon.load(args.scenario)
        traj = poscon.simulate(sc, steps=args.steps, seed=args.seed, design=args.design, controller=args.controller,
                               faults=args.faults, faults_from=args.faults_from,
                               out=args.out or default_run_dir("simulate", sc.name), figures=not args.no_figures,
                               progress=ProgressBar(f"simulate {sc.name}"))
    summary = traj.summary()
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    from poscon.shared.record.summary import format_summary
    from poscon.shared.theory.checks import gains_hint

    sc, design = traj.scenario, traj.design
    gains = sorted({g.source for g in design.followers.values()})
    print(f"scenario {sc.name}: {sc.N} followers, {traj.steps} steps, {sc.controller} feedback, "
          f"mu = {design.mu:g}, gains {' + '.join(gains)} "
          f"({', '.join(f'{i}: {g.source}' for i, g in sorted(design.followers.items()))})")
    print(format_summary(summary))
    hint = gains_hint(sc, design)
    if hint:
        print(hint)
    print(f"\nrun record: {traj.run_dir}")
    return 0
