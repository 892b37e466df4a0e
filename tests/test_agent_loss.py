"""Links and agents lost at run time: ``--link-timeout``, ``--on-agent-loss continue``, planned
crashes with their restart (``--rejoin``), freezes, and the roll call's experiment digest.

Memory-bus runs (virtual time) pin the state machines down exactly; real ``poscon run`` processes
check the same with SIGKILL, SIGSTOP and restarts for real. Whatever was lost, the run's record
is replayed by the simulator (``realization_from_arrays`` of its fault arrays, the input of
``simulate --faults-from``) bit for bit.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from poscon.shared.model.digest import experiment_digest
from poscon.shared.model.fault_realization import realization_from_arrays
from poscon.shared.model.gains import read_design
from poscon.shared.model.load import load_scenario
from poscon.shared.record.rows import Shapes
from poscon.shared.record.trajectory import load_trajectory
from poscon.shared.sim.simulator import simulate
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import VERSION, Ready
from tests.memory_run import RID, MemoryRun, assert_prefix_of
from tests.stub_bus import StubBus
from tests.test_protocol import hand_design
from tests.test_runtime import CLI, assert_same_record, launch, run_processes, summary, wait_gone

SC = "paper-repaired"


def replayed(sc, design, traj, seed=None):
    """The simulator's run under the realization the record holds (``simulate --faults-from``)."""
    arrays = {k: v for k, v in traj.arrays().items() if k.startswith("fault_")}
    real = realization_from_arrays(arrays, sc, traj.sigma, source="record")
    return simulate(sc, design, steps=traj.steps, seed=seed, faults=real)


def obs_step(shapes, payload: bytes) -> int:
    return codec.decode_observer_state(payload, shapes).step


# -- --link-timeout (memory bus) -----------------------------------------------------------------


def test_lost_states_are_given_up_recorded_and_replayed_exactly():
    """Follower 2's states of steps 40..44 never arrive: each out-neighbour goes on without them
    after the link timeout and the record lists those links. A give-up delays its step by the
    timeout, so a neighbour that waited as long for that step's successor gives up too: recorded
    the same way, and that state, when it comes, is counted late. The replay equals the run."""
    sc = load_scenario(SC)
    design = hand_design(sc, 0.2)
    shapes = Shapes.of(sc)
    run = MemoryRun(sc, design, T=120, window=4, deadline=1.0, link_timeout=0.2)
    run.buses[2].lose_when = lambda key, p: "/obs/" in key and 40 <= obs_step(shapes, p) <= 44
    run.run()
    assert run.clock.error is None and run.clock.last_complete == 120, run.clock.error
    traj = run.trajectory()
    drops = traj.arrays()["fault_drops"]
    sigma = traj.sigma
    from poscon.shared.model.graphs import out_neighbours
    want = sorted((k, 2, i) for k in range(40, 45) for i in out_neighbours(sc.graphs[sigma[k]], 2))
    got = [tuple(r) for r in drops.tolist()]
    assert set(want) <= set(got) and all(40 <= k < 60 for k, _, _ in got), got
    assert_prefix_of(traj, replayed(sc, design, traj))
    late = sum(d.get("late", 0) for d in run.dropped().values())
    assert late == len(got) - len(want), (late, got)  # every state given up on but sent came, late


def test_without_a_link_timeout_a_lost_state_stalls_the_step_until_the_deadline():
    sc = load_scenario(SC)
    shapes = Shapes.of(sc)
    run = MemoryRun(sc, hand_design(sc, 0.2), T=120, window=4, deadline=0.5)
    run.buses[2].lose_when = lambda key, p: "/obs/" in key and obs_step(shapes, p) == 40
    run.run()
    assert run.clock.error is not None and "step 4" in str(run.clock.error)  # 40 or 41
    assert run.clock.last_complete in (39, 40)


def cut_link_2_to_3(run, shapes, from_step: int = 30) -> None:
    """Follower 3 no longer hears follower 2 from ``from_step`` on (everyone else does)."""
    run.buses[3].lose_in_when = lambda key, p: "/obs/2/" in key and obs_step(shapes, p) >= from_step


