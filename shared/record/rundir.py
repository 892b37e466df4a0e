"""The run directory every tool reads: a run's record on disk.

A run directory holds ``trajectory.npz`` (``record.trajectory``), ``design.json``
(``model.gains``), ``scenario.toml`` (with every seeded random choice written out) and
``summary.json`` (``record.summary``); ``poscon simulate`` adds ``figures/``, ``poscon run`` adds
``run.rrd``. Each file is written atomically (``shared.atomic``). A run under a fault plan keeps
its realization in ``trajectory.npz`` (``fault_*`` arrays), which ``faults_from_run_dir`` reads
back for ``simulate --faults-from RUN_DIR``.

A distributed run's directory is started before its first step (``start_run_dir``: design,
scenario, a ``"status": "running"`` summary) and its steps streamed into ``trajectory.stream``
(``record.stream``) as they complete; ``finish_run_dir`` writes ``trajectory.npz`` and the summary
from the stream at the end. Until then (or if the clock was killed) every reader here reads the
stream instead: the steps flushed so far.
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
from poscon.shared.record.rows import Shapes
from poscon.shared.record.stream import StreamWriter, stream_path, write_npz
from poscon.shared.record.summary import run_labels, summarize, summarize_pieces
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
    return _write_summary(out, sc, design, summarize(traj, _P0(design, P0), planned_steps), extra_summary)


def _P0(design: Design, P0: np.ndarray | None) -> np.ndarray | None:
    return np.diag(design.P0) if P0 is None and design.P0 is not None else P0


def _write_summary(out: Path, sc: Scenario, design: Design, summary: dict[str, Any],
                   extra: dict[str, Any] | None) -> dict[str, Any]:
    summary.update(run_labels(sc, design))
    if extra:
        summary.update(extra)
    atomic.write_json(out / "summary.json", summary)
    return summary


RUNNING = "running"
"""``summary.json`` "status" of a run directory whose clock has not finished it (still going, or killed)."""


def start_run_dir(out_dir: str | Path, sc: Scenario, design: Design, T: int, seed: int | None = None,
                  extra_summary: dict[str, Any] | None = None) -> StreamWriter:
    """The run directory of a run about to start, self-contained from its first flush on:
    ``design.json``, ``scenario.toml`` (T steps), a ``summary.json`` saying ``"status": "running"``
    and an empty ``trajectory.stream`` (``record.stream``), whose writer is returned."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_design(design, out / "design.json")
    atomic.write_text(out / "scenario.toml", dumps_scenario(sc, resolve_random=True, steps=T, seed=seed))
    atomic.write_json(out / "summary.json", {"scenario": sc.name, "steps": 0, "planned_steps": T, "complete": False,
                                             "status": RUNNING, **(extra_summary or {})})
    return StreamWriter(stream_path(out), Shapes.of(sc), sc.leader.C, tuple(g.name for g in sc.graphs),
                        sc.controller, T)


def finish_run_dir(out_dir: str | Path, sc: Scenario, design: Design, writer: StreamWriter,
                   extra_summary: dict[str, Any] | None = None, seed: int | None = None) -> dict[str, Any]:
    """Complete a started run directory from its stream (steps 0 .. K of the frames written):
    ``trajectory.npz`` and ``summary.json`` written a frame at a time, ``scenario.toml`` with K
    steps if the run ended early; then the stream is removed. Returns the summary written."""
    out = Path(out_dir)
    writer.close()
    with writer.record() as rec:
        write_npz(rec, out / "trajectory.npz")
        if rec.K != writer.T:
            atomic.write_text(out / "scenario.toml", dumps_scenario(sc, resolve_random=True, steps=rec.K, seed=seed))
        summary = summarize_pieces(rec.pieces, _P0(design, None), writer.T)
    summary = _write_summary(out, sc, design, summary, extra_summary)
    writer.path.unlink(missing_ok=True)
    return summary


def read_run_dir(run_dir: str | Path) -> tuple[Scenario, Design, Trajectory]:
    """(scenario as run, design, trajectory) of a run directory, complete or partial; the
    scenario's controller is the record's."""
    d = Path(run_dir)
    if not d.is_dir():
        raise ScenarioError(str(d), "no such run directory")
    sc = load_scenario(d / "scenario.toml")
    design, traj = read_design(d / "design.json", sc), load_trajectory(d)
    if sc.controller != traj.controller:  # the record is what ran
        sc = sc.with_changes(controller=traj.controller)
    return sc, design, traj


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
                                       f"(asked for {T}; --steps {K}, or replay {Path(run_dir) / 'scenario.toml'}, "
                                       "the scenario as run)")
    bad = np.flatnonzero(np.asarray(run_sigma[:T]) != sigma)
    if len(bad):
        k = int(bad[0])
        raise ScenarioError(f"{path}: sigma", f"the run used graph {int(run_sigma[k])} at step {k}, this replay "
                                              f"graph {int(sigma[k])}: not the same switching signal (another "
                                              f"seed or scenario? {Path(run_dir) / 'scenario.toml'} is the "
                                              "scenario as run, with its steps and seed)")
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
