"""``poscon design SCENARIO [-o design.json] [--keep-given] [--method lp|paper-lmi]``: certified gains.

Per follower: X, U (regulator equations), K1 <= 0 with A + B K1 >= 0 and Schur, K3 >= 0 with
A - K3 C >= 0 and Schur, K2 = U - K1 X >= 0; mu from the graphs (the scenario's, or "auto").
The file is written atomically (a temporary file renamed over the target), and only when every
follower was designed: a follower that cannot be designed exits 1 naming it, the condition and
the number, and leaves any existing file untouched.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from poscon.shared.cli.exits import EXIT_OK

SHOWN = 20
"""Followers listed in the summary; the rest are counted."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="poscon design", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", help="scenario file, or a built-in name")
    p.add_argument("-o", "--output", type=Path, default=Path("design.json"), help="where to write (default design.json)")
    p.add_argument("--keep-given", action="store_true", help="keep the scenario's K1/K3 where it gives them")
    p.add_argument("--method", choices=["lp", "paper-lmi"], default="lp",
                   help="lp: exact LP + bisection (default); paper-lmi: the paper's Algorithm 1 (diagonal Q)")
    return p


def _summary(sc, d) -> str:
    from poscon.shared.theory.tolerances import spectral_radius

    lines = [f"design {sc.name}: method {d.method}, mu = {d.mu:.6g}, {len(d.followers)} followers"]
    shown = sorted(d.followers.items())
    for fid, g in shown[:SHOWN]:
        f = sc.follower(fid)
        r1 = spectral_radius(f.A + f.B @ g.K1)
        r3 = spectral_radius(f.A - g.K3 @ f.C)
        lines.append(f"  follower {fid} ({g.source}): rho(A+BK1) = {r1:.4g}, rho(A-K3C) = {r3:.4g}, "
                     f"K1 = {g.K1.round(4).tolist()}, K3 = {g.K3.round(4).T.tolist()}^T, K2 = {g.K2.round(4).tolist()}")
    if len(shown) > SHOWN:
        lines.append(f"  ... {len(shown) - SHOWN} more")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import poscon
    from poscon.coordinator.commands.progress import ProgressBar

    sc = poscon.load(args.scenario)
    d = poscon.design(sc, method=args.method, keep_given=args.keep_given, out=args.output,
                      progress=ProgressBar(f"design {sc.name}"))
    print(_summary(sc, d))
    print(f"wrote {args.output}")
    return EXIT_OK
