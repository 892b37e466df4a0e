"""record.rundir: the four record files, written atomically, read back as they were written."""

from __future__ import annotations

import json

import pytest
from numpy.testing import assert_array_equal

from poscon.shared.errors import ScenarioError
from poscon.shared.model.seeded import initial_states
from poscon.shared.record.rundir import default_run_dir, read_run_dir, write_run_dir
from poscon.shared.sim.simulator import simulate

from .conftest import hand_design


def test_write_then_read_gives_the_run_back(tmp_path, paper):
    design = hand_design(paper, 0.3)
    traj = simulate(paper, design, steps=20, seed=4)
    summary = write_run_dir(tmp_path, paper, design, traj, extra_summary={"kind": "test"}, seed=4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["design.json", "scenario.toml", "summary.json",
                                                          "trajectory.npz"]
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert summary["kind"] == "test" and summary["steps"] == 20 and summary["mu"] == 0.3
    sc, d, back = read_run_dir(tmp_path)
    assert sc.steps == 20 and sc.switching.kind == paper.switching.kind
    x0, xs = initial_states(sc)  # the seeded draws are written out: no seed needed to replay
    want0, wants = initial_states(paper, 4)
    assert_array_equal(x0, want0)
    for i in xs:
        assert_array_equal(xs[i], wants[i])
    for fid, g in design.followers.items():
        assert_array_equal(d.followers[fid].K1, g.K1)
    for key, arr in traj.arrays().items():
        assert_array_equal(back.arrays()[key], arr, err_msg=key)


def test_missing_directory_and_fresh_names(tmp_path):
    with pytest.raises(ScenarioError, match="no such run directory"):
        read_run_dir(tmp_path / "absent")
    first = default_run_dir("simulate", "paper", tmp_path)
    assert first.name.startswith("simulate-paper-") and not first.exists()
    first.mkdir()
    second = default_run_dir("simulate", "paper", tmp_path)
    assert second != first and not second.exists()
