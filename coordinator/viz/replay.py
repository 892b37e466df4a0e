"""``poscon replay RUN_DIR``: stream a recorded run into Rerun with the live layout.

Reads the run directory (``scenario.toml``, ``design.json``, ``trajectory.npz``: any run of
``poscon run`` or ``poscon simulate``) and feeds every step to the same ``RerunSink`` the clock
uses, so a replay shows exactly what a live viewer saw. ``--rate HZ`` paces the steps in real time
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
from typing import Any, Sequence

import numpy as np

from poscon.shared.errors import ScenarioError


def build_parser() -> argparse.ArgumentParser:
    from poscon.coordinator.viz.sink import add_rerun_args

    p = argparse.ArgumentParser(prog="poscon replay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path, help="a run directory (holds trajectory.npz)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="steps per second (default: as fast as possible)")
    add_rerun_args(p)
    return p


def step_inputs(traj: Any) -> list[tuple[int, int | None, np.ndarray, dict[int, dict[str, Any]]]]:
    """The ``RerunSink.log_step`` arguments of every step k = 0..T of a ``Trajectory``.

    Scalar signals, stored 1-D in ``trajectory.npz``, are given back their vector axis:
    y (T+1,) -> (T+1, 1), u (T,) -> (T, 1). u and sigma are None at the final step T.
    """
    T = len(traj.k) - 1
    fol = {}
    for fid, f in traj.followers.items():
        fol[fid] = (np.asarray(f.x), np.asarray(f.w), np.asarray(f.y).reshape(T + 1, -1),
                    None if f.eta is None else np.asarray(f.eta), np.asarray(f.u).reshape(T, -1))
    out = []
    for r in range(T + 1):
        d = {fid: {"x": x[r], "w": w[r], "y": y[r], "eta": None if eta is None else eta[r],
                   "u": u[r] if r < T else None}
             for fid, (x, w, y, eta, u) in fol.items()}
        out.append((int(traj.k[r]), int(traj.sigma[r]) if r < T else None, np.asarray(traj.x0[r]), d))
    return out


def replay(sink: Any, traj: Any, rate: float | None = None) -> int:
    """Feed every step of ``traj`` to ``sink`` (paced at ``rate`` steps/s if given). Returns T + 1."""
    steps = step_inputs(traj)
    t0 = time.monotonic()
    pause = threading.Event()  # never set: waits are pacing, interruptible by Ctrl-C
    for j, (k, sigma, x0, d) in enumerate(steps):
        if rate:
            wait = t0 + j / rate - time.monotonic()
            if wait > 0:
                pause.wait(wait)
        sink.log_step(k, sigma, x0, d)
    return len(steps)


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

    from poscon.shared.record.trajectory import read_run_dir

    from poscon.shared.cli.exits import EXIT_FAILED

    from poscon.coordinator.viz.sink import RerunSink, options_from_args, viewer_listening

    run_dir: Path = args.run_dir
    sc, design, traj = read_run_dir(run_dir)
    if sc.controller != traj.controller:
        sc = sc.with_changes(controller=traj.controller)
    opts = options_from_args(args, run_dir, save_name="replay.rrd", default_modes=("connect",))
    if not opts.enabled:
        print("poscon replay: --rerun off: nothing to do", file=sys.stderr)
        return 0
    if opts.modes == ("connect",) and not viewer_listening(opts.url):
        print(f"poscon replay: no Rerun viewer is listening at {opts.url}: start one with `rerun` "
              "(or use --rerun spawn, --rerun serve-web or --rerun save)", file=sys.stderr)
        return EXIT_FAILED
    sink = RerunSink(opts, sc, design, _metadata(run_dir, sc, traj))
    try:
        n = replay(sink, traj, args.rate)
    finally:
        sink.close()
    where = ", ".join(f"{m} -> {opts.save_path}" if m == "save" else
                      (f"{m} -> {opts.url}" if m == "connect" else m) for m in opts.modes)
    print(f"poscon replay: {n} steps of {sc.name} streamed ({where})")
    if "serve-web" in opts.modes:
        print("poscon replay: serving the web viewer; Ctrl-C to stop", file=sys.stderr, flush=True)
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            pass
    return 0