@pytest.mark.parametrize("loss", ["stop", "continue"])
def test_a_link_that_does_not_deliver_is_named_when_the_step_stalls(loss):
    sc = load_scenario(SC)
    shapes = Shapes.of(sc)
    run = MemoryRun(sc, hand_design(sc, 0.2), T=120, window=4, deadline=0.5, on_agent_loss=loss)
    cut_link_2_to_3(run, shapes)
    run.run()
    err = run.clock.error
    assert err is not None and err.agent == "follower 3", err
    assert "follower 3 waits for the state of step" in str(err) and "link 2 -> 3 does not deliver" in str(err), err
    assert ("--link-timeout" in str(err)) == (loss == "continue")  # continue cannot go on without it
    assert run.clock.away.spans == []  # nobody declared lost: follower 3 said it was waiting


def test_with_a_link_timeout_a_cut_link_is_recorded_and_the_run_goes_on():
    sc = load_scenario(SC)
    design = hand_design(sc, 0.2)
    shapes = Shapes.of(sc)
    run = MemoryRun(sc, design, T=120, window=4, deadline=1.0, link_timeout=0.1, on_agent_loss="continue")
    cut_link_2_to_3(run, shapes, from_step=30)
    run.run()
    assert run.clock.error is None and run.clock.last_complete == 120, run.clock.error
    traj = run.trajectory()
    drops = {tuple(r) for r in traj.arrays()["fault_drops"].tolist()}
    from poscon.shared.model.graphs import neighbours
    want = {(k, 2, 3) for k in range(30, 120) if 2 in neighbours(sc.graphs[traj.sigma[k]], 3)}
    assert want <= drops, sorted(want - drops)[:5]
    assert_prefix_of(traj, replayed(sc, design, traj))


# -- --on-agent-loss continue (memory bus) -------------------------------------------------------


def test_a_lost_follower_is_held_and_the_run_goes_on_exactly():
    """Follower 2 goes silent right after filing its row of step 50: under continue the clock
    declares it lost at 51 (held at the state its step 50 leads to, computed by the clock), drops
    its links, and completes the run; the replay of the record equals the run bit for bit."""
    sc = load_scenario(SC)
    design = hand_design(sc, 0.2)
    shapes = Shapes.of(sc)

    def after_row_50(key: str, payload: bytes) -> bool:
        if key != keys.record("unit", 2):
            return False
        blk = codec.decode_record_block(payload, shapes)
        return len(blk.rows) > 0 and blk.steps[-1] >= 50

    run = MemoryRun(sc, design, T=150, window=4, deadline=0.5, on_agent_loss="continue",
                    cut_when={2: after_row_50})
    run.run()
    assert run.clock.error is None and run.clock.last_complete == 150, run.clock.error
    traj = run.trajectory()
    a = traj.arrays()
    assert a["fault_absent"].tolist() == [[2, 51, 150]]
    assert np.isnan(traj.followers[2].u[51:]).all() and not np.isnan(traj.followers[2].u[:51]).any()
    np.testing.assert_array_equal(traj.followers[2].x[51:], np.broadcast_to(traj.followers[2].x[51], (100, 3)))
    assert_prefix_of(traj, replayed(sc, design, traj))
    assert all("revoked" not in d for d in run.dropped().values()), run.dropped()


def test_a_state_used_before_its_sender_was_declared_lost_is_counted_revoked():
    """Follower 2 goes silent right after sending w(50), before its row of step 50: its
    neighbours used w_2(50), which the record (2 absent from 50) drops. The followers count it
    ("revoked"): the one place where a replay cannot be exact, and the record says so."""
    sc = load_scenario(SC)
    shapes = Shapes.of(sc)
    after_w50 = {2: lambda key, p: "/obs/" in key and obs_step(shapes, p) >= 50}
    run = MemoryRun(sc, hand_design(sc, 0.2), T=120, window=4, deadline=0.5, on_agent_loss="continue",
                    cut_when=after_w50)
    run.run()
    assert run.clock.error is None and run.clock.last_complete == 120
    assert run.trajectory().arrays()["fault_absent"].tolist() == [[2, 50, 120]]
    assert sum(d.get("revoked", 0) for d in run.dropped().values()) >= 1, run.dropped()


