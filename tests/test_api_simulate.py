"""``poscon.simulate`` and ``poscon.Trajectory``: the command line's run directory bit for bit,
named access to the same arrays, the summary, the long pandas table and the figures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_array_equal

import poscon
from poscon.coordinator.cli import main as cli

SIGNALS = ("x", "w", "y", "e", "u", "eta")


def assert_same_npz(a: Path, b: Path) -> None:
    with np.load(a) as za, np.load(b) as zb:
        assert sorted(za.files) == sorted(zb.files)
        for key in za.files:
            assert_array_equal(za[key], zb[key], err_msg=key)


@pytest.mark.parametrize("api,argv", [
    ({"steps": 60, "seed": 4}, ["--steps", "60", "--seed", "4"]),
    ({"steps": 30, "controller": "state"}, ["--steps", "30", "--controller", "state"]),
])
def test_api_and_command_line_write_the_same_run_directory(tmp_path, api, argv):
    traj = poscon.simulate("paper", **api, out=tmp_path / "api", figures=False)
    assert cli(["simulate", "paper", *argv, "--no-figures", "--out", str(tmp_path / "cli")]) == 0
    assert_same_npz(tmp_path / "api" / "trajectory.npz", tmp_path / "cli" / "trajectory.npz")
    for name in ("summary.json", "scenario.toml", "design.json"):
        assert (tmp_path / "api" / name).read_bytes() == (tmp_path / "cli" / name).read_bytes(), name
    assert traj.run_dir == tmp_path / "api"
    assert traj.summary() == json.loads((tmp_path / "api" / "summary.json").read_text())


def test_in_memory_equals_written(tmp_path):
    d = poscon.design("paper-repaired", out=tmp_path / "d.json")
    a = poscon.simulate("paper-repaired", steps=80, design=d)
    b = poscon.simulate("paper-repaired", steps=80, design=tmp_path / "d.json", out=tmp_path / "run", figures=False)
    assert a.run_dir is None and a.record is None
    for key, value in a.arrays().items():
        assert_array_equal(value, b.arrays()[key], err_msg=key)
    written = b.summary()
    computed = a.summary()
    assert {k: written[k] for k in computed} == computed  # written adds only kind and seed
    assert set(written) - set(computed) == {"kind", "seed"}


def test_named_access_is_the_record_itself():
    traj = poscon.simulate("paper-repaired", steps=40, seed=2)
    T = traj.steps
    assert T == 40 and traj.k.shape == (T + 1,) and traj.sigma.shape == (T,) and traj.x0.shape == (T + 1, 3)
    assert list(traj.x) == list(traj.ids) == [1, 2, 3, 4, 5] and len(traj.e) == 5
    for fid, f in traj.followers.items():
        for s in SIGNALS:
            assert getattr(traj, s)[fid] is getattr(f, s)  # no copy
        assert traj.x[fid].shape == (T + 1, traj.scenario.follower(fid).n) and traj.u[fid].shape == (T,)
        assert_array_equal(traj.e[fid], traj.y[fid] - traj.y0)  # e_i = y_i - y0
    assert traj.scenario.steps == 40 and traj.scenario.seed == 2
    with pytest.raises(KeyError, match="no follower 9"):
        traj.x[9]
    state = poscon.simulate("paper-repaired", steps=5, controller="state")
    assert len(state.eta) == 0 and state.scenario.controller == "state"
    with pytest.raises(KeyError, match="no eta: it exists under output feedback only"):
        state.eta[1]


def test_to_pandas_long_format_holds_every_value():
    traj = poscon.simulate("paper", steps=12)
    df = traj.to_pandas()
    assert list(df.columns) == ["step", "agent", "signal", "component", "value"]
    sizes = traj.x0.size + traj.y0.size + sum(getattr(f, s).size for f in traj.followers.values() for s in SIGNALS)
    assert len(df) == sizes
    for fid in traj.ids:
        for s in SIGNALS:
            part = df[(df.agent == fid) & (df.signal == s)].sort_values(["step", "component"])
            a = getattr(traj, s)[fid]
            assert_array_equal(part["value"].to_numpy().reshape(len(a), -1), a.reshape(len(a), -1))
            assert part["step"].max() == len(a) - 1
    lead = df[(df.agent == 0) & (df.signal == "x")]
    assert_array_equal(lead.sort_values(["step", "component"])["value"].to_numpy().reshape(-1, 3), traj.x0)


def test_to_pandas_names_the_extra_when_pandas_is_missing():
    code = ("import sys\nsys.modules['pandas'] = None\nimport poscon\n"
            "t = poscon.simulate('paper', steps=3)\n"
            "try:\n    t.to_pandas()\nexcept ImportError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "Trajectory.to_pandas needs pandas, an optional extra: pip install 'poscon[pandas]'"


def test_plot_returns_the_figures_by_name():
    from matplotlib.figure import Figure

    traj = poscon.simulate("paper", steps=30)
    figs = traj.plot()
    assert list(figs) == ["observer_error", "observer_state", "tracking_error", "plant_state", "outputs", "min_state"]
    assert all(isinstance(f, Figure) for f in figs.values())
    ax = figs["plant_state"].axes[0]
    assert "state of follower 2" in ax.get_title() and len(ax.lines) >= 3  # x_2 has 3 components
    assert list(traj.plot(("outputs",), focus=3)) == ["outputs"]


def test_simulate_prints_why_a_run_of_paper_looks_failed(tmp_path, capsys):
    assert cli(["simulate", "paper", "--steps", "20", "--no-figures", "--out", str(tmp_path / "a")]) == 0
    lines = capsys.readouterr().out.splitlines()
    why = [i for i, line in enumerate(lines) if line.startswith("why: ")]
    assert len(why) == 1 and lines[why[0] - 1].startswith("lyapunov:")
    assert "published gains" in lines[why[0]] and "`poscon check paper`" in lines[why[0]]
    assert "`paper-repaired`" in lines[why[0]]
    assert cli(["simulate", "paper-repaired", "--steps", "20", "--no-figures", "--out", str(tmp_path / "b")]) == 0
    assert "why: " not in capsys.readouterr().out


def test_bad_input_writes_nothing(tmp_path):
    with pytest.raises(poscon.ScenarioError, match="^steps: must be >= 1, found 0$"):
        poscon.simulate("paper", steps=0, out=tmp_path / "x")
    with pytest.raises(poscon.ScenarioError, match="controller: expected one of 'state', 'output'"):
        poscon.simulate("paper", controller="pid", out=tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_faults_and_their_replay(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text('[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.3\n', encoding="utf-8")
    a = poscon.simulate("paper-repaired", steps=60, faults=plan, out=tmp_path / "a", figures=False)
    assert a.faults is not None and len(a.faults["fault_drops"]) > 0
    assert a.summary()["faults"]["drops"] == len(a.faults["fault_drops"])
    in_memory = poscon.simulate("paper-repaired", steps=60, faults=plan)
    assert in_memory.summary()["faults"] == a.summary()["faults"]
    plain = poscon.simulate("paper-repaired", steps=60)
    assert not np.array_equal(a.w[1], plain.w[1])  # the drops changed the observer
    b = poscon.simulate("paper-repaired", steps=60, faults_from=tmp_path / "a")
    c = poscon.simulate(poscon.open_run(tmp_path / "a").scenario)  # the record's scenario holds the plan
    for key, value in a.arrays().items():
        assert_array_equal(value, b.arrays()[key], err_msg=key)
        assert_array_equal(value, c.arrays()[key], err_msg=key)
    with pytest.raises(poscon.ScenarioError, match="give one of the two"):
        poscon.simulate("paper-repaired", steps=60, faults=plan, faults_from=tmp_path / "a")
