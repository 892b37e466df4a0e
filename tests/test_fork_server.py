"""``poscon run --spawn fork``: the agents forked by one preloaded process
(``poscon.agents.forkserver``) instead of each exec'd.

Real processes throughout: the fork server's protocol with real ``poscon follower`` and ``leader``
commands (exit codes, signals, its end), and whole runs that must equal, bit for bit, the same run
exec'd and the simulator, with a planned crash and restart, a follower killed by hand, and Ctrl-C.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from poscon.coordinator.runtime.faults import run_realization
from poscon.coordinator.runtime.forked import ForkServerClient
from poscon.shared.model.dump import dumps_scenario
from poscon.shared.model.faults import load_faults
from poscon.shared.model.gains import read_design
from poscon.shared.model.load import load_scenario
from poscon.shared.record.trajectory import load_trajectory
from poscon.shared.sim.simulator import simulate
from poscon.shared.theory.generate import generate_scenario
from tests.memory_run import assert_prefix_of
from tests.test_runtime import CLI, assert_exact, assert_same_record, launch, run_processes, summary, wait_gone

pytestmark = pytest.mark.slow


def comm(pid: int) -> str:
    return Path(f"/proc/{pid}/comm").read_text().strip()


@pytest.fixture
def server():
    """A fork server started as the launcher starts it (its own process group here)."""
    run_id = "F" + uuid.uuid4().hex[:10]
    client = ForkServerClient(lambda cmd: subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                                           process_group=0), run_id)
    try:
        yield client
    finally:
        client.close(timeout=10)
        assert client.proc.returncode is not None
        assert wait_gone(run_id, 5) == []


def test_the_fork_server_passes_on_exit_codes_names_and_signals(server, tmp_path):
    helped = server.spawn("follower 1", ["follower", "--help"])
    assert helped.wait(timeout=30) == 0
    bad = server.spawn("follower 7", ["follower", str(tmp_path / "missing.toml"), "--id", "7"])
    assert bad.wait(timeout=30) == 2  # poscon's "bad input" code, as when exec'd
    other = server.spawn("clock", ["clock", "paper"])
    assert other.wait(timeout=30) == 2  # it forks agents only
    # a leader waiting for a clock that never comes: alive until signalled
    waiting = server.spawn("leader", ["leader", "paper", "--connect", "tcp/127.0.0.1:9", "--run-id", "x"])
    assert waiting.poll() is None
    end = time.monotonic() + 10
    while comm(waiting.pid) != "leader" and time.monotonic() < end:
        time.sleep(0.05)  # polling the process table for the child's rename
    assert comm(waiting.pid) == "leader"
    assert os.getppid() != waiting.pid and waiting.pid != server.proc.pid
    with pytest.raises(subprocess.TimeoutExpired):
        waiting.wait(timeout=0.3)
    waiting.send_signal(signal.SIGKILL)
    assert waiting.wait(timeout=10) == -signal.SIGKILL
    assert waiting.poll() == -signal.SIGKILL


def test_the_end_of_its_input_ends_the_fork_server_and_its_children(server):
    kids = [server.spawn(f"leader {i}", ["leader", "paper", "--connect", "tcp/127.0.0.1:9", "--run-id", "x"])
            for i in range(3)]
    assert all(k.poll() is None for k in kids)
    server.close(timeout=20)
    assert server.proc.returncode == 0
    for k in kids:  # reaped by the fork server, which reported each exit before its own
        assert k.wait(timeout=5) != 0
        assert not Path(f"/proc/{k.pid}").exists()


def test_the_fork_server_preloads_no_solver_and_no_viewer():
    code = ("import sys; from poscon.agents.forkserver import preload; preload(); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'cvxpy', 'scipy', 'rerun', 'matplotlib'}));"
            "print(sorted(m for m in sys.modules if m.startswith('poscon.coordinator')))")
    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert cp.returncode == 0, cp.stderr
    assert cp.stdout.split("\n")[:2] == ["[]", "[]"], cp.stdout


# -- whole runs ----------------------------------------------------------------------------------

PLAN = ('[[fault]]\nkind = "crash"\nagent = 2\nstep = 60\nrestart_after = 30\n'
        '[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.2\n'
        '[[fault]]\nkind = "delay"\nlinks = [[1, 3]]\nd = 2\n')


@pytest.mark.parametrize("mode", ["peer", "router"])
def test_a_forked_run_equals_the_exec_run_and_the_simulator(tmp_path, mode):
    """A generated scenario (random switching, output feedback) with a planned crash of follower 2
    and its restart, random drops and a delay: forked and exec'd runs hold the same record, bit for
    bit, and it is the simulator's under the plan."""
    sc = generate_scenario(7, seed=11, switching="random", dwell=5, controller="output")
    path = tmp_path / "gen.toml"
    path.write_text(dumps_scenario(sc))
    sc = load_scenario(path)
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    args = (str(path), "--steps", "200", "--seed", "4", "--faults", str(plan), "--mode", mode)
    cp, forked, _ = launch(tmp_path, *args, "--spawn", "fork")
    assert cp.returncode == 0, cp.stderr
    cp2, execd, _ = launch(tmp_path, *args, "--spawn", "exec")
    assert cp2.returncode == 0, cp2.stderr
    assert_same_record(forked, execd)
    traj = load_trajectory(forked)
    assert traj.arrays()["fault_absent"].tolist() == [[2, 60, 90]]
    real = run_realization(load_faults(plan, sc), sc, 200, 4)
    assert_prefix_of(traj, simulate(sc, read_design(forked / "design.json", sc), steps=200, seed=4, faults=real))
    assert summary(forked)["status"] == "ok"