def test_a_rejoin_ready_that_comes_before_its_token_is_taken_when_the_token_comes():
    """A rejoiner's Ready and its liveliness token travel apart; a fast restart's Ready can come
    first (seen with forked restarts: the run then waited at the resume step until it gave up).
    The clock keeps that Ready and tries the rejoin once the token is seen."""
    sc = load_scenario(SC)
    design = hand_design(sc, 0.2)
    run = MemoryRun(sc, design, T=120, window=4, on_agent_loss="continue")
    clock = run.clock
    clock.started = True  # mid-run: follower 2 was lost, everyone else is present
    clock.present = {a for a in clock.agents if a != 2}
    tried: list[int] = []
    clock.away.rejoin = lambda a, last_complete, upto: tried.append(a)  # records the attempt, rejoins nobody
    ready = Ready(run_id=RID, sender=2, pid=1, digest=clock._expected_digest(2), rejoin=True)
    clock._on_ready(keys.ready(RID, 2), codec.encode(ready))
    assert clock.error is None and 2 in clock.away.rejoin_ready and tried == []  # no token yet: waits
    clock._on_alive(keys.alive_agent(RID, 2), True)
    assert tried == [2]
    clock._on_alive(keys.alive_agent(RID, 3), True)  # another agent's token: no attempt for it
    assert tried == [2]


def test_a_rejoiner_resumes_only_once_everyone_it_hears_from_has_seen_it():
    """Forked restarts in peer mode showed a neighbour publishing its state of the resume step
    4 ms before it saw the rejoiner's new token: that state never arrived and the run stalled.
    The clock now waits for a Seen from every present agent the rejoiner hears from; a rejoin
    Ready of one of those counts as its Seen; the rejoiner's token gone empties the set."""
    from poscon.shared.model.graphs import possible_neighbours
    from poscon.shared.wire.messages import Seen

    sc = load_scenario(SC)
    run = MemoryRun(sc, hand_design(sc, 0.2), T=120, window=4, on_agent_loss="continue")
    clock = run.clock
    clock.start()
    clock.started = True
    clock.present = set(clock.agents)
    feeds = possible_neighbours(sc, 2)
    assert len(feeds) >= 2, feeds
    tried: list[int] = []
    clock.away.rejoin = lambda a, last_complete, upto: tried.append(a)

    def seen(j: int) -> None:
        clock._on_seen(keys.seen(RID, j), codec.encode(Seen(run_id=RID, sender=j, agent=2)))

    ready = Ready(run_id=RID, sender=2, pid=1, digest=clock._expected_digest(2), rejoin=True)
    clock._on_ready(keys.ready(RID, 2), codec.encode(ready))
    assert tried == [] and clock.error is None  # nobody has seen it yet
    for j in feeds[:-1]:
        seen(j)
    assert tried == []
    seen(feeds[-1])
    assert tried == [2]
    # its token goes (it died again): the next incarnation must be seen afresh
    clock._on_alive(keys.alive_agent(RID, 2), False)
    clock._on_alive(keys.alive_agent(RID, 2), True)
    tried.clear()
    clock._on_ready(keys.ready(RID, 2), codec.encode(ready))
    assert tried == []
    # a neighbour that is gone is not waited for; one that rejoins itself counts by its Ready
    clock.present.discard(feeds[0])
    for j in feeds[2:]:
        seen(j)
    if feeds[1] != 0:
        back = Ready(run_id=RID, sender=feeds[1], pid=2, digest=clock._expected_digest(feeds[1]), rejoin=True)
        clock._on_ready(keys.ready(RID, feeds[1]), codec.encode(back))
    else:
        seen(0)
    assert 2 in tried
    assert "wrong_sender" not in clock.drops.nonzero()


