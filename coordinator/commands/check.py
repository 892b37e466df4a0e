"""``poscon check SCENARIO [--json] [--design FILE]``: every hypothesis of the paper, with evidence.

Exit code 0 when every required check passes, 1 when any fails, 2 for invalid input.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

from poscon.shared.cli.exits import EXIT_FAILED, EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="poscon check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", help="scenario file, or a built-in name (paper, paper-copositive, paper-repaired)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--design", type=Path, help="audit the gains and mu of this design.json instead")
    p.add_argument("--method", choices=["lp", "paper-lmi"], default="lp",
                   help="how gains missing from the scenario are designed for the audit (default lp)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from poscon.shared.theory.checks import run_checks
    from poscon.shared.model.gains import read_design
    from poscon.shared.model.load import load_scenario

    sc = load_scenario(args.scenario)
    design = read_design(args.design, sc) if args.design is not None else None
    report = run_checks(sc, design, design_source=f"design file {args.design}" if args.design else "",
                        method=args.method)
    if args.json:
        json.dump(report.to_json(), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(report.format_table())
    return EXIT_OK if report.ok else EXIT_FAILED
