"""``poscon generate``: write a random admissible scenario (every hypothesis holds by construction)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from poscon.shared import atomic
from poscon.shared.errors import ScenarioError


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
    for name in ("followers", "graphs", "steps", "dwell"):
        if getattr(a, name) < 1:
            raise ScenarioError(f"--{name}" if name != "followers" else "followers", "must be >= 1")
    if a.seed < 0:
        raise ScenarioError("--seed", "must be >= 0")
    try:
        sizes = tuple(int(s) for s in a.sizes.split(","))
    except ValueError:
        raise ScenarioError("--sizes", f"expected comma-separated integers, found {a.sizes!r}") from None
    if not sizes or min(sizes) < 1 or max(sizes) > 20:
        raise ScenarioError("--sizes", "each size must be between 1 and 20")
    from poscon.shared.theory.generate import generate_scenario
    from poscon.shared.model.dump import dumps_scenario

    sc = generate_scenario(a.followers, seed=a.seed, sizes=sizes, n_graphs=a.graphs, steps=a.steps,
                           dwell=a.dwell, controller=a.controller, switching=a.switching, violate=a.violate)
    text = dumps_scenario(sc)
    if a.output is None:
        sys.stdout.write(text)
    else:
        atomic.write_text(a.output, text)
        print(f"wrote {a.output}: {sc.N} followers, {len(sc.graphs)} graphs, sizes {sorted({f.n for f in sc.followers})}",
              file=sys.stderr)
    return 0
