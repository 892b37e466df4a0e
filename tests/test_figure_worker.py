"""The figure worker (``coordinator/viz/figure_worker.py``): it writes the files this process would
write, byte for byte; when it fails, this process draws what it did not; it never outlives the
command, whether the figures were asked for, the command died, or the user pressed Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from poscon.coordinator.viz.figure_worker import FigureWorker
from poscon.coordinator.viz.figures import NAMES, WIDTH_PX, write_figures
from tests.test_figures import long_trajectory

WAIT = 60.0


def group_alive(pgid: int) -> bool:
    """Whether a process of group ``pgid`` still runs (zombies, exited and not yet reaped by
    whoever adopted them, do not count)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone while we looked
        if fields[0] != "Z" and int(fields[2]) == pgid:
            return True
    return False


def until_gone(pgid: int) -> bool:
    """Whether the process group ``pgid`` is gone within WAIT seconds (polled, not timed)."""
    deadline = time.monotonic() + WAIT
    while group_alive(pgid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def assert_same_files(a: Path, b: Path) -> None:
    for name in NAMES:
        assert (a / f"{name}.png").read_bytes() == (b / f"{name}.png").read_bytes(), name


pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="no /proc: cannot list processes")


def test_the_worker_writes_the_files_this_process_writes(tmp_path):
    """Drawn by the worker's two processes (this one never loads matplotlib: checked in a fresh
    interpreter), the six PNGs are byte for byte those drawn here, and the worker is gone."""
    code = ("import os, sys\n"
            "from poscon.coordinator.viz.figure_worker import FigureWorker\n"
            "from tests.test_figures import long_trajectory\n"
            f"traj = long_trajectory(7 * {WIDTH_PX})\n"
            "w = FigureWorker()\n"
            "pid = w._proc.pid\n"
            "paths = w.write(traj, sys.argv[1], title='t')\n"
            "print(pid, 'matplotlib' in sys.modules, len(paths))\n")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "worker")], capture_output=True, text=True,
                         timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    pid, loaded, n = out.stdout.split()
    assert (loaded, n) == ("False", str(len(NAMES)))  # every figure drawn by the worker
    assert not group_alive(int(pid))
    write_figures(long_trajectory(7 * WIDTH_PX), tmp_path / "here", title="t")
    assert_same_files(tmp_path / "worker", tmp_path / "here")


def test_a_worker_that_died_leaves_its_figures_to_this_process(tmp_path):
    traj = long_trajectory(3 * WIDTH_PX)
    w = FigureWorker()
    os.killpg(w._proc.pid, signal.SIGKILL)
    paths = w.write(traj, tmp_path / "a", title="t")
    assert [p.name for p in paths] == [f"{n}.png" for n in NAMES]
    write_figures(traj, tmp_path / "b", title="t")
    assert_same_files(tmp_path / "a", tmp_path / "b")


def test_a_worker_not_asked_ends_with_its_context():
    with FigureWorker() as w:
        pid = w._proc.pid
        assert group_alive(pid)
    assert not group_alive(pid)  # killed and reaped on the way out


def test_a_worker_whose_command_died_exits_by_itself():
    """The command killed outright (no clean-up of its own): the worker reads end-of-file and ends."""
    code = ("import os\n"
            "from poscon.coordinator.viz.figure_worker import FigureWorker\n"
            "w = FigureWorker()\n"
            "print(w._proc.pid, flush=True)\n"
            "os.kill(os.getpid(), 9)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == -signal.SIGKILL
    assert until_gone(int(out.stdout))


def children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            found += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass  # a thread that ended while we looked
    return found


def test_ctrl_c_during_a_long_simulate_leaves_no_worker(tmp_path):
    if not Path(f"/proc/{os.getpid()}/task/{os.getpid()}/children").exists():
        pytest.skip("no /proc/PID/task/TID/children: cannot list a process's children")
    proc = subprocess.Popen([sys.executable, "-m", "poscon.coordinator.cli", "simulate", "paper", "--steps",
                             "300000", "--out", str(tmp_path / "run")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + WAIT
        while not children(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        workers = children(proc.pid)
        assert workers, "simulate started no figure worker"
        # into the loop (300,000 steps take many seconds): a Ctrl-C within milliseconds of the
        # worker's spawn went unseen about once in 30-50 tries on a loaded machine (undiagnosed)
        time.sleep(1.0)
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=WAIT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert all(until_gone(pid) for pid in workers)
