"""``poscon montecarlo``: R seeded runs over the initial-condition range, on every core or a Dask cluster.

Run r draws its initial states with seed S + r; the switching signal is the scenario's own for
every run, so runs differ only in x0(0) and x_i(0) (``poscon.montecarlo``). Per follower: the
fraction of runs in which a state entry went negative, the worst minimum over all runs, and
quantiles of the convergence step. Writes ``montecarlo.json`` and ``montecarlo.png``.

``--sweep NAME=start:stop:step`` (or ``NAME=v1,v2,...``) varies one field of the fault plan (``p``
of every bernoulli fault, ...: ``poscon._sweep``) and runs the R seeds at every value: the table per
value, ``montecarlo.json`` with a ``"sweep"`` object and ``montecarlo-sweep.png``.

``--executor dask://HOST:PORT`` runs the runs on the workers of a Dask scheduler (``dask://local``:
a Dask cluster of ``--workers`` processes started here), with the local result exactly
(``poscon._executor``; ``pip install 'poscon[cluster]'``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

from poscon._inputs import named_as

FLAGS = {"runs": "--runs", "seed": "--seed", "steps": "--steps", "workers": "--workers", "sweep": "--sweep",
         "executor": "--executor"}
"""API argument -> the flag that sets it, for error messages."""


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="poscon montecarlo", description=__doc__.split("\n\n")[0])
    p.add_argument("scenario")
    p.add_argument("--runs", type=int, required=True, help="number of runs R")
    p.add_argument("--seed", type=int, default=0, help="first seed S (run r uses S + r)")
    p.add_argument("--steps", type=int, help="steps per run (default: the scenario's)")
    p.add_argument("--controller", choices=["state", "output"])
    p.add_argument("--faults", type=Path, metavar="PLAN",
                   help="apply this fault plan, drawn again for every run (default: the scenario's own)")
    p.add_argument("--sweep", metavar="NAME=VALUES",
                   help="vary one field of the fault plan over start:stop:step (stop included) or v1,v2,...: "
                        "p (bernoulli), p_enter, p_exit, loss, loss_good (gilbert), d (delay), in every fault "
                        "that has it (NAME#N: fault #N only); R runs per value")
    p.add_argument("--workers", type=int, help="processes (default: every core)")
    p.add_argument("--executor", metavar="URL",
                   help="where the runs go: local (default: --workers processes here), dask://HOST:PORT (the "
                        "workers of that Dask scheduler) or dask://local (a Dask cluster of --workers processes "
                        "started here); Dask: pip install 'poscon[cluster]'")
    p.add_argument("--out", type=Path, help="output directory (default: runs/montecarlo-<name>-<time>)")
    p.add_argument("--json", action="store_true", help="print the JSON instead of the table")
    args = p.parse_args(argv)
    import poscon
    from poscon import _sweep
    from poscon.coordinator.commands.progress import ProgressBar
    from poscon.shared.record.rundir import default_run_dir

    with named_as(FLAGS):
        sc = poscon.load(args.scenario)
        out = args.out or default_run_dir("montecarlo", sc.name)
        with ProgressBar(f"montecarlo {sc.name}") as bar:  # ends its line on an error too
            result = poscon.montecarlo(sc, args.runs, seed=args.seed, steps=args.steps, controller=args.controller,
                                       faults=args.faults, sweep=args.sweep, workers=args.workers,
                                       executor=args.executor, out=out, progress=bar)
    print(json.dumps(result.to_dict(), indent=2) if args.json else str(result))
    figure = _sweep.FIGURE if result.sweep is not None else "montecarlo.png"
    print(f"\nwritten: {out / 'montecarlo.json'}, {out / figure}")
    return 0
