"""``poscon.simulate``: the in-process reference run, and its run directory."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, ContextManager

from poscon import _faults, _inputs
from poscon._trajectory import Trajectory

if TYPE_CHECKING:
    from poscon.coordinator.viz.figure_worker import FigureWorker
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario

Progress = Callable[[int, int], None]
"""``progress(done, total)``, called about every T/100 steps."""


def simulate(scenario: "Scenario | str | Path", *, steps: int | None = None, seed: int | None = None,
             design: "Design | str | Path | None" = None, controller: str | None = None, faults: Any = None,
             faults_from: "str | Path | None" = None, out: "str | Path | None" = None, figures: bool = True,
             progress: Progress | None = None) -> Trajectory:
    """Run the closed loop of the paper in this process and record every signal.

    steps, seed: default the scenario's. design: a Design or a design.json path; default the
    scenario's given gains where it has them and designed ones elsewhere (best effort for a
    follower that cannot be designed, so that the run shows what happens). controller: "state"
    or "output" instead of the scenario's. faults: a fault plan (or its TOML path; default the
    scenario's ``[[fault]]`` tables); faults_from: replay the faults a run directory recorded.
    out: also write the run directory there (trajectory.npz, design.json, scenario.toml,
    summary.json and, with ``figures``, figures/*.png). The same inputs give the same arrays,
    bit for bit, as ``poscon simulate`` and as ``poscon.run``."""
    _inputs.at_least("steps", steps, 1)
    _inputs.at_least("seed", seed, 0)
    sc = _inputs.with_controller(_inputs.scenario(scenario), controller)
    d = _inputs.run_design(design, sc)
    with _figure_worker(out is not None and figures) as worker:  # matplotlib loads beside the loop
        from poscon.shared.model.seeded import switching_signal
        from poscon.shared.sim.simulator import simulate as run_loop

        T = sc.steps if steps is None else steps
        plan = _faults.chosen(sc, faults, faults_from)
        real = _faults.realization(sc, switching_signal(sc, T, seed), seed, plan, faults_from)
        rec = run_loop(sc, d, steps=T, seed=seed, progress=progress, faults=real)
        # the scenario as run, so that its record (scenario.toml) runs the same again
        as_run = sc.with_changes(steps=T, seed=sc.seed if seed is None else seed, faults=plan)
        traj = Trajectory.of(rec, scenario=as_run, design=d)
        return traj if out is None else write(traj, Path(out), figures=figures, worker=worker)


def _figure_worker(wanted: bool) -> "ContextManager[FigureWorker | None]":
    """A ``FigureWorker`` (started now) where figures will be drawn and a second core can draw
    them, else nothing."""
    if wanted:
        from poscon.coordinator.viz.figure_worker import FigureWorker, worth_a_worker

        if worth_a_worker():
            return FigureWorker()
    return contextlib.nullcontext()


def write(traj: Trajectory, out: Path, figures: bool = True, title: str | None = None,
          worker: "FigureWorker | None" = None) -> Trajectory:
    """Write ``traj`` (of an in-process run: scenario and design known) as a run directory; returns
    it with ``run_dir`` and ``record`` (the summary written) set. ``worker``: draws the figures."""
    from poscon.shared.record.rundir import write_run_dir

    sc, d = traj.scenario, traj.design
    if sc is None or d is None:
        raise ValueError("only a trajectory that knows its scenario and design can be written as a run directory")
    summary = write_run_dir(out, sc, d, traj, extra_summary={"kind": "simulate", "seed": sc.seed,
                                                             **traj._faults_summary()})
    if figures:
        title = sc.name if title is None else title
        if worker is not None:
            worker.write(traj, out / "figures", title=title)
        else:
            from poscon.coordinator.viz.figures import write_figures

            write_figures(traj, out / "figures", title=title)
    return Trajectory.of(traj, scenario=sc, design=d, run_dir=out, record=summary)
