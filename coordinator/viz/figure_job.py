"""The figures of a run drawn by a helper process that loads matplotlib while the run computes.

Loading matplotlib and preparing six empty figures take about as long as a short simulation, and
a command knows at its start whether it will draw them. :class:`FigureJob` therefore starts one
helper first: it imports matplotlib, draws a throw-away figure (fonts, glyph caches), makes the
blank figures (``figures.blank_figure``) and blocks reading its request. ``write`` sends it the
trajectory (pickled over the helper's stdin; both ends are this program); the helper then forks
(POSIX, two or more cores) so that two processes draw half of the figures each, and answers with
the names it drew.

The helper never outlives the command: ``close`` (also ``with``) kills it if still running, it
reads end-of-file and exits when its parent dies, and it ignores Ctrl-C (the parent handles it
and closes the job). On a single core, or when the machine is already busy, no helper is started
and the figures are drawn in-process. If the helper fails in any way (it could not start, import
or draw), the figures it did not draw are drawn in this process by :func:`figures.write_figures`,
so what the user gets, files or error, is what drawing in-process gives.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from poscon.coordinator.viz.figures import NAMES, write_figures
from poscon.shared.record.trajectory import FollowerTrace, Trajectory

SINGLE_THREADED = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""The helper's environment additions: no BLAS thread pool, so that its fork is safe (and it
draws, it needs no BLAS threads)."""


def helper_pays() -> bool:
    """True when another core is likely idle: two or more cores and a 1-minute load average below
    their number. On a busier machine the helper would only compete with the command for CPU
    (and it costs an interpreter and a numpy import more than drawing in-process)."""
    cores = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        return cores > 1
    return cores > 1 and load < cores


class FigureJob:
    """A helper process for ``write_figures``; see the module docstring."""

    def __init__(self, helper: bool | None = None) -> None:
        """``helper``: start the helper (True), draw in-process (False), or decide (None): a
        helper only pays when a core is free, see :func:`helper_pays`."""
        self._proc: subprocess.Popen | None = None
        if helper if helper is not None else helper_pays():
            try:
                self._proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                              env={**os.environ, **SINGLE_THREADED})
            except OSError:
                self._proc = None  # no helper: every figure is drawn here

    def __enter__(self) -> FigureJob:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, traj: Trajectory, out_dir: str | Path, title: str = "", focus: int | None = None) -> list[Path]:
        """``figures.write_figures(traj, out_dir, title, focus)``, drawn by the helper. Once only."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        proc, self._proc = self._proc, None
        done: set[str] = set()
        if proc is not None:
            request = pickle.dumps({"traj": _portable(traj), "out": str(out), "title": title, "focus": focus},
                                   protocol=pickle.HIGHEST_PROTOCOL)
            try:
                answer, _ = proc.communicate(request)
                reply: Any = pickle.loads(answer) if proc.returncode == 0 and answer else None
            except (OSError, ValueError, EOFError, pickle.UnpicklingError):
                reply = None
            finally:
                _end(proc)
            if isinstance(reply, dict) and isinstance(reply.get("names"), list):
                done = {n for n in reply["names"] if n in NAMES}
        missing = tuple(n for n in NAMES if n not in done)
        if missing:
            write_figures(traj, out, title, focus, names=missing)
        return [out / f"{n}.png" for n in NAMES]

    def close(self) -> None:
        """End the helper if still running (the figures were not asked for, or the command failed)."""
        proc, self._proc = self._proc, None
        if proc is not None:
            _end(proc)


def _portable(traj: Trajectory) -> Trajectory:
    """What the figures read, as a plain record (any object with Trajectory's fields will do:
    ``poscon.Trajectory`` too, whose scenario and design the helper need not unpickle)."""
    none = np.empty(0)
    return Trajectory(k=traj.k, sigma=none, x0=traj.x0, y0=traj.y0, graph_names=(), controller="",
                      followers={i: FollowerTrace(x=f.x, w=f.w, y=f.y, e=f.e, u=none, eta=None)
                                 for i, f in traj.followers.items()})


def _end(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    for f in (proc.stdin, proc.stdout):
        if f is not None:
            try:
                f.close()
            except OSError:
                pass


def split(names: tuple[str, ...]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The helper's half and its fork's half (the first longer when odd)."""
    h = (len(names) + 1) // 2
    return names[:h], names[h:]


def _warm_up() -> None:
    """Draw a small figure like the real ones into memory: fonts, glyph and text caches loaded."""
    import io

    from poscon.coordinator.viz.figures import blank_figure, save_figure

    fig, ax = blank_figure("observer_error")
    ax.plot([0, 1, 2], [1.0, 1e-3, 1e-6], label="follower 1")
    ax.axhline(1.0, color="k", lw=0.6)
    ax.set(xlabel="step k", ylabel="warm-up", title="warm-up")
    ax.legend(fontsize=8)
    save_figure(fig, io.BytesIO())


def _draw_forked(req: dict, blanks: dict, names: tuple[str, ...]) -> tuple[str, ...]:
    """Draw ``names``: half here, half in a forked child; returns the names drawn."""
    mine, theirs = split(names)
    pid = os.fork() if theirs and hasattr(os, "fork") and (os.cpu_count() or 1) > 1 else -1
    if pid == 0:  # the child: its half, then leave without running the parent's exit handlers
        code = 1
        try:
            write_figures(req["traj"], req["out"], req["title"], req["focus"], names=theirs, blanks=blanks)
            code = 0
        finally:
            os._exit(code)
    todo = mine if pid > 0 else names
    write_figures(req["traj"], req["out"], req["title"], req["focus"], names=todo, blanks=blanks)
    if pid > 0:
        _, status = os.waitpid(pid, 0)
        if os.waitstatus_to_exitcode(status) == 0:
            todo = names
    return todo


def _helper() -> int:
    """The helper program: warm up, make the blank figures, read the request on stdin, draw,
    answer on stdout."""
    import signal

    from poscon.coordinator.viz.figures import blank_figure

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _warm_up()
    blanks = {n: blank_figure(n) for n in NAMES}
    data = sys.stdin.buffer.read()
    if not data:
        return 0  # the parent did not need us
    drawn = _draw_forked(pickle.loads(data), blanks, NAMES)
    sys.stdout.buffer.write(pickle.dumps({"names": list(drawn)}))
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(_helper())
