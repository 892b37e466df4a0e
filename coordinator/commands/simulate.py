"""``poscon simulate``: the in-process reference run, written as a run directory."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

from poscon.shared.errors import ScenarioError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="poscon simulate", description=__doc__)
    p.add_argument("scenario", help="scenario file, or a built-in name (paper, paper-repaired, ...)")
    p.add_argument("--steps", type=int, help="number of steps T (default: the scenario's)")
    p.add_argument("--seed", type=int, help="seed for initial states and random switching (default: the scenario's)")
    p.add_argument("--controller", choices=["state", "output"], help="override the scenario's controller")
    p.add_argument("--design", type=Path, help="use gains from this design.json instead of designing")
    p.add_argument("--out", type=Path, help="run directory (default: runs/simulate-<name>-<time>)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--json", action="store_true", help="print summary.json instead of the table")
    return p


def prepare(scenario: str, controller: str | None = None, design_file: Path | None = None):
    """(scenario, design) as a run uses them: the scenario's given gains where it has them."""
    from poscon.shared.model.gains import read_design
    from poscon.shared.model.load import load_scenario

    sc = load_scenario(scenario)
    if controller:
        sc = sc.with_changes(controller=controller)
    if design_file is not None:
        design = read_design(design_file, sc)
    else:
        from poscon.shared.theory.design import resolve_design

        design = resolve_design(sc)
    return sc, design


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.steps is not None and args.steps < 1:
        raise ScenarioError("--steps", f"must be >= 1, found {args.steps}")
    if args.seed is not None and args.seed < 0:
        raise ScenarioError("--seed", f"must be >= 0, found {args.seed}")
    sc, design = prepare(args.scenario, args.controller, args.design)

    from poscon.coordinator.commands.progress import ProgressBar
    from poscon.shared.record.rundir import default_run_dir, write_run_dir
    from poscon.shared.record.summary import format_summary
    from poscon.shared.sim.simulator import simulate

    out = args.out or default_run_dir("simulate", sc.name)
    traj = simulate(sc, design, steps=args.steps, seed=args.seed, progress=ProgressBar(f"simulate {sc.name}"))
    gains = sorted({g.source for g in design.followers.values()})
    summary = write_run_dir(out, sc, design, traj, seed=args.seed,
                            extra_summary={"kind": "simulate", "seed": sc.seed if args.seed is None else args.seed})
    if not args.no_figures:
        from poscon.coordinator.viz.figures import write_figures

        write_figures(traj, out / "figures", title=sc.name)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"scenario {sc.name}: {sc.N} followers, {traj.steps} steps, {sc.controller} feedback, "
              f"mu = {design.mu:g}, gains {' + '.join(gains)} "
              f"({', '.join(f'{i}: {g.source}' for i, g in sorted(design.followers.items()))})")
        print(format_summary(summary))
        print(f"\nrun record: {out}")
    return 0
