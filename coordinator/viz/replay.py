"""``poscon replay RUN_DIR``: stream a recorded run into Rerun with the live layout.

Reads the run directory (``scenario.toml``, ``design.json``, ``trajectory.npz``: any run of
``poscon run`` or ``poscon simulate``) and feeds every step, with its fault record under a plan,
to the same ``RerunSink`` the clock uses, so a replay shows exactly what a live viewer saw. ``--rate HZ`` paces the steps in real time
(default: as fast as possible). With no ``--rerun`` flag it streams to a viewer on this machine
(``--rerun connect``: start ``rerun`` first); ``--rerun save`` writes ``RUN_DIR/replay.rrd``;
``--rerun serve-web`` keeps serving after the last step until Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Sequence

from poscon.shared.cli.exits import interrupt_taken
from poscon.shared.errors import ScenarioError

if TYPE_CHECKING:  # numpy and the record load in the functions: `poscon replay --help` stays instant
    import numpy as np

    from poscon.coordinator.viz.faults import FaultRecord
    from poscon.shared.record.rows import Shapes
    from poscon.shared.record.trajectory import Trajectory


REPLAY_BATCH = 256
"""Steps per ``log_block`` call when not paced: a recorder's batch, not a whole record at once."""
WAIT_POLL = 0.01
"""Seconds between looks at the sink's backlog while replay waits for its outputs."""


def build_parser() -> argparse.ArgumentParser:
    from poscon.coordinator.viz.options import add_rerun_args

    p = argparse.ArgumentParser(prog="poscon replay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path, help="a run directory (holds trajectory.npz)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="steps per second (default: as fast as possible)")
    add_rerun_args(p)
    return p


class RecordRows(NamedTuple):
    """A trajectory as a recorder hands it to ``RerunSink.log_block``."""

    sigma: np.ndarray
    """(T+1,) graph index of step k, ``NO_GRAPH`` for step T."""
    x0: np.ndarray
    """(T+1, n0)."""
    rows: dict[int, np.ndarray]
    """follower id -> (T+1, width) in the ``record.rows`` layout; u of step T is NaN."""
    faults: FaultRecord | None = None
    """The run's fault record (None: the run had no plan), cut per call as a recorder does."""


def record_rows(traj: Trajectory, shapes: Shapes) -> RecordRows:
    """The rows a run's followers filed, packed again from a ``Trajectory``'s arrays.

    Scalar signals, stored 1-D in ``trajectory.npz``, are given back their vector axis; u gets
    the NaN row of step T. Raises ``ScenarioError`` if the arrays do not fit the scenario's layout."""
    import numpy as np

    from poscon.coordinator.viz.encoding import NO_GRAPH
    from poscon.coordinator.viz.faults import FaultRecord
    from poscon.shared.record.rows import NO_INPUT

    T = traj.steps
    if set(traj.followers) != set(shapes.followers):
        raise ScenarioError("trajectory.npz", f"followers {sorted(traj.followers)} are not the scenario's "
                                              f"{sorted(shapes.followers)}")
    rows = {}
    for fid, f in traj.followers.items():
        u = np.asarray(f.u, dtype=np.float64).reshape(T, -1)
        u = np.concatenate([u, np.full((1, u.shape[1]), NO_INPUT)])
        eta = None if f.eta is None else np.asarray(f.eta)
        rows[fid] = np.concatenate(shapes.row_parts(np.asarray(f.w), np.asarray(f.x), eta,
                                                    np.asarray(f.y).reshape(T + 1, -1), u), axis=-1)
        if rows[fid].shape != (T + 1, shapes.row_width(fid)):
            raise ScenarioError("trajectory.npz", f"follower {fid}: rows of shape {rows[fid].shape} do not fit "
                                                  f"the scenario, which needs {(T + 1, shapes.row_width(fid))}")
    sigma = np.append(np.asarray(traj.sigma, dtype=np.int64)[:T], NO_GRAPH)
    return RecordRows(sigma=sigma, x0=np.asarray(traj.x0, dtype=np.float64), rows=rows,
                      faults=None if traj.faults is None else FaultRecord(traj.faults))


