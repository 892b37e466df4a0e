"""The run directory every tool reads: a run's record on disk.

A run directory holds ``trajectory.npz`` (``record.trajectory``), ``design.json``
(``model.gains``), ``scenario.toml`` (with every seeded random choice written out) and
``summary.json`` (``record.summary``); ``poscon simulate`` adds ``figures/``, ``poscon run`` adds
``run.rrd``. Each file is written atomically (``shared.atomic``). A run under a fault plan keeps
its realization in ``trajectory.npz`` (``fault_*`` arrays), which ``faults_from_run_dir`` reads
back for ``simulate --faults-from RUN_DIR``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from poscon.shared import atomic
from poscon.shared.errors import ScenarioError
from poscon.shared.model.dump import dumps_scenario
from poscon.shared.model.fault_realization import FaultRealization, cut_record, realization_from_arrays
from poscon.shared.model.gains import Design, read_design, write_design
from poscon.shared.model.load import load_scenario
from poscon.shared.model.scenario import Scenario
from poscon.shared.record.summary import summarize
from poscon.shared.record.trajectory import Trajectory, load_fault_record, load_trajectory, save_trajectory


def write_run_dir(out_dir: str | Path, sc: Scenario, design: Design, traj: Trajectory,
                  extra_summary: dict[str, Any] | None = None, seed: int | None = None,
                  P0: np.ndarray | None = None, planned_steps: int | None = None) -> dict[str, Any]:
    """Write the four record files (each atomically); returns the summary written.
    ``planned_steps``: see ``summarize`` (a distributed run that ended early passes its T)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_trajectory(traj, out / "trajectory.npz")
    write_design(design, out / "design.json")
    atomic.write_text(out / "scenario.toml", dumps_scenario(sc, resolve_random=True, steps=traj.steps, seed=seed))
    if P0 is None and design.P0 is not None:
        P0 = np.diag(design.P0)
    summary = summarize(traj, P0, planned_steps)
    summary["scenario"] = sc.name
    summary["gains"] = {str(f): g.source for f, g in sorted(design.followers.items())}
    summary["mu"] = design.mu
    if extra_summary:
        summary.update(extra_summary)
    atomic.write_json(out / "summary.json", summary)
    return summary


def read_run_dir(run_dir: str | Path) -> tuple[Scenario, Design, Trajectory]:
    d = Path(run_dir)
    if not d.is_dir():
        raise ScenarioError(str(d), "no such run directory")
    sc = load_scenario(d / "scenario.toml")
    return sc, read_design(d / "design.json", sc), load_trajectory(d)


def faults_from_run_dir(run_dir: str | Path, sc: Scenario, sigma: np.ndarray) -> FaultRealization:
    """The realization a run recorded (its effective graphs, delays and absences), for a replay of
    its first len(sigma) steps with switching signal ``sigma`` (``simulate --faults-from RUN_DIR``):
    the replay equals the run bit for bit. A run without a plan recorded none: no faults.

    Raises ``ScenarioError`` when the record is not valid for ``sc``, when the replay is longer than
    the record, or when ``sigma`` is not the run's switching signal."""
    path, run_sigma, arrays = load_fault_record(Path(run_dir))
    sigma = np.asarray(sigma, dtype=np.int64).ravel()
    T, K = len(sigma), len(run_sigma)
    if T > K:
        raise ScenarioError(str(path), f"the run recorded {K} steps: a replay of its faults runs at most {K} "
                                       f"(asked for {T}; --steps {K})")
    bad = np.flatnonzero(np.asarray(run_sigma[:T]) != sigma)
    if len(bad):
        k = int(bad[0])
        raise ScenarioError(f"{path}: sigma", f"the run used graph {int(run_sigma[k])} at step {k}, this replay "
                                              f"graph {int(sigma[k])}: not the same switching signal")
    full = realization_from_arrays(arrays or {}, sc, run_sigma, source=str(path))  # checked whole first
    return realization_from_arrays(cut_record(full.arrays(), T), sc, sigma, source=str(path))


def default_run_dir(kind: str, name: str, root: str | Path = "runs") -> Path:
    """``runs/<kind>-<scenario>-<UTC time>[-n]``: a fresh directory name that does not exist yet."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    base = Path(root) / f"{kind}-{name}-{stamp}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = Path(f"{base}-{n}")
    return path