@pytest.mark.parametrize("rejoined", [True, False])
def test_a_rejoiner_stuck_after_its_rejoin_sends_its_states_again(rejoined):
    """Peers' first states over links just made have, rarely, not arrived (peer mode): a follower
    stuck within REPEAT_STEPS of its rejoin sends again the states someone may still wait for
    (steps from the last complete one on) and no others; a follower that never rejoined does not."""
    from poscon.agents.follower import REPEAT_STEPS, FollowerAgent
    from poscon.shared.model.seeded import switching_signal
    from poscon.shared.wire.messages import Grant, LeaderBlock, Rejoin

    sc = load_scenario(SC)
    design = hand_design(sc, 0.2)
    shapes = Shapes.of(sc)
    T, fid, at = 120, 2, 41
    sig = [int(p) for p in switching_signal(sc, T, None)]
    bus = StubBus()
    a = FollowerAgent(sc, design.for_follower(fid), design.mu, fid, bus, RID, T, None, 1.0, rejoin=rejoined)
    a.start()

    def grant(first: int) -> None:
        bus.subs[keys.grant(RID)](codec.encode(Grant(run_id=RID, upto=first + 4, first=first,
                                                     sigma=tuple(sig[first:first + 5]), window=4)))

    def sent() -> list[tuple[int, bytes]]:
        return [(obs_step(shapes, p), p) for key, ps in bus.puts.items() if "/obs/" in key for p in ps]

    def states_of(k: int) -> None:  # what follower fid's in-neighbours send for step k
        for j, p in a.need[sig[k]]:
            bus.subs[keys.observer(RID, j, p)](codec.encode_observer_state(RID, j, k, np.full(sc.leader.n, 0.5)))
        if a.hears_leader[sig[k]]:
            bus.subs[keys.leader(RID)](codec.encode(LeaderBlock(run_id=RID, first=k, x0=np.ones((1, sc.leader.n)),
                                                                y0=np.ones((1, sc.leader.q)))))

    if rejoined:
        grant(at - 1)
        row = np.full(shapes.row_width(fid), 0.25)
        bus.subs[keys.rejoin(RID, fid)](codec.encode(Rejoin(run_id=RID, sender=fid, step=at, row=row)))
    else:  # a follower of the run from step 0, at the same step
        grant(0)
        for k in range(at):
            if k % 4 == 0:
                grant(k)
            states_of(k)
        grant(at - 1)
    assert a.k == at and a.failure is None, a.failure
    first = sent()
    a.idle()
    a.idle()  # the step has not moved since the last call: stuck
    if not rejoined:
        assert sent() == first  # nothing again
        return
    assert [k for k, _ in first] == [at] and sent() == first * 2  # w(41) once more, the same bytes
    states_of(at)
    states_of(at + 1)
    assert a.k == at + 2
    grant(at + 2)  # step 42 complete at the clock: everyone has used w(41); w(42) may still be waited for
    before = len(sent())
    a.idle()
    a.idle()
    again = sent()[before:]
    assert sorted(k for k, _ in again) == [at + 1, at + 2], again
    assert a.repeat_until == at + REPEAT_STEPS and max(a.repeats) < a.repeat_until


def test_the_leader_lost_stops_the_run_even_under_continue():
    sc = load_scenario(SC)
    run = MemoryRun(sc, hand_design(sc, 0.2), T=120, window=4, deadline=0.5, on_agent_loss="continue",
                    cut_when={0: lambda key, p: key == keys.leader("unit")})
    run.run()
    assert run.clock.error is not None and run.clock.error.agent == "leader"


# -- the roll call's digest (memory bus) ---------------------------------------------------------


@pytest.mark.parametrize("item, change", [("design", {"mu": 0.19}), ("steps", {"steps": 121}),
                                          ("seed", {"seed": 7})])
def test_an_agent_of_another_experiment_is_refused_naming_it(item, change):
    sc = load_scenario(SC)
    design = hand_design(sc, 0.2)
    run = MemoryRun(sc, design, T=120, window=4)
    f3 = next(a for a in run.agents if a.agent_id == 3)
    mu = change.get("mu", design.mu)
    f3.digest = experiment_digest(sc, steps=change.get("steps", 120), seed=change.get("seed"), run_id="unit",
                                  protocol=VERSION, gains=design.for_follower(3), mu=mu)
    run.run()
    err = run.clock.error
    assert err is not None and err.agent == "follower 3" and run.clock.last_complete == -1, err
    assert str(err).startswith("follower 3 refused at the roll call:") and f"items: {item})" in str(err), err
    assert run.clock.drops.nonzero() == {"digest": 1}


