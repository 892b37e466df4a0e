"""``poscon.run``, ``poscon.replay`` and ``poscon.open_run``: the distributed runtime from Python,
and any run directory read back into a Trajectory."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from poscon import _faults, _inputs
from poscon._trajectory import Trajectory
from poscon.shared.errors import RunError, ScenarioError

if TYPE_CHECKING:
    from poscon.shared.model.scenario import Scenario

EXIT_OK, EXIT_INTERRUPTED = 0, 130  # as shared.cli.exits: that module is not imported just for these


def open_run(run_dir: "str | Path") -> Trajectory:
    """Read a run directory (of ``poscon simulate`` or ``poscon run``, complete or partial) back:
    its arrays, scenario (seeded choices written out), design and ``summary.json`` as ``record``."""
    from poscon.shared.record.rundir import RUNNING, read_run_dir

    d = Path(run_dir)
    sc, design, rec = read_run_dir(d)
    try:
        record = json.loads((d / "summary.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        record = None  # a record cut short before its summary: the arrays still read
    except ValueError as e:
        raise ScenarioError(str(d / "summary.json"), f"not valid JSON: {e}") from None
    traj = Trajectory.of(rec, scenario=sc, design=design, run_dir=d)
    if isinstance(record, dict) and record.get("status") == RUNNING:
        # the clock has not finished it (still going, or killed): its stub says so, and what the
        # arrays on disk hold is summarized here, as the clock would have at this step
        planned = record.get("planned_steps")
        record = {**record, **traj._computed_summary(planned if isinstance(planned, int) else None)}
    return Trajectory.of(traj, scenario=sc, design=design, run_dir=d, record=record)


def _flag(name: str, value: Any) -> list[str]:
    return [] if value is None else [f"--{name.replace('_', '-')}", str(value)]


def run(scenario: "Scenario | str | Path" = "paper", *, steps: int | None = None, seed: int | None = None,
        out: "str | Path | None" = None, window: int | None = None, rate: float | None = None,
        deadline: float | None = None, mode: str | None = None, transport: str | None = None, faults: Any = None,
        rerun: "str | Sequence[str] | None" = None, options: Sequence[str] = (), verbose: bool = False) -> Trajectory:
    """A distributed run on this machine: the clock, the leader and every follower as separate
    processes over Zenoh, exactly as ``poscon run`` starts them; returns the run's Trajectory,
    equal bit for bit to ``simulate`` with the same scenario, steps and seed, with the runtime's
    own summary in ``traj.runtime``.

    window, rate, deadline, mode ("auto" | "peer" | "router"), transport ("unix" | "tcp"): as the
    flags of ``poscon run``; faults: a fault plan or its TOML path (default: the scenario's own
    ``[[fault]]`` tables), resolved by the clock: the run equals ``simulate`` with it; rerun: its ``--rerun`` modes (default: save run.rrd); options: any
    further flags, as on the command line. verbose: show its progress and summary. Call it from
    the main thread (it handles SIGINT and SIGTERM while its processes run). Raises
    ScenarioError for bad input before any process starts, RunError when the run cannot
    complete (the partial record stays in ``out``: ``open_run`` reads it)."""
    from poscon.coordinator.runtime import launcher

    out = Path(out) if out is not None else None
    if faults is not None and not isinstance(faults, (str, Path)):  # a FaultPlan: run it as the scenario's own
        sc = _inputs.scenario(scenario)
        scenario, faults = sc.replace(faults=_faults.plan(faults, sc)), None
    flags = {"out": out, "steps": steps, "seed": seed, "window": window, "rate": rate, "deadline": deadline,
             "mode": mode, "transport": transport, "faults": faults}
    with contextlib.ExitStack() as stack:
        stack.enter_context(_inputs.named_as({f"--{k}": k for k in flags}))
        if isinstance(scenario, (str, Path)):
            spec = str(scenario)
        else:  # a Scenario object (e.g. a replace() variant): the processes load it from a file
            from poscon.shared.model.dump import dumps_scenario

            sc = _inputs.scenario(scenario)
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="poscon-run-")))
            spec = str(tmp / "scenario.toml")
            Path(spec).write_text(dumps_scenario(sc), encoding="utf-8")
        modes = [rerun] if isinstance(rerun, str) else list(rerun or ())
        argv = [spec, *(a for k, v in flags.items() for a in _flag(k, v)),
                *(a for m in modes for a in ("--rerun", *m.split())), *options, *([] if verbose else ["--quiet"])]
        args = _parsed(launcher.run_parser(), argv)
        if out is None:  # the launcher's default directory, named after the run id: fix both first
            argv += ["--run-id", args.run_id or launcher.new_run_id()]
            out = launcher.plan_from_args(_parsed(launcher.run_parser(), argv)).out
            argv += ["--out", str(out)]
        with contextlib.redirect_stdout(io.StringIO()) if not verbose else contextlib.nullcontext():
            rc = launcher.main(argv)
    if rc == EXIT_INTERRUPTED:
        raise KeyboardInterrupt
    if rc != EXIT_OK:
        raise RunError(f"the distributed run did not complete (exit {rc}): {_why(out)}; the record is in {out}")
    return open_run(out)


def _parsed(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """``parser.parse_args(argv)`` with argparse's complaint (it would exit) as a ScenarioError."""
    said = io.StringIO()
    try:
        with contextlib.redirect_stderr(said):
            return parser.parse_args(argv)
    except SystemExit:
        last = (said.getvalue().strip().splitlines() or [""])[-1]
        raise ScenarioError(parser.prog, last.split(": error: ", 1)[-1]) from None


def _why(out: Path) -> str:
    try:
        s = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "no summary was written"
    return str((s.get("error") or {}).get("message") or f"status {s.get('status', '?')}")


def replay(run_dir: "str | Path", *, rate: float | None = None, rerun: "str | Sequence[str] | None" = None,
           options: Sequence[str] = ()) -> None:
    """Stream a recorded run into Rerun with the live layout, as ``poscon replay`` does: rate in
    steps per second (default as fast as possible); rerun: ``--rerun`` modes (default: connect to
    a viewer on this machine; "save" writes RUN_DIR/replay.rrd). Raises RunError when an output
    fails or no viewer listens, ScenarioError for a run directory that cannot be read."""
    from poscon.coordinator.viz import replay as rp

    modes = [rerun] if isinstance(rerun, str) else list(rerun or ())
    argv = [str(run_dir), *_flag("rate", rate), *(a for m in modes for a in ("--rerun", *m.split())), *options]
    _parsed(rp.build_parser(), argv)
    said = io.StringIO()
    with _inputs.named_as({"--rate": "rate"}), contextlib.redirect_stderr(said), \
            contextlib.redirect_stdout(io.StringIO()):
        rc = rp.main(argv)
    if rc != EXIT_OK:
        raise RunError(said.getvalue().strip().replace("poscon replay: ", "") or f"replay ended with exit {rc}")
