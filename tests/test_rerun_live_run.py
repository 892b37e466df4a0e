"""End to end: a real distributed run (leader, 5 followers and the clock as processes over Zenoh)
streams into a real ``rerun --serve-grpc`` server; what the server received and the run's own
run.rrd both equal the run's trajectory.npz, bit for bit."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from poscon.shared.record.rundir import read_run_dir

from .rerun_support import SERVER_DEADLINE, assert_live_and_saved_match, free_port, rerun_server, wait_for_rows


def poscon_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "poscon.coordinator.cli", *args]


def assert_run_streamed(out: Path, server_file: Path) -> None:
    """Once the server has every step of the run in ``out``: live and saved equal the record."""
    sc, _, traj = read_run_dir(out)
    live = wait_for_rows(server_file, "followers/5/observer_error", traj.steps + 1, time.monotonic() + SERVER_DEADLINE)
    assert_live_and_saved_match(live, out, sc, traj)


@pytest.mark.slow
def test_poscon_clock_streams_live_and_saves(tmp_path):
    """The clock of a real distributed run (leader and 5 followers as processes over Zenoh on
    loopback) streams into a real server; live stream and run.rrd equal trajectory.npz."""
    out, port = tmp_path / "run", free_port()
    run_id = f"rerun{port}"
    procs: list[subprocess.Popen] = []
    with rerun_server(tmp_path) as (url, server_file, _):
        try:
            clock = subprocess.Popen(poscon_cmd("clock", "paper", "--out", str(out), "--listen", f"tcp/127.0.0.1:{port}",
                                                "--run-id", run_id, "--rerun", "connect", url, "--rerun", "save"),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            procs.append(clock)
            net = ["--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0", "--run-id", run_id]
            procs.append(subprocess.Popen(poscon_cmd("leader", "paper", *net),
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            for i in range(1, 6):
                procs.append(subprocess.Popen(poscon_cmd("follower", "paper", "--id", str(i), *net),
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            _, err = clock.communicate(timeout=120)
            assert clock.returncode == 0, err[-3000:]
            for p in procs[1:]:
                p.wait(timeout=30)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                p.wait(timeout=10)
        assert_run_streamed(out, server_file)


@pytest.mark.slow
def test_poscon_run_streams_live_and_saves(tmp_path):
    out = tmp_path / "run"
    with rerun_server(tmp_path) as (url, server_file, _):
        p = subprocess.run(poscon_cmd("run", "paper", "--out", str(out), "--rerun", "connect", url, "--rerun", "save"),
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stdout + p.stderr
        assert_run_streamed(out, server_file)


@pytest.mark.slow
def test_poscon_run_under_faults_records_what_replay_shows(tmp_path):
    """A distributed run under a drop plan: its run.rrd shows the links leaving the graph and
    coming back as the fault record says, and `poscon replay` of the run directory records the
    same thing, entity by entity."""
    from .rerun_support import assert_matches, expected_graph, read_recording, verify

    plan = tmp_path / "plan.toml"
    plan.write_text('[[fault]]\nkind = "drop"\nlinks = [[2, 3]]\nboth = true\nfrom = 25\nto = 45\n\n'
                    '[[fault]]\nkind = "bernoulli"\nlinks = [[4, 5], [0, 5], [0, 3]]\np = 0.3\nfrom = 60\nto = 120\n')
    out = tmp_path / "run"
    p = subprocess.run(poscon_cmd("run", "paper", "--faults", str(plan), "--out", str(out)),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    p = subprocess.run(poscon_cmd("replay", str(out), "--rerun", "save"), capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    sc, _, traj = read_run_dir(out)
    assert traj.faults is not None and len(traj.faults["fault_drops"]) > 0
    assert verify(out / "run.rrd").returncode == 0
    live, replayed = read_recording(out / "run.rrd"), read_recording(out / "replay.rrd")
    assert_matches(live, sc, traj)
    assert len(expected_graph(sc, traj)) > 20  # the drops are drawn, not only the switches
    assert live.keys() == replayed.keys()
    for ent in live:
        assert live[ent] == replayed[ent], ent