# -- real processes ------------------------------------------------------------------------------


def write_plan(tmp: Path, text: str) -> Path:
    p = tmp / "plan.toml"
    p.write_text(text)
    return p


def assert_replay_exact(out: Path, sc, seed=None) -> None:
    traj = load_trajectory(out)
    assert_prefix_of(traj, replayed(sc, read_design(out / "design.json", sc), traj, seed))


CRASH_RESTART = '[[fault]]\nkind = "crash"\nagent = 2\nstep = 60\nrestart_after = 40\n'


@pytest.mark.slow
@pytest.mark.parametrize("window, mode", [("1", "peer"), ("16", "router"), ("64", "peer")])
def test_a_crash_with_restart_equals_the_simulators_model(tmp_path, window, mode):
    """Follower 2 is killed (SIGKILL) at step 60 and started again with --rejoin: the run
    completes, follower 2 is absent for steps 60..99 (its record holds its state, u = NaN), and
    every array equals ``poscon simulate --faults PLAN``."""
    sc = load_scenario(SC)
    plan = write_plan(tmp_path, CRASH_RESTART)
    cp, out, _ = launch(tmp_path, SC, "--steps", "200", "--faults", str(plan), "--window", window, "--mode", mode)
    assert cp.returncode == 0, cp.stderr
    from poscon.shared.model.faults import load_faults
    traj = load_trajectory(out)
    assert traj.arrays()["fault_absent"].tolist() == [[2, 60, 100]]
    u = traj.followers[2].u
    assert np.isnan(u[60:100]).all() and not np.isnan(u[:60]).any() and not np.isnan(u[100:]).any()
    real_plan = load_faults(plan, sc)
    from poscon.coordinator.runtime.faults import run_realization
    ref = simulate(sc, read_design(out / "design.json", sc), steps=200, faults=run_realization(real_plan, sc, 200, None))
    assert_prefix_of(traj, ref)
    assert summary(out)["status"] == "ok"


@pytest.mark.slow
def test_a_crash_without_restart_leaves_the_follower_held_to_the_end(tmp_path):
    sc = load_scenario(SC)
    plan = write_plan(tmp_path, '[[fault]]\nkind = "crash"\nagent = 4\nstep = 30\n')
    cp, out, _ = launch(tmp_path, SC, "--steps", "120", "--faults", str(plan))
    assert cp.returncode == 0, cp.stderr
    traj = load_trajectory(out)
    assert traj.arrays()["fault_absent"].tolist() == [[4, 30, 120]]
    assert_replay_exact(out, sc)


@pytest.mark.slow
def test_a_frozen_follower_under_a_link_timeout_does_not_stop_the_run(tmp_path):
    """Follower 3 is stopped (SIGSTOP) for 1 s at step 80 under --link-timeout 0.2 and
    --on-agent-loss continue: the run completes, its neighbours' waits for it are recorded as
    dropped links, its states that came after were counted late, and ``simulate --faults-from``
    equals the run bit for bit."""
    sc = load_scenario(SC)
    plan = write_plan(tmp_path, '[[fault]]\nkind = "freeze"\nagent = 3\nstep = 80\nseconds = 1.0\n')
    t0 = time.monotonic()
    cp, out, _ = launch(tmp_path, SC, "--steps", "300", "--faults", str(plan), "--link-timeout", "0.2",
                        "--on-agent-loss", "continue", rerun=("--rerun", "save"))
    assert cp.returncode == 0, cp.stderr
    assert time.monotonic() - t0 >= 1.0
    from tests.rerun_support import read_recording
    events = [t[0] for _, t in read_recording(out / "run.rrd")["/events"]["TextLog:text"]]
    assert any(e == "step 80: follower 3 stopped (SIGSTOP) for 1 s" for e in events), events
    late = sum(d.get("late", 0) for d in (summary(out)["dropped"]["by_agent"] or {}).values() if d)
    assert (late > 0) == any("came after it had gone on without them" in e for e in events), (late, events)
    traj = load_trajectory(out)
    drops = traj.arrays()["fault_drops"]
    assert len(drops) > 0 and {3} & set(drops[:, 1].tolist()), drops  # links from 3 were given up
    # given up from the freeze on; a state 3 had put just before it stopped can still have been in
    # its transport's queue (seen: drops at step 79 on a loaded machine), so a few steps earlier too
    assert (drops[:, 0] >= 80 - 10).all(), drops
    assert_replay_exact(out, sc)
    s = summary(out)
    assert s["status"] == "ok" and s["faults"]["drops"] == len(drops)
    replay = tmp_path / "replay"
    cp2 = subprocess.run(CLI + ["simulate", SC, "--steps", "300", "--faults-from", str(out), "--out", str(replay),
                                "--no-figures"], capture_output=True, text=True, timeout=120)
    assert cp2.returncode == 0, cp2.stderr
    assert_same_record(out, replay)


