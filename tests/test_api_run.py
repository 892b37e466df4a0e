"""``poscon.run`` (real processes over Zenoh), ``poscon.open_run`` and ``poscon.replay``: a run
started from Python equals ``poscon.simulate`` bit for bit, and every run directory reads back."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys

import pytest
from numpy.testing import assert_array_equal

import poscon


def assert_same_arrays(a: poscon.Trajectory, b: poscon.Trajectory) -> None:
    aa, bb = a.arrays(), b.arrays()
    assert sorted(aa) == sorted(bb)
    for key in aa:
        assert_array_equal(aa[key], bb[key], err_msg=key)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_run_from_python_equals_simulate_bit_for_bit(tmp_path):
    traj = poscon.run("paper", steps=60, seed=4, out=tmp_path / "run", rerun="off")
    assert_same_arrays(traj, poscon.simulate("paper", steps=60, seed=4))
    assert traj.run_dir == tmp_path / "run" and traj.summary()["complete"] is True
    rt = traj.runtime
    assert rt["last_complete_step"] == 60 and rt["agents"] == 6 and rt["steps_per_s"] > 0
    again = poscon.open_run(tmp_path / "run")
    assert_same_arrays(again, traj)
    assert again.summary() == json.loads((tmp_path / "run" / "summary.json").read_text())


@pytest.mark.slow
def test_run_of_a_what_if_variant(tmp_path):
    """A Scenario object (not a file) reaches the processes, and the variant is what runs."""
    sc = poscon.load("paper-repaired").replace(mu=0.1)
    traj = poscon.run(sc, steps=40, out=tmp_path / "run", rerun="off", window=1)
    assert traj.design.mu == 0.1 and traj.scenario.mu == 0.1
    assert_same_arrays(traj, poscon.simulate(sc, steps=40))
    assert traj.runtime["window"] == 1


@pytest.mark.slow
def test_run_under_a_fault_plan_equals_simulate_under_it(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text('[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.3\n', encoding="utf-8")
    traj = poscon.run("paper-repaired", steps=60, faults=plan, out=tmp_path / "run", rerun="off")
    assert traj.faults is not None and len(traj.faults["fault_drops"]) > 0
    assert_same_arrays(traj, poscon.simulate("paper-repaired", steps=60, faults=plan))


def test_bad_run_input_is_refused_before_anything_starts(tmp_path):
    with pytest.raises(poscon.ScenarioError, match="^window: must be in 1..256, found 0$"):
        poscon.run("paper", window=0, out=tmp_path / "x")
    with pytest.raises(poscon.ScenarioError, match="invalid choice: 'bogus'"):
        poscon.run("paper", mode="bogus", out=tmp_path / "x")
    with pytest.raises(poscon.ScenarioError, match="no such scenario file"):
        poscon.run("no-such-scenario", out=tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_open_run_round_trips_a_simulate_directory(tmp_path):
    written = poscon.simulate("paper", steps=50, seed=7, controller="state", out=tmp_path / "r", figures=False)
    back = poscon.open_run(tmp_path / "r")
    assert_same_arrays(back, written)
    assert back.summary() == written.summary()
    assert (back.scenario.name, back.scenario.steps, back.scenario.seed, back.scenario.controller) == \
        ("paper", 50, 7, "state")
    assert_array_equal(back.scenario.leader.x, written.x0[0])  # the seeded choices are written out
    for fid in written.ids:
        assert_array_equal(back.scenario.follower(fid).x, written.x[fid][0])
        assert_array_equal(back.design.followers[fid].K1, written.design.followers[fid].K1)
    assert back.design.mu == written.design.mu
    # the copy runs again to the same arrays, from the directory alone
    assert_same_arrays(poscon.simulate(back.scenario, design=back.design), written)


@pytest.mark.slow
def test_open_run_reads_an_interrupted_run_as_its_prefix(tmp_path):
    """Ctrl-C during ``poscon run``: the partial record reads back, and its steps are the run's."""
    p = subprocess.Popen([sys.executable, "-m", "poscon.coordinator.cli", "run", "paper", "--steps", "100000",
                          "--rate", "200", "--out", str(tmp_path / "run"), "--rerun", "off"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in p.stderr:  # the launcher reports progress once the steps run
            if line.startswith("step "):
                break
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130
    part = poscon.open_run(tmp_path / "run")
    s = part.summary()
    assert s["complete"] is False and s["planned_steps"] == 100000 and 0 < part.steps < 100000
    assert_same_arrays(part, poscon.simulate("paper", steps=part.steps))


def test_open_run_reads_a_record_cut_short_before_its_summary(tmp_path):
    written = poscon.simulate("paper-repaired", steps=20, out=tmp_path / "r", figures=False)
    (tmp_path / "r" / "summary.json").unlink()
    back = poscon.open_run(tmp_path / "r")
    assert back.record is None and back.runtime is None
    assert back.summary()["max_final_abs_error"] == written.summary()["max_final_abs_error"]
    with pytest.raises(poscon.ScenarioError, match="no such run directory"):
        poscon.open_run(tmp_path / "nothing")


def test_replay_saves_a_recording_and_names_a_missing_viewer(tmp_path):
    poscon.simulate("paper", steps=20, out=tmp_path / "r", figures=False)
    poscon.replay(tmp_path / "r", rerun="save")
    assert (tmp_path / "r" / "replay.rrd").stat().st_size > 0
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    with pytest.raises(poscon.RunError, match=re.escape(f"no Rerun viewer is listening at {url}: start one")):
        poscon.replay(tmp_path / "r", rerun=f"connect {url}")
    with pytest.raises(poscon.ScenarioError, match="^rate: must be > 0 steps/s, found -1.0$"):
        poscon.replay(tmp_path / "r", rate=-1.0, rerun="save")
