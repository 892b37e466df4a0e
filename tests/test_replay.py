"""coordinator/replay.py: a recorded run streamed again gives the recording a live run gives."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from poscon.coordinator.viz import replay
from poscon.coordinator.viz.sink import RerunOptions, RerunSink
from poscon.shared.record.trajectory import load_trajectory, write_run_dir

from .conftest import hand_design
from .test_rerun_sink import (SERVER_DEADLINE, assert_matches, feed, free_port, read_recording, rerun_server,
                              verify, wait_for_rows)

pytest.importorskip("rerun")


@pytest.fixture(scope="module")
def run_dir(paper, tmp_path_factory):
    from poscon.shared.sim.simulator import simulate

    design = hand_design(paper, 0.3)
    traj = simulate(paper, design)
    d = tmp_path_factory.mktemp("run")
    write_run_dir(d, paper, design, traj, extra_summary={"kind": "simulate"})
    return d


def test_step_inputs_give_back_every_array(run_dir):
    traj = load_trajectory(run_dir)
    inputs = replay.step_inputs(traj)
    T = traj.steps
    assert [k for k, *_ in inputs] == list(range(T + 1))
    assert [s for _, s, *_ in inputs] == [int(v) for v in traj.sigma] + [None]
    for fid, f in traj.followers.items():
        np.testing.assert_array_equal(np.stack([d[fid]["x"] for *_, d in inputs]), f.x)
        np.testing.assert_array_equal(np.stack([d[fid]["y"] for *_, d in inputs])[:, 0], f.y)
        np.testing.assert_array_equal(np.stack([d[fid]["u"] for *_, d in inputs[:-1]])[:, 0], f.u)
        assert inputs[-1][3][fid]["u"] is None


def test_replay_streams_what_the_live_sink_streams(paper, run_dir, tmp_path):
    """Replay into a real server and into replay.rrd; a direct feed of the same trajectory into a
    sink gives the same content (and both equal the trajectory's arrays)."""
    sc, traj = paper, load_trajectory(run_dir)
    T = traj.steps
    with rerun_server(tmp_path) as (url, server_file, _):
        rc = replay.main([str(run_dir), "--rerun", "connect", url, "--rerun", "save"])
        assert rc == 0
        live = wait_for_rows(server_file, "followers/5/observer_error", T + 1, time.monotonic() + SERVER_DEADLINE)
    saved_path = run_dir / "replay.rrd"
    assert verify(saved_path).returncode == 0
    saved = read_recording(saved_path)
    direct_path = tmp_path / "direct.rrd"
    sink = RerunSink(RerunOptions(modes=("save",), save_path=direct_path), sc, hand_design(sc, 0.3), {})
    feed(sink, traj)
    sink.close()
    direct = read_recording(direct_path)
    for rec in (live, saved, direct):
        assert_matches(rec, sc, traj)
    assert saved.keys() == direct.keys() == live.keys()
    for ent in direct:
        assert saved[ent] == direct[ent] == live[ent], ent


def test_cli_replay_paces_and_reports(run_dir):
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "poscon.coordinator.cli", "replay", str(run_dir),
                        "--rerun", "save", "--rate", "1000"], capture_output=True, text=True, timeout=120)
    elapsed = time.monotonic() - t
    assert p.returncode == 0, p.stderr
    assert "201 steps of paper streamed" in p.stdout
    assert elapsed >= 0.2  # 201 steps at 1,000 steps/s
    assert verify(run_dir / "replay.rrd").returncode == 0


def test_cli_replay_errors(tmp_path):
    p = subprocess.run([sys.executable, "-m", "poscon.coordinator.cli", "replay", str(tmp_path / "nope")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "no such run directory" in p.stderr
    p = subprocess.run([sys.executable, "-m", "poscon.coordinator.cli", "replay", str(tmp_path), "--rate", "0"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--rate" in p.stderr


def test_replay_into_no_viewer_fails_fast(run_dir):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "poscon.coordinator.cli", "replay", str(run_dir), "--rerun", "connect", url],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "no Rerun viewer is listening" in p.stderr
    assert time.monotonic() - t < 20
