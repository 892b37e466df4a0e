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


def test_a_faulty_run_keeps_its_plan_and_realization(tmp_path, paper):
    import numpy as np

    from poscon.shared.model.fault_realization import RECORD_KEYS, realize
    from poscon.shared.model.faults import parse_faults
    from poscon.shared.model.scenario import Graph
    from poscon.shared.model.seeded import switching_signal
    from poscon.shared.record.rundir import faults_from_run_dir

    plan = parse_faults([{"kind": "bernoulli", "links": "all", "p": 0.4},
                         {"kind": "crash", "agent": 4, "step": 6, "restart_after": 5}], "plan.toml", paper)
    sc = paper.replace(faults=plan)
    design = hand_design(sc, 0.3)
    real = realize(plan, sc, switching_signal(sc, 30, 4), 4)
    traj = simulate(sc, design, steps=30, seed=4, faults=real)
    summary = write_run_dir(tmp_path, sc, design, traj, extra_summary={"faults": {"drops": len(real.drops)}}, seed=4)
    assert json.loads((tmp_path / "summary.json").read_text())["faults"] == {"drops": len(real.drops)} == summary["faults"]
    with np.load(tmp_path / "trajectory.npz") as z:
        for key in RECORD_KEYS:
            assert_array_equal(z[key], real.arrays()[key])
            assert z[key].dtype == np.int64
    sc2, _, back = read_run_dir(tmp_path)
    assert sc2.faults.faults == plan.faults
    for key in RECORD_KEYS:
        assert_array_equal(back.faults[key], real.arrays()[key])
    again = faults_from_run_dir(tmp_path, sc2, back.sigma)
    for key in RECORD_KEYS:
        assert_array_equal(again.arrays()[key], real.arrays()[key])
    # the record checked against the scenario it is replayed with: named file, array and row
    other = paper.with_changes(graphs=(paper.graphs[0], Graph("G2", (), (1,))))
    with pytest.raises(ScenarioError) as e:
        faults_from_run_dir(tmp_path, other, back.sigma)
    assert e.value.where.startswith(str(tmp_path / "trajectory.npz")) and "not in use" in e.value.problem