def test_the_paper_forked_reproduces_the_simulator(tmp_path):
    cp, out, _ = launch(tmp_path, "paper", "--steps", "300", "--spawn", "fork", "--transport", "tcp")
    assert cp.returncode == 0, cp.stderr
    assert_exact(out, load_scenario("paper"))


def forked_agents(run_id: str) -> dict[str, int]:
    """name -> pid of the run's forked agents (the fork server's children, named after them)."""
    pids = run_processes(run_id)
    return {comm(p): p for p in pids if comm(p).startswith(("follower", "leader"))}


@contextlib.contextmanager
def started_run(tmp_path: Path, prefix: str, *args: str) -> Iterator[tuple[subprocess.Popen, str, Path]]:
    """``poscon run ARGS`` of a million steps, past its first progress line: (launcher, run id,
    run directory). On the way out nothing of the run is left (the launcher killed if it still
    runs, then whatever of the run remains)."""
    run_id = prefix + uuid.uuid4().hex[:10]
    out = tmp_path / "run"
    p = subprocess.Popen(CLI + ["run", *args, "--steps", "1000000", "--out", str(out), "--run-id", run_id,
                                "--rerun", "off"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in p.stderr:
            if line.startswith("step "):
                break
        yield p, run_id, out
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
        p.stdout.close()
        p.stderr.close()
        for pid in run_processes(run_id):
            os.kill(pid, signal.SIGKILL)


def test_a_forked_follower_killed_by_hand_ends_the_run_naming_it(tmp_path):
    with started_run(tmp_path, "K", "paper-repaired", "--spawn", "fork", "--deadline", "2") as (p, run_id, out):
        agents = forked_agents(run_id)
        assert sorted(agents) == [f"follower {i}" for i in range(1, 6)] + ["leader"], agents
        os.kill(agents["follower 3"], signal.SIGKILL)
        stdout, stderr = p.communicate(timeout=60)
        assert wait_gone(run_id, 10) == [], "processes left behind"
    assert p.returncode == 1, stderr
    s = summary(out)
    assert s["status"] == "aborted" and s["error"]["agent"] == "follower 3", s.get("error")
    assert_exact(out, load_scenario("paper-repaired"))  # the partial record: the simulator's first steps


def test_ctrl_c_of_a_forked_run_leaves_no_process_behind(tmp_path):
    with started_run(tmp_path, "C", "paper", "--spawn", "fork") as (p, run_id, out):
        assert len(forked_agents(run_id)) == 6, "the run did not start"
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=30)
        assert p.returncode == 130
        assert wait_gone(run_id, 5) == []
    s = summary(out)
    assert s["status"] == "aborted" and s["runtime"]["last_complete_step"] >= 0
    assert all(np.isfinite(f.w).all() for f in load_trajectory(out).followers.values())


@pytest.mark.parametrize("spawn", ["exec", "fork"])
def test_a_launcher_killed_outright_leaves_no_process_behind(tmp_path, spawn):
    """SIGKILL of ``poscon run`` itself (no clean-up of its own runs): its exec'd children get
    SIGTERM by their parent-death signal; forked agents are ended by the fork server, whose
    requests pipe closes with the launcher."""
    with started_run(tmp_path, "D", "paper", "--spawn", spawn) as (p, run_id, _):
        assert len(run_processes(run_id)) >= 7, "the run did not start"
        p.kill()
        p.wait(timeout=10)
        left = wait_gone(run_id, 15)
        assert left == [], f"left behind: {left}"
