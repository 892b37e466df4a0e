"""Issue 11 acceptance: SIGKILL of the clock of a running ``poscon run`` at a random step.

The run directory stays readable up to at least the last flush seen before the kill, its values
equal ``poscon simulate`` over those steps bit for bit, every reader takes it, and no process of
the run (launcher, leader, followers) is left 2 * deadline + 2 s after the kill.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

import poscon
from poscon.shared.errors import ScenarioError
from poscon.shared.model.load import load_scenario
from poscon.shared.record.stream import StreamRecord, stream_path
from poscon.shared.record.trajectory import load_trajectory
from tests.test_runtime import CLI, WAIT, assert_exact, kill_run, run_processes, wait_gone

pytestmark = pytest.mark.slow

DEADLINE = 2.0


def flushed(out: Path) -> int:
    """The last step of the run's stream on disk (-1: none yet)."""
    try:
        with StreamRecord(stream_path(out)) as rec:
            return rec.K
    except ScenarioError:
        return -1


def clock_pid(run_id: str) -> int | None:
    for pid in run_processes(run_id):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"clock" in argv:
            return pid
    return None


def test_sigkill_of_the_clock_leaves_a_readable_record_and_no_process(tmp_path):
    sc = load_scenario("paper")
    target = int(np.random.default_rng().integers(300, 3000))  # the step to kill at: random
    run_id = "K" + uuid.uuid4().hex[:10]
    out = tmp_path / "run"
    p = subprocess.Popen(CLI + ["run", "paper", "--steps", "1000000", "--out", str(out), "--run-id", run_id,
                                "--rerun", "off", "--deadline", str(DEADLINE), "--quiet"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        end = time.monotonic() + WAIT
        seen = -1
        while time.monotonic() < end and seen < target:
            assert p.poll() is None, p.stderr.read().decode()
            seen = flushed(out)
            time.sleep(0.02)  # polling the run directory, not synchronizing with the run
        assert seen >= target, f"the run did not reach step {target} within {WAIT} s"
        pid = clock_pid(run_id)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        killed = time.monotonic()
        left = wait_gone(run_id, 2 * DEADLINE + 2.0)
        gone_after = time.monotonic() - killed
        assert left == [], f"processes of the run left {gone_after:.1f} s after the clock's SIGKILL: {left}"
        traj = load_trajectory(out)
        assert traj.steps >= seen, (traj.steps, seen)
        assert_exact(out, sc)  # the simulator's first traj.steps steps, every array, every bit
        assert json.loads((out / "summary.json").read_text())["status"] == "running"  # never finished
        run = poscon.open_run(out)
        assert run.steps == traj.steps and run.scenario.name == "paper"
        replayed = poscon.simulate(run.scenario, design=run.design, steps=run.steps, faults_from=out)
        for key, v in traj.arrays().items():
            np.testing.assert_array_equal(replayed.arrays()[key], v, err_msg=key, strict=True)
    finally:
        kill_run(p, run_id)
        p.stderr.close()


def agent_pid(run_id: str, fid: int) -> int | None:
    for pid in run_processes(run_id):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"follower" in argv and b"--id" in argv and argv[argv.index(b"--id") + 1] == str(fid).encode():
            return pid
    return None


def test_a_dead_agent_the_clock_does_not_see_is_named_by_the_launcher_which_stops_the_run(tmp_path):
    """The launcher's own safeguard: a follower dies while the clock cannot act (stopped with
    SIGSTOP); deadline + 3 s later the launcher ends the run itself, exit 1, naming the follower
    and how it ended, and nothing of the run is left."""
    deadline = 1.0
    run_id = "D" + uuid.uuid4().hex[:10]
    out = tmp_path / "run"
    p = subprocess.Popen(CLI + ["run", "paper", "--steps", "1000000", "--out", str(out), "--run-id", run_id,
                                "--rerun", "off", "--deadline", str(deadline), "--quiet"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        end = time.monotonic() + WAIT
        while time.monotonic() < end and flushed(out) < 50:
            assert p.poll() is None, p.stderr.read().decode()
            time.sleep(0.02)  # polling the run directory, not synchronizing with the run
        clock, follower = clock_pid(run_id), agent_pid(run_id, 3)
        assert clock is not None and follower is not None
        os.kill(clock, signal.SIGSTOP)
        os.kill(follower, signal.SIGKILL)
        rc = p.wait(timeout=deadline + 3.0 + 20.0)  # + the launcher's bounded teardown
        err = p.stderr.read().decode()
        assert rc == 1, err
        assert "follower 3 (signal 9) ended and the clock did not end the run within 4 s; stopping it" in err, err
        assert wait_gone(run_id, 10.0) == []
    finally:
        kill_run(p, run_id)
        p.stderr.close()
