"""``poscon check SCENARIO [--json] [--design FILE] [--faults PLAN]``: every hypothesis of the paper, with evidence.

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
    p.add_argument("--faults", type=Path, metavar="PLAN",
                   help="also check this fault plan ([[fault]] tables; default: the scenario's own)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import poscon

    report = poscon.check(args.scenario, args.design, faults=args.faults, method=args.method)
    if args.json:
        json.dump(report.to_dict(), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(report.format_table())
    return EXIT_OK if report.ok else EXIT_FAILED
