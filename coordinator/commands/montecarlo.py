"""``poscon montecarlo``: R seeded runs over the initial-condition range, on every core.

Run r draws its initial states with seed S + r (``model.seeded.initial_states``); the switching signal
is the scenario's own for every run (resolved once), so runs differ only in x0(0) and x_i(0).
Per follower: the fraction of runs in which a state entry went negative, the worst minimum over
all runs, and quantiles of the convergence step (first step from which |e_i| stays within the
summary's tolerance; runs that never settle are counted apart). Writes ``montecarlo.json`` and
``montecarlo.png``.
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from poscon.shared import atomic
from poscon.shared.errors import ScenarioError

QUANTILES = (0.5, 0.9, 0.99, 1.0)


def _chunk(args: tuple[str, dict, list[int], int]) -> list[dict[str, Any]]:
    """Worker: simulate a list of seeds; returns one small record per run (no arrays)."""
    scenario_text, design_dict, seeds, steps = args
    from poscon.shared.model.gains import design_from_dict
    from poscon.shared.record.summary import summarize
    from poscon.shared.model.load import loads_scenario
    from poscon.shared.sim.simulator import simulate

    sc = loads_scenario(scenario_text, "montecarlo")
    design = design_from_dict(design_dict, sc)
    out = []
    for s in seeds:
        summ = summarize(simulate(sc, design, steps=steps, seed=s))
        out.append({"seed": s, "followers": {fid: {"min_state": f["min_state"], "negative": f["first_negative_step"]
                                                   is not None, "convergence_step": f["convergence_step"]}
                                             for fid, f in summ["followers"].items()}})
    return out


def montecarlo(sc, design, runs: int, seed: int, steps: int | None = None, workers: int | None = None,
               progress=None) -> dict[str, Any]:
    """Run the Monte Carlo study and aggregate it (the ``montecarlo.json`` content)."""
    from poscon.shared.model.gains import design_to_dict
    from poscon.shared.model.dump import dumps_scenario
    from poscon.shared.model.scenario import Switching
    from poscon.shared.model.seeded import switching_signal

    T = sc.steps if steps is None else steps
    sig = switching_signal(sc, T)
    fixed = replace(sc, switching=Switching(kind="sequence", dwell=1, order=tuple(sc.graphs[p].name for p in sig)))
    text = dumps_scenario(fixed, steps=T)
    seeds = [seed + r for r in range(runs)]
    workers = workers or min(os.cpu_count() or 1, max(1, runs // 4))
    size = max(1, min(64, runs // (4 * workers) or 1))
    jobs = [(text, design_to_dict(design), seeds[i:i + size], T) for i in range(0, runs, size)]
    results: list[dict[str, Any]] = []
    if workers == 1:
        for j in jobs:
            results += _chunk(j)
            if progress:
                progress(len(results), runs)
    else:
        # spawn, not fork: nothing of the parent's state (or a future session) is inherited
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
            for part in ex.map(_chunk, jobs):
                results += part
                if progress:
                    progress(len(results), runs)
    per: dict[str, Any] = {}
    for f in sc.followers:
        key = str(f.id)
        mins = np.array([r["followers"][key]["min_state"] for r in results], dtype=float)
        neg = np.array([r["followers"][key]["negative"] for r in results])
        conv = np.array([r["followers"][key]["convergence_step"] for r in results], dtype=object)
        settled = np.array([c for c in conv if c is not None], dtype=float)
        per[key] = {
            "negative_fraction": float(neg.mean()),
            "negative_runs": int(neg.sum()),
            "worst_min_state": float(mins.min()),
            "worst_seed": int(results[int(mins.argmin())]["seed"]),
            "convergence_step_quantiles": {str(q): (float(np.quantile(settled, q)) if settled.size else None)
                                           for q in QUANTILES},
            "not_settled_runs": int(sum(c is None for c in conv)),
        }
    any_neg = np.array([any(f["negative"] for f in r["followers"].values()) for r in results])
    return {"scenario": sc.name, "runs": runs, "seed": seed, "steps": T, "controller": sc.controller,
            "mu": design.mu, "initial_range": list(sc.initial_range),
            "any_negative_fraction": float(any_neg.mean()), "followers": per,
            "min_state_per_run": [min(f["min_state"] for f in r["followers"].values()) for r in results]}


def write_histogram(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    v = np.array(result["min_state_per_run"])
    ax.hist(v, bins=40, color="tab:blue")
    ax.axvline(0, color="red", lw=1.2, label="0")
    ax.set(xlabel="smallest follower state entry over the run", ylabel="runs",
           title=f"{result['scenario']}: {result['runs']} runs, "
                 f"{100 * result['any_negative_fraction']:.1f}% with a negative state")
    ax.legend()
    fig.tight_layout()
    with atomic.atomic_target(path) as tmp:  # the temporary keeps ".png": matplotlib picks the format by it
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def format_result(r: dict[str, Any]) -> str:
    lines = [f"{r['scenario']}: {r['runs']} runs (seeds {r['seed']}..{r['seed'] + r['runs'] - 1}), "
             f"{r['steps']} steps, {r['controller']} feedback, mu = {r['mu']:g}",
             f"{'follower':>8} {'neg. runs':>10} {'worst min x':>12} {'conv. p50':>10} {'p90':>7} {'max':>7} {'unsettled':>9}"]
    for fid, f in r["followers"].items():
        q = f["convergence_step_quantiles"]
        fmt = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
        lines.append(f"{fid:>8} {100 * f['negative_fraction']:>9.1f}% {f['worst_min_state']:>12.4g} "
                     f"{fmt(q['0.5']):>10} {fmt(q['0.9']):>7} {fmt(q['1.0']):>7} {f['not_settled_runs']:>9}")
    lines.append(f"runs with any negative follower state: {100 * r['any_negative_fraction']:.1f}%")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="poscon montecarlo", description=__doc__.split("\n\n")[0])
    p.add_argument("scenario")
    p.add_argument("--runs", type=int, required=True, help="number of runs R")
    p.add_argument("--seed", type=int, default=0, help="first seed S (run r uses S + r)")
    p.add_argument("--steps", type=int, help="steps per run (default: the scenario's)")
    p.add_argument("--controller", choices=["state", "output"])
    p.add_argument("--workers", type=int, help="processes (default: every core)")
    p.add_argument("--out", type=Path, help="output directory (default: runs/montecarlo-<name>-<time>)")
    p.add_argument("--json", action="store_true", help="print the JSON instead of the table")
    args = p.parse_args(argv)
    if args.runs < 1:
        raise ScenarioError("--runs", f"must be >= 1, found {args.runs}")
    if args.seed < 0:
        raise ScenarioError("--seed", f"must be >= 0, found {args.seed}")
    from poscon.coordinator.commands.progress import ProgressBar
    from poscon.coordinator.commands.simulate import prepare
    from poscon.shared.record.rundir import default_run_dir

    sc, design = prepare(args.scenario, args.controller)
    out = args.out or default_run_dir("montecarlo", sc.name)
    result = montecarlo(sc, design, args.runs, args.seed, args.steps, args.workers,
                        progress=ProgressBar(f"montecarlo {sc.name}"))
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_json(out / "montecarlo.json", result)
    write_histogram(result, out / "montecarlo.png")
    print(json.dumps(result, indent=2) if args.json else format_result(result))
    print(f"\nwritten: {out / 'montecarlo.json'}, {out / 'montecarlo.png'}")
    return 0
