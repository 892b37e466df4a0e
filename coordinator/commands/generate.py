"""``poscon generate``: write a random admissible scenario (every hypothesis holds by construction)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from poscon._inputs import named_as
from poscon.shared.errors import ScenarioError

FLAGS = {"graphs": "--graphs", "steps": "--steps", "dwell": "--dwell", "seed": "--seed", "sizes": "--sizes"}
"""API argument -> the flag that sets it, for error messages (``followers`` is positional)."""


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="poscon generate", description=__doc__)
    p.add_argument("followers", type=int, help="number of followers N")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sizes", default="1,2,3,4", help="follower state sizes to draw from (default 1,2,3,4)")
    p.add_argument("--graphs", type=int, default=2, help="number of graphs (default 2)")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--dwell", type=int, default=10)
    p.add_argument("--switching", choices=["periodic", "random"], default="periodic")
    p.add_argument("--controller", choices=["state", "output"], default="output")
    p.add_argument("--violate", choices=["nonnegative", "stabilizable", "regulator", "graph", "bidirected", "mu"],
                   help="break this one hypothesis on purpose (for testing checks)")
    p.add_argument("-o", "--output", type=Path, help="TOML file to write (default: standard output)")
    a = p.parse_args(argv)
    try:
        sizes = tuple(int(s) for s in a.sizes.split(","))
    except ValueError:
        raise ScenarioError("--sizes", f"expected comma-separated integers, found {a.sizes!r}") from None
    import poscon

    with named_as(FLAGS):
        sc = poscon.generate(a.followers, seed=a.seed, sizes=sizes, graphs=a.graphs, steps=a.steps, dwell=a.dwell,
                             switching=a.switching, controller=a.controller, violate=a.violate, out=a.output)
    if a.output is None:
        from poscon.shared.model.dump import dumps_scenario

        sys.stdout.write(dumps_scenario(sc))
    else:
        print(f"wrote {a.output}: {sc.N} followers, {len(sc.graphs)} graphs, sizes {sorted({f.n for f in sc.followers})}",
              file=sys.stderr)
    return 0
