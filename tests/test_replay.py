"""coordinator/viz/replay.py: a recorded run streamed again gives the recording a live run gives."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from poscon.coordinator.viz import replay
from poscon.coordinator.viz.options import RerunOptions
from poscon.coordinator.viz.sink import RerunSink
from poscon.shared.errors import ScenarioError
from poscon.shared.record.rows import Shapes
from poscon.shared.record.rundir import write_run_dir
from poscon.shared.record.trajectory import load_trajectory, trajectory_from_rows

from .conftest import hand_design
from .rerun_support import (SERVER_DEADLINE, assert_matches, feed, free_port, read_recording, rerun_server,
                            verify, wait_for_rows)


@pytest.fixture(scope="module")
def run_dir(paper, tmp_path_factory):
    from poscon.shared.sim.simulator import simulate

    design = hand_design(paper, 0.3)
    traj = simulate(paper, design)
    d = tmp_path_factory.mktemp("run")
    write_run_dir(d, paper, design, traj, extra_summary={"kind": "simulate"})
    return d


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "poscon.coordinator.cli", "replay", *args],
                          capture_output=True, text=True, timeout=120)


def test_record_rows_give_back_every_array(paper, run_dir):
    """Packed into rows and cut out again (``trajectory_from_rows``, the recorder's way): the
    trajectory, bit for bit; u of step T is NaN and sigma of step T is -1."""
    traj = load_trajectory(run_dir)
    shapes = Shapes.of(paper)
    rec = replay.record_rows(traj, shapes)
    T = traj.steps
    np.testing.assert_array_equal(rec.sigma, np.append(traj.sigma, -1))
    np.testing.assert_array_equal(rec.x0, traj.x0)
    back = trajectory_from_rows(shapes, paper.leader.C, rec.sigma[:T], rec.x0, rec.rows, traj.graph_names)
    for fid, f in traj.followers.items():
        assert rec.rows[fid].shape == (T + 1, shapes.row_width(fid))
        assert np.isnan(shapes.split(fid, rec.rows[fid]).u[T]).all()
        g = back.followers[fid]
        for name in ("x", "w", "y", "e", "u", "eta"):
            np.testing.assert_array_equal(getattr(g, name), getattr(f, name), err_msg=f"follower {fid} {name}")
    np.testing.assert_array_equal(back.y0, traj.y0)


def test_record_rows_refuse_a_trajectory_of_another_scenario(paper, run_dir):
    traj = load_trajectory(run_dir)
    other = Shapes(n0=paper.leader.n, q=paper.leader.q, output_feedback=True,
                   followers={i: (n + 1, m) for i, (n, m) in Shapes.of(paper).followers.items()})
    with pytest.raises(ScenarioError, match="follower 1: rows of shape"):
        replay.record_rows(traj, other)
    fewer = Shapes(n0=paper.leader.n, q=paper.leader.q, output_feedback=True, followers={1: (3, 1)})
    with pytest.raises(ScenarioError, match="not the scenario's"):
        replay.record_rows(traj, fewer)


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
    feed(sink, traj, sc)
    sink.close()
    direct = read_recording(direct_path)
    for rec in (live, saved, direct):
        assert_matches(rec, sc, traj)
    assert saved.keys() == direct.keys() == live.keys()
    for ent in direct:
        assert saved[ent] == direct[ent] == live[ent], ent


def test_replay_waits_for_its_outputs_rather_than_drop(paper, run_dir, tmp_path):
    """A replay may wait, a run may not: with room for two blocks only, every step still arrives."""
    traj = load_trajectory(run_dir)
    opts = RerunOptions(modes=("save",), save_path=tmp_path / "r.rrd", block_steps=8, max_pending=2)
    sink = RerunSink(opts, paper, hand_design(paper, 0.3), {})
    n = replay.replay(sink, replay.record_rows(traj, Shapes.of(paper)))
    sink.close()
    assert n == traj.steps + 1
    assert sink.stats()["channels"]["save"]["dropped_steps"] == 0 and sink.failures() == []
    assert_matches(read_recording(tmp_path / "r.rrd"), paper, traj)


def test_cli_replay_paces_and_reports(run_dir):
    t = time.monotonic()
    p = cli(str(run_dir), "--rerun", "save", "--rate", "1000")
    elapsed = time.monotonic() - t
    assert p.returncode == 0, p.stderr
    assert "201 steps of paper streamed" in p.stdout
    assert elapsed >= 0.2  # 201 steps at 1,000 steps/s
    assert verify(run_dir / "replay.rrd").returncode == 0


def test_cli_replay_errors(tmp_path):
    p = cli(str(tmp_path / "nope"))
    assert p.returncode == 2 and "no such run directory" in p.stderr
    p = cli(str(tmp_path), "--rate", "0")
    assert p.returncode == 2 and "--rate" in p.stderr


def test_replay_into_no_viewer_fails_fast(run_dir):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    t = time.monotonic()
    p = cli(str(run_dir), "--rerun", "connect", url)
    assert p.returncode == 1 and "no Rerun viewer is listening" in p.stderr
    assert time.monotonic() - t < 20


def test_a_save_that_fails_is_an_error(run_dir, tmp_path):
    """replay.rrd cannot be written (a directory is in the way): exit 1, the message names the
    output, and no success line."""
    d = tmp_path / "run"
    shutil.copytree(run_dir, d, ignore=shutil.ignore_patterns("*.rrd"))
    (d / "replay.rrd").mkdir()
    p = cli(str(d), "--rerun", "save")
    assert p.returncode == 1, p.stdout + p.stderr
    assert f"Rerun output failed: save ({d / 'replay.rrd'}): could not start" in p.stderr
    assert "streamed" not in p.stdout