def proc_argv(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


@pytest.mark.slow
@pytest.mark.parametrize("wait", [5.0, 0.0], ids=["after-the-loss", "before-the-loss"])
def test_a_follower_killed_by_hand_under_continue_is_held_and_rejoins_by_hand(tmp_path, wait):
    """An unplanned SIGKILL of follower 3 mid-run under --on-agent-loss continue: the clock
    declares it lost after the deadline and goes on; ``poscon follower --id 3 --rejoin`` started
    by hand brings it back; the run completes, the record marks its absence, and it replays
    exactly unless a follower counted a revoked state (then the record says so). Started
    ``wait`` s after the kill: past the deadline (declared lost first), or at once, so that its
    Ready reaches the clock before the loss is declared: the clock keeps it and rejoins it once
    the step it was declared lost at is complete (it once left such a rejoiner out to the end).
    Router mode: in peer mode a rejoiner's first state has, once in 34 runs, not reached its
    neighbours (a known gap, deploy/RUNTIME.md "Rejoin: the other direction")."""
    sc = load_scenario(SC)
    T = 6000  # 20 s at 300 steps/s: room after the kill, the 5 s wait and the rejoiner's start-up
    run_id = "K" + uuid.uuid4().hex[:10]
    out = tmp_path / "run"
    p = subprocess.Popen(CLI + ["run", SC, "--steps", str(T), "--rate", "300", "--on-agent-loss", "continue",
                                "--transport", "tcp", "--deadline", "4", "--out", str(out), "--run-id", run_id,
                                "--rerun", "off", "--mode", "router"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    back = None
    try:
        for line in p.stderr:  # "step K/T" progress lines: the run has started
            if line.startswith("step ") and int(line.split()[1].split("/")[0]) > 0:
                break
        argv = {pid: proc_argv(pid) for pid in run_processes(run_id)}
        victim = next(pid for pid, a in argv.items() if "follower" in a and a[a.index("--id") + 1] == "3")
        clock = next(a for a in argv.values() if "clock" in a)
        endpoint = clock[clock.index("--listen") + 1]
        os.kill(victim, signal.SIGKILL)
        time.sleep(wait)  # 5 s: past the deadline (4 s), declared lost; 0: not yet
        back = subprocess.run(CLI + ["follower", SC, "--id", "3", "--rejoin", "--design", str(out / "design.json"),
                                     "--steps", str(T), "--run-id", run_id, "--connect", endpoint, "--deadline", "4",
                                     "--mode", "client"],
                              capture_output=True, text=True, timeout=90)
        stdout, stderr = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
        assert wait_gone(run_id, 10) == []
    assert p.returncode == 0, stderr
    assert back is not None
    traj = load_trajectory(out)
    absent = traj.arrays()["fault_absent"].tolist()
    assert len(absent) == 1 and absent[0][0] == 3 and 0 < absent[0][1] < absent[0][2] <= T, (absent, back.stderr)
    assert absent[0][2] < T, (absent, back.stderr)  # back before the end, also from an early Ready
    assert back.returncode == 0, back.stderr
    s = summary(out)
    if s["dropped"]["total"].get("revoked", 0) == 0:
        assert_replay_exact(out, sc)
