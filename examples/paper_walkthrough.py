"""The paper's example from Python, start to finish: what fails, the repair, design, simulation,
figures, and what the step size mu changes.

    python examples/paper_walkthrough.py [OUT_DIR] [--steps T]

Writes PNG figures into OUT_DIR (default ``walkthrough``) and prints what it finds. Only
``import poscon`` names are used: README "Python API" lists them.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

import poscon

MUS = (0.05, 0.165, 0.3, 0.45, 0.7)
"""Step sizes compared on the repaired example: below, at and beyond the paper's bound 1/(N+1) = 1/6,
the exact nonnegativity bound 1/3 and the convergence bound (``poscon check`` prints all three)."""


def show_what_fails(paper: poscon.Scenario) -> None:
    """The published example: which hypotheses fail, why no design exists, what a run does."""
    report = poscon.check(paper)
    print(f"paper: {len(report.failed())} of {len(report)} checks fail")
    for c in report.failed():
        who = f" follower {c.agent}" if c.agent else ""
        print(f"  {c.id}{who}: {c.detail[:90]}")
    try:
        poscon.design(paper)
    except poscon.DesignError as e:  # names the follower, the condition and the number
        print(f"no certified design: {e}")
    traj = poscon.simulate(paper)  # with the published gains, as the paper ran it
    negative = {i: float(x.min()) for i, x in traj.x.items() if x.min() < 0}
    print(f"published gains, {traj.steps} steps: negative states in followers "
          + ", ".join(f"{i} (min {v:.3g})" for i, v in negative.items()))


def repair(steps: int, out: Path) -> poscon.Scenario:
    """The repaired example: every hypothesis holds, the design is certified, the run behaves."""
    sc = poscon.load("paper-repaired")
    report = poscon.check(sc)
    print(f"\npaper-repaired: {'every check passes' if report.ok else repr(report)}")
    design = poscon.design(sc)
    print(f"certified design: mu = {design.mu:g}, followers {sorted(design.followers)}")
    traj = poscon.simulate(sc, design=design, steps=steps)
    s = traj.summary()
    print(f"{steps} steps: positivity {'ok' if s['positivity_ok'] else 'VIOLATED'}, "
          f"max |e_i(T)| = {s['max_final_abs_error']:.3g}, converged: {s['converged']}")
    print(f"follower 2 at T: x = {np.round(traj.x[2][-1], 4)}, e = {traj.e[2][-1]:.2e}")
    for name, fig in traj.plot().items():
        fig.savefig(out / f"repaired_{name}.png", dpi=80)
    return sc


def compare_mu(sc: poscon.Scenario, steps: int, out: Path) -> None:
    """One what-if per mu (``Scenario.replace``): its checks, and what the observer does."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    print(f"\n{'mu':>6} {'checks':>8} {'min w':>10} {'max ||w~(T)||':>14}")
    for mu in MUS:
        variant = sc.replace(mu=mu)
        report = poscon.check(variant)
        traj = poscon.simulate(variant, steps=steps)  # gains designed again, mu the variant's
        err = np.max([np.linalg.norm(traj.x0 - w, axis=1) for w in traj.w.values()], axis=0)
        min_w = min(float(w.min()) for w in traj.w.values())
        failing = sorted({c.id for c in report.failed()})
        print(f"{mu:>6g} {'ok' if report.ok else 'FAIL':>8} {min_w:>10.3g} {err[-1]:>14.3g}  {' '.join(failing)}")
        ax.semilogy(traj.k, np.maximum(err, 1e-300), label=f"mu = {mu:g}")
    ax.set(xlabel="step k", ylabel="max_i ||x0 - w_i||", title="paper-repaired: observer error against mu",
           ylim=(1e-16, 1e6))  # a diverging mu leaves the plot instead of flattening the others
    ax.legend(fontsize=8)
    fig.savefig(out / "mu_comparison.png", dpi=80)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", nargs="?", type=Path, default=Path("walkthrough"), help="folder for the PNG figures")
    p.add_argument("--steps", type=int, default=600, help="steps of the repaired runs (default 600)")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    show_what_fails(poscon.load("paper"))
    repaired = repair(args.steps, args.out)
    compare_mu(repaired, args.steps, args.out)
    print(f"\nfigures in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
