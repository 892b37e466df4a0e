"""The figures of a run drawn by a worker process that loads matplotlib while the run computes.

A command knows at its start that it will draw figures, and importing matplotlib costs about as
much as drawing the six of them. :class:`FigureWorker` therefore starts one worker program first:
it imports numpy and matplotlib, makes and draws its two blank canvases (fonts and glyph caches
loaded), then blocks on its stdin. :meth:`FigureWorker.write` sends it the trajectory (pickled:
both ends are this program); the worker forks once, each of the two processes draws its half of
the figures on its own canvas, on the two cores, and the worker answers with the names drawn.

One worker that forks, not two started: two imports running beside the loop on a 2-core machine
slow the loop by as much as they save. The fork comes after the imports and
before any drawing, in a process with one thread: the worker runs with BLAS limited to one thread.

The worker never outlives the command: it runs in a session of its own (Ctrl-C at the terminal
reaches the command only, which then kills the worker's process group), and a worker whose
command died reads end-of-file and exits. If the worker fails in any way (it could not start,
import, read or draw), the figures it did not draw are drawn in this process by
:func:`figures.write_figures`: what the user gets, files or error, is what drawing them here gives.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import signal
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from poscon.coordinator.viz.figures import NAMES, write_figures

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from poscon.shared.record.trajectory import Trajectory

SHARES = (NAMES[:3], NAMES[3:])
"""What each of the worker's two processes draws: the log-scale figure (observer_error) leads the
first half, so that each canvas keeps one kind of y axis as long as it can; the halves take about
as long each."""
WORKER_TIMEOUT = 300.0
"""Seconds the worker may take to draw (a few tenths here; a machine loaded many times over takes
longer): past it, it is killed and the figures are drawn here."""
_ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def worth_a_worker() -> bool:
    """A second core to draw on (on one core the worker's start-up only adds to the wait), and
    POSIX processes (fork, sessions)."""
    if not hasattr(os, "fork"):
        return False
    try:
        return len(os.sched_getaffinity(0)) >= 2
    except AttributeError:  # not Linux
        return (os.cpu_count() or 1) >= 2


class FigureWorker:
    """The worker program, started at construction; see the module docstring. A context manager."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                          env={**os.environ, **_ONE_THREAD}, start_new_session=True)
        except OSError:
            pass  # no worker: write() draws everything here

    def __enter__(self) -> FigureWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, traj: "Trajectory", out_dir: str | Path, title: str = "", focus: int | None = None) -> list[Path]:
        """``figures.write_figures(traj, out_dir, title, focus)`` for every figure, drawn by the
        worker where it can. Once only: the worker ends with it."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        proc, self._proc = self._proc, None
        done: list[str] = []
        if proc is not None:
            try:
                request = pickle.dumps({"traj": _record_only(traj), "out": str(out), "title": title, "focus": focus},
                                       protocol=pickle.HIGHEST_PROTOCOL)
                answer, _ = proc.communicate(request, timeout=WORKER_TIMEOUT)
                reply = pickle.loads(answer) if proc.returncode == 0 and answer else None
                if isinstance(reply, dict) and isinstance(reply.get("names"), list):
                    done = [n for n in reply["names"] if n in NAMES]
            except (OSError, ValueError, EOFError, pickle.UnpicklingError, subprocess.TimeoutExpired):
                pass  # drawn here below
            finally:
                _end(proc)
        missing = tuple(n for n in NAMES if n not in done)
        if missing:
            write_figures(traj, out, title, focus, names=missing)
        return [out / f"{n}.png" for n in NAMES]

    def close(self) -> None:
        """End the worker if it still runs (the figures were not asked for, or the command failed)."""
        proc, self._proc = self._proc, None
        if proc is not None:
            _end(proc)


def _record_only(traj: "Trajectory") -> "Trajectory":
    """The record's arrays alone (a subclass's context, scenario and design, would have the worker
    import their modules before it could draw)."""
    from poscon.shared.record.trajectory import Trajectory

    return Trajectory(**{f.name: getattr(traj, f.name) for f in dataclasses.fields(Trajectory)})


def _end(proc: subprocess.Popen) -> None:
    """Kill the worker's process group (the worker and a child drawing its half) and reap it."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    proc.wait()
    for f in (proc.stdin, proc.stdout):
        if f is not None:
            try:
                f.close()
            except OSError:
                pass


def _canvases() -> list[tuple["Figure", "Axes"]]:
    """One blank canvas per share, drawn once: the first real drawing then finds fonts and glyph
    caches loaded (``write_figures`` clears and rescales a canvas it is given)."""
    from poscon.coordinator.viz.figures import blank_figure, import_for_files

    import_for_files()
    canvases = [blank_figure(names[0]) for names in SHARES]
    for fig, _ in canvases:
        fig.canvas.draw()
    return canvases


def _draw(req: dict[str, Any], names: tuple[str, ...], canvas: tuple["Figure", "Axes"]) -> None:
    write_figures(req["traj"], req["out"], req["title"], req["focus"], names=names, canvas=canvas)


def _serve() -> int:
    """The worker program: canvases, one request on stdin, two halves drawn, the names on stdout."""
    canvases = _canvases()
    data = sys.stdin.buffer.read()
    if not data:
        return 0  # the command did not need the figures
    req = pickle.loads(data)
    child = os.fork()
    if child == 0:  # the second half, in the child; it reports by its exit status only
        status = 1
        try:
            _draw(req, SHARES[1], canvases[1])
            status = 0
        finally:
            os._exit(status)
    drawn: list[str] = []
    try:
        _draw(req, SHARES[0], canvases[0])
        drawn += SHARES[0]
    finally:
        _, status = os.waitpid(child, 0)
    if os.waitstatus_to_exitcode(status) == 0:
        drawn += SHARES[1]
    sys.stdout.buffer.write(pickle.dumps({"names": drawn}))
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(_serve())
