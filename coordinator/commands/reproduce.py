"""``poscon reproduce paper``: every claim of the paper's Sections 4-5 beside what poscon measures.

One command: check the scenario, audit the published gains, simulate both controllers with the
published gains, Monte Carlo over initial conditions, simulate ``paper-repaired`` for contrast,
and write ``REPORT.md`` with the figures. Each claim gets a verdict computed from the numbers
(never typed in by hand): ``holds``, ``fails``, ``reproduced``, ``not reproduced``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from poscon._inputs import named_as


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="poscon reproduce", description=__doc__.split("\n\n")[0])
    p.add_argument("what", help="what to reproduce: paper")
    p.add_argument("--out", type=Path, help="output directory (default: runs/reproduce-paper-<time>)")
    p.add_argument("--runs", type=int, default=200, help="Monte Carlo runs (default 200)")
    args = p.parse_args(argv)
    import poscon
    from poscon.coordinator.commands.progress import ProgressBar

    with named_as({"runs": "--runs"}):
        r = poscon.reproduce(args.what, out=args.out, runs=args.runs, echo=print, progress=ProgressBar("montecarlo"))
    width = max(len(c.claim) for c in r.claims)
    print("\nclaims:")
    for c in r.claims:
        print(f"  {c.claim:<{width}}  {c.verdict}")
    print(f"\nreport: {r.report}")
    return 0
