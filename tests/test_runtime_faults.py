"""Planned faults in the distributed runtime for real: ``poscon run S --faults PLAN`` as processes.

Each run must equal the simulator under the same plan (realized for the run's switching signal
and seed) bit for bit, every array of ``trajectory.npz`` with the fault record; a bad or
unsupported plan ends ``poscon run`` with exit 2 naming file, fault and field before anything
starts. The many plans and seeds are in ``test_protocol_faults.py`` (memory bus); here a few runs
cover the processes, both Zenoh modes, the three windows and a scenario's own ``[[fault]]`` tables.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import pytest

from poscon.coordinator.runtime.faults import run_realization
from poscon.shared.model.dump import dumps_scenario
from poscon.shared.model.faults import load_faults, loads_faults
from poscon.shared.model.gains import read_design
from poscon.shared.model.load import load_scenario
from poscon.shared.record.trajectory import load_trajectory
from poscon.shared.sim.simulator import simulate
from poscon.shared.theory.generate import generate_scenario
from tests.rerun_support import edge_rows, expected_arcs, read_recording
from tests.test_runtime import launch, summary, wait_gone

pytestmark = pytest.mark.slow

BERNOULLI_GILBERT = ('[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.3\n'
                     '[[fault]]\nkind = "gilbert"\nlinks = [[2, 3], [3, 2], [0, 5]]\np_enter = 0.1\np_exit = 0.25\n')
DROP_DELAY = ('[[fault]]\nkind = "drop"\nlinks = [[1, 2], [4, 5]]\nboth = true\nfrom = 15\nto = 55\n'
              '[[fault]]\nkind = "delay"\nlinks = "all"\nd = 3\nfrom = 40\nto = 120\n'
              '[[fault]]\nkind = "drop"\nlinks = [[0, 3]]\nfrom = 90\nto = 97\n')


def assert_exact_under_plan(run_dir: Path, sc, plan, seed: int) -> None:
    """trajectory.npz equals the simulator's under the plan's realization, every array bit for bit."""
    traj = load_trajectory(run_dir)
    real = run_realization(plan, sc, traj.steps, seed)
    ref = simulate(sc, read_design(run_dir / "design.json", sc), steps=traj.steps, seed=seed, faults=real).arrays()
    got = traj.arrays()
    assert set(got) == set(ref) and {"fault_drops", "fault_delays", "fault_absent"} <= set(got)
    for key, want in ref.items():
        np.testing.assert_array_equal(got[key], want, err_msg=key, strict=True)
    assert len(got["fault_drops"]) > 0


def assert_faulty_summary(out: Path, T: int) -> dict:
    s = summary(out)
    assert s["status"] == "ok" and s["runtime"]["last_complete_step"] == T
    total = s["dropped"]["total"]
    assert set(total) == {"link_dropped"} and total["link_dropped"] > 0, total
    assert s["faults"]["drops"] == len(np.load(out / "trajectory.npz")["fault_drops"])
    return s


def test_a_bernoulli_and_gilbert_plan_equals_the_simulator_and_shows_in_run_rrd(tmp_path):
    """paper, peer mode, W = 16, seed 23, run.rrd saved: the graph view at every step is the
    effective graph (the arcs of G_sigma(k) without the links dropped at k)."""
    plan_path = tmp_path / "plan.toml"
    plan_path.write_text(BERNOULLI_GILBERT)
    T = 250
    cp, out, _ = launch(tmp_path, "paper", "--steps", str(T), "--seed", "23", "--window", "16", "--mode", "peer",
                        "--faults", str(plan_path), rerun=("--rerun", "save"))
    assert cp.returncode == 0, cp.stderr
    assert "faults:" in cp.stdout and "link_dropped" in cp.stdout
    sc = load_scenario("paper")
    plan = load_faults(plan_path, sc)
    assert_exact_under_plan(out, sc, plan, 23)
    assert_faulty_summary(out, T)
    real = run_realization(plan, sc, T, 23)
    rows = edge_rows(read_recording(out / "run.rrd"))
    shown = None
    for k in range(T):
        shown = rows.get(k, shown)
        want = expected_arcs(sc, int(real.sigma[k])) - {(str(j), str(i)) for j, i in real.dropped(k).tolist()}
        assert shown == want, k


def test_a_scenarios_own_plan_with_delays_in_router_mode_at_window_64(tmp_path):
    """A generated scenario (random switching, output feedback) carrying its own [[fault]] tables,
    delays included: no --faults flag; the clock applies the scenario's plan, the followers keep
    earlier states, the Zenoh session of the clock routes."""
    sc = generate_scenario(7, seed=8, switching="random", dwell=3, controller="output")
    own = ('[[fault]]\nkind = "delay"\nlinks = "all"\nd = 5\nfrom = 10\n'
           '[[fault]]\nkind = "gilbert"\nlinks = "all"\nboth = true\np_enter = 0.2\np_exit = 0.3\nloss = 0.8\n')
    sc = sc.with_changes(faults=loads_faults(own, "own", sc))
    path = tmp_path / "gen.toml"
    path.write_text(dumps_scenario(sc))
    sc = load_scenario(path)
    assert sc.faults is not None and sc.faults.has_delays
    T = 200
    cp, out, _ = launch(tmp_path, str(path), "--steps", str(T), "--seed", "61", "--window", "64", "--mode", "router")
    assert cp.returncode == 0, cp.stderr
    assert_exact_under_plan(out, sc, sc.faults, 61)
    s = assert_faulty_summary(out, T)
    assert s["runtime"]["mode"] == "router" and s["faults"]["delays"] > 0


def test_drops_and_delays_in_lock_step(tmp_path):
    """paper-repaired, W = 1 (nobody runs ahead), drops of a window and delays, seed 5."""
    plan_path = tmp_path / "plan.toml"
    plan_path.write_text(DROP_DELAY)
    T = 150
    cp, out, _ = launch(tmp_path, "paper-repaired", "--steps", str(T), "--seed", "5", "--window", "1",
                        "--faults", str(plan_path))
    assert cp.returncode == 0, cp.stderr
    sc = load_scenario("paper-repaired")
    assert_exact_under_plan(out, sc, load_faults(plan_path, sc), 5)
    assert_faulty_summary(out, T)


BAD_PLANS = {
    "p": ('[[fault]]\nkind = "drop"\nlinks = "all"\n[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 1.2\n',
          "fault #2 (bernoulli): p: must be in [0, 1]"),
    "link": ('[[fault]]\nkind = "drop"\nlinks = [[3, 1]]\n', "fault #1 (drop): links: entry 0 [3, 1]"),
    "steps": ('[[fault]]\nkind = "gilbert"\nlinks = "all"\np_enter = 0.1\np_exit = 0.5\nfrom = 30\nto = 10\n',
              "fault #1 (gilbert): to: reversed step range"),
    "delay": ('[[fault]]\nkind = "delay"\nlinks = "all"\nd = 99\n', "fault #1 (delay): d: delay 99 is beyond"),
    "leader": ('[[fault]]\nkind = "crash"\nagent = 0\nstep = 5\nrestart_after = 3\n',
               "fault #1 (crash): agent: a crash of the leader (0) is not supported"),
}


@pytest.mark.parametrize("case", sorted(BAD_PLANS))
def test_a_bad_plan_ends_poscon_run_with_exit_2_before_anything_starts(tmp_path, case):
    text, where = BAD_PLANS[case]
    plan_path = tmp_path / f"{case}.toml"
    plan_path.write_text(text)
    run_id = "F" + uuid.uuid4().hex[:10]
    cp, out, _ = launch(tmp_path, "paper", "--faults", str(plan_path), run_id=run_id)
    assert cp.returncode == 2, cp.stderr
    assert f"{plan_path}: {where}" in cp.stderr, cp.stderr
    assert "Traceback" not in cp.stderr
    assert not out.exists(), "a run directory was made for a run that never started"
    assert wait_gone(run_id, 1.0) == []


@pytest.mark.parametrize("flags, where", [
    (["--link-timeout", "0"], "--link-timeout: must be in (0, --deadline = 2)"),
    (["--link-timeout", "3"], "--link-timeout: must be in (0, --deadline = 2)"),
    (["--on-agent-loss", "maybe"], "--on-agent-loss"),
])
def test_bad_loss_flags_end_poscon_run_with_exit_2(tmp_path, flags, where):
    run_id = "F" + uuid.uuid4().hex[:10]
    cp, out, _ = launch(tmp_path, "paper", *flags, run_id=run_id)
    assert cp.returncode == 2, cp.stderr
    assert where in cp.stderr and "Traceback" not in cp.stderr, cp.stderr
    assert not out.exists()


def test_a_link_timeout_with_delayed_links_is_refused_naming_the_flag(tmp_path):
    plan_path = tmp_path / "delay.toml"
    plan_path.write_text('[[fault]]\nkind = "delay"\nlinks = "all"\nd = 2\n')
    cp, out, _ = launch(tmp_path, "paper", "--faults", str(plan_path), "--link-timeout", "0.5",
                        run_id="F" + uuid.uuid4().hex[:10])
    assert cp.returncode == 2 and "--link-timeout: is not supported with a fault plan that delays links" in cp.stderr
    assert not out.exists()