def replay(sink: Any, rec: RecordRows, rate: float | None = None) -> int:
    """Feed every step to ``sink.log_block``, with the fault record of its steps (as the recorder
    of a live run does): one step per call paced at ``rate`` steps/s if given, else batches as fast
    as the sink's outputs take them. Unlike a run, a replay may wait for its outputs, so that none
    drops a block. Returns the number of steps, T + 1."""
    n = len(rec.sigma)
    batch = 1 if rate else min(REPLAY_BATCH, sink.opts.block_steps)
    # a call of <= block_steps steps hands off at most one full block, and the ticker at most one
    # more before the next look: two places must be free in every output's queue
    room = max(0, sink.opts.max_pending - 2)
    t0 = time.monotonic()
    pause = threading.Event()  # never set: waits are pacing, interruptible by Ctrl-C
    for a in range(0, n, batch):
        if rate:
            wait = t0 + a / rate - time.monotonic()
            if wait > 0:
                pause.wait(wait)
        while sink.backlog() > room:
            pause.wait(WAIT_POLL)
        b = min(n, a + batch)
        sink.log_block(a, rec.sigma[a:b], rec.x0[a:b], {fid: r[a:b] for fid, r in rec.rows.items()},
                       None if rec.faults is None else rec.faults.block(a, b))
    return n


def _metadata(run_dir: Path, sc: Any, traj: Any) -> dict[str, Any]:
    meta: dict[str, Any] = {"source": f"replay of {run_dir}", "steps": traj.steps}
    try:
        summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return meta
    for key in ("kind", "run_id", "seed", "positivity_ok", "observer_positivity_ok", "converged",
                "lyapunov_monotone", "max_final_abs_error"):
        if key in summary:
            meta[key] = summary[key]
    if "checks" in summary:
        meta["checks"] = summary["checks"]
    return meta


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.rate is not None and not args.rate > 0:
        raise ScenarioError("--rate", f"must be > 0 steps/s, found {args.rate}")

    from poscon.shared.record.rundir import read_run_dir

    from poscon.shared.cli.exits import EXIT_FAILED

    from poscon.coordinator.viz.channel import viewer_listening
    from poscon.coordinator.viz.options import options_from_args
    from poscon.coordinator.viz.sink import RerunSink

    run_dir: Path = args.run_dir
    sc, design, traj = read_run_dir(run_dir)
    opts = options_from_args(args, run_dir, save_name="replay.rrd", default_modes=("connect",))
    if not opts.enabled:
        print("poscon replay: --rerun off: nothing to do", file=sys.stderr)
        return 0
    if opts.modes == ("connect",) and not viewer_listening(opts.url):
        print(f"poscon replay: no Rerun viewer is listening at {opts.url}: start one with `rerun` "
              "(or use --rerun spawn, --rerun serve-web or --rerun save)", file=sys.stderr)
        return EXIT_FAILED
    from poscon.shared.record.rows import Shapes

    rec = record_rows(traj, Shapes.of(sc))  # a record that does not fit: exit 2 before any output opens
    sink = RerunSink(opts, sc, design, _metadata(run_dir, sc, traj))
    try:
        n = replay(sink, rec, args.rate)
    finally:
        sink.close()
    failed = sink.failures()
    for line in failed:
        print(f"poscon replay: Rerun output failed: {line}", file=sys.stderr)
    if failed:
        return EXIT_FAILED
    where = ", ".join(f"{m} -> {opts.save_path}" if m == "save" else
                      (f"{m} -> {opts.url}" if m == "connect" else m) for m in opts.modes)
    print(f"poscon replay: {n} steps of {sc.name} streamed ({where})")
    if "serve-web" in opts.modes:
        print("poscon replay: serving the web viewer; Ctrl-C to stop", file=sys.stderr, flush=True)
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            interrupt_taken()  # the way to stop serving: a normal end
    return 0
