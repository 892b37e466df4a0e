"""Keys, and the runtime's state machines (clock, leader, followers) on the in-memory bus.

The same objects the processes run, wired through ``transport.memory`` buses instead of Zenoh and
reading a virtual clock (``tests/memory_run.py``): a whole run reproduces the simulator bit for
bit, forged messages are dropped and counted, and every timing rule -- roll call, deadline,
heartbeat, pacing, an agent giving up on a silent clock -- runs in protocol time, without a
sleep. The network itself is tested in ``test_runtime.py``.
"""

from __future__ import annotations

import inspect
import threading

import numpy as np
import pytest

from poscon.agents.follower import FollowerAgent
from poscon.coordinator.runtime.clock import Clock, ClockOptions
from poscon.shared.cli.exits import EXIT_FAILED, EXIT_OK
from poscon.shared.errors import ProtocolError, RunError, ScenarioError
from poscon.shared.model.load import load_scenario
from poscon.shared.record.rows import Shapes
from poscon.shared.sim.simulator import simulate
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.timesource import VirtualTime
from poscon.shared.transport.memory import MemoryBus, MemoryNetwork
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import (AGENT_STARTUP_TIMEOUT, MAX_WINDOW, STARTUP_TIMEOUT, Grant, ObserverState,
                                         clock_silence_limit, heartbeat_period)
from tests.conftest import hand_design
from tests.memory_run import RID, MemoryRun, assert_prefix_of

# -- keys ----------------------------------------------------------------------------------------


def test_every_key_holds_the_run_id_and_no_wildcard():
    builders = {name: fn for name, fn in inspect.getmembers(keys, inspect.isfunction)
                if fn.__module__ == keys.__name__ and not name.startswith(("_", "parse"))}
    for name, fn in builders.items():
        nargs = len(inspect.signature(fn).parameters)
        key = fn(*([RID] + [3] * (nargs - 1)))
        assert f"/{RID}/" in key + "/", (name, key)
        assert ("*" in key) == name.endswith("_sub"), (name, key)


def test_bad_run_ids_and_agents_are_refused():
    for bad in ("", "a/b", "a*", "x" * 65, "a b"):
        with pytest.raises(ProtocolError):
            keys.observer(bad, 1, 0)
    for bad in (-1, True, 2**31, "3"):
        with pytest.raises(ProtocolError):
            keys.record(RID, bad)


def test_parsing_keys():
    assert keys.parse_alive(RID, keys.alive_agent(RID, 7)) == 7
    assert keys.parse_alive(RID, keys.alive_clock(RID)) is None
    assert keys.parse_agent_key(RID, "ready", keys.ready(RID, 12)) == 12
    with pytest.raises(ProtocolError):
        keys.parse_alive(RID, keys.alive_agent("other", 7))
    with pytest.raises(ProtocolError):
        keys.parse_agent_key(RID, "ready", keys.ready(RID, 1) + "0x")


# -- whole runs on the memory bus ----------------------------------------------------------------


def assert_exact(run: MemoryRun, steps: int | None = None) -> None:
    """The record equals the simulator's run of ``steps`` (default T) up to its last step."""
    ref = simulate(run.sc, run.design, steps=run.T if steps is None else steps, seed=run.seed)
    assert_prefix_of(run.trajectory(), ref)


def test_memory_run_reproduces_the_simulator_exactly():
    sc = load_scenario("paper")
    run = MemoryRun(sc, hand_design(sc, 0.3), T=120)
    run.run()
    assert run.clock.error is None and run.clock.last_complete == 120
    assert run.trajectory().steps == 120
    assert_exact(run)
    assert all(not d for d in run.dropped().values())
    assert set(run.results.values()) == {EXIT_OK}


@pytest.mark.parametrize("window", [1, 3, 64])
def test_windows_change_nothing_in_the_values(window):
    sc = generate_scenario(7, seed=4, switching="random", dwell=3, controller="state")
    run = MemoryRun(sc, hand_design(sc, float(sc.mu)), T=60, seed=11, window=window)
    run.run()
    assert run.clock.error is None and run.clock.last_complete == 60
    assert_exact(run)


def test_agent_state_stays_bounded_over_a_long_run():
    """Per-step bookkeeping (sigma, inbox, leader states) must not grow with T."""
    sc = load_scenario("paper")
    T = 3 * MAX_WINDOW + 17
    run = MemoryRun(sc, hand_design(sc, 0.3), T=T, window=64)
    run.run()
    assert run.clock.error is None and run.clock.last_complete == T
    for a in run.agents:
        assert len(a.sigma) <= MAX_WINDOW, (a.name, len(a.sigma))
        if isinstance(a, FollowerAgent):
            assert len(a.inbox) <= 1 and len(a.lead) <= 1, a.name


def test_forged_messages_are_counted_and_never_used():
    """A rogue sends w = 1e3 'from follower 4 for graph G1' at every G2 step (follower 4 is a
    neighbour of 1 and 5 in G1 only), plus garbage of every kind; nothing changes in the values."""
    sc = load_scenario("paper")
    T = 150
    run = MemoryRun(sc, hand_design(sc, 0.3), T=T)
    rogue = run.network.bus()
    g1_key = rogue.publisher(keys.observer(RID, 4, 0))   # received by followers 1 and 5
    g2_key = rogue.publisher(keys.observer(RID, 4, 1))   # received by followers 3 and 5
    sent = {"not_neighbour": 0, "wrong_sender": 0, "foreign_run": 0, "non_finite": 0, "malformed": 0}
    seen: set[int] = set()

    def on_grant(payload: bytes) -> None:
        g = codec.decode_grant(payload, RID)
        for j, p in enumerate(g.sigma):
            s = g.first + j
            if p != 1 or s in seen:
                continue
            seen.add(s)
            g1_key.put(codec.encode(ObserverState(run_id=RID, sender=4, step=s, w=np.full(3, 1e3))))
            sent["not_neighbour"] += 1
            if s % 7 == 0:
                g2_key.put(codec.encode(ObserverState(run_id=RID, sender=2, step=s, w=np.full(3, 1e3))))
                g1_key.put(codec.encode(ObserverState(run_id="other", sender=4, step=s, w=np.full(3, 1e3))))
                g1_key.put(codec.encode(ObserverState(run_id=RID, sender=4, step=s, w=np.array([np.nan, 0, 0]))))
                g1_key.put(b"\x93\x01\x02")
                for k in ("wrong_sender", "foreign_run", "non_finite", "malformed"):
                    sent[k] += 1

    rogue.subscribe(keys.grant(RID), on_grant)
    run.run()
    assert run.clock.error is None
    assert_exact(run)
    d = run.dropped()
    others = {k: v for k, v in sent.items() if k != "wrong_sender"}
    assert d[1] == others
    assert d[3] == {"wrong_sender": sent["wrong_sender"]}
    assert d[5] == {k: v for k, v in sent.items()}
    assert d[2] == d[4] == d[0] == {}
    assert sent["not_neighbour"] == int(np.sum(run.clock.sigma == 1))


def test_grant_carries_sigma_of_every_open_step():
    sc = load_scenario("paper")
    run = MemoryRun(sc, hand_design(sc, 0.3), T=100, window=8)
    grants: list[Grant] = []
    spy = run.network.bus()
    spy.subscribe(keys.grant(RID), lambda b: grants.append(codec.decode_grant(b, RID)))
    run.run()
    assert grants and all(g.upto - (g.first - 1) <= 8 for g in grants)
    for g in grants:
        assert list(g.sigma) == [int(p) for p in run.clock.sigma[g.first:g.first + len(g.sigma)]]


# -- timing rules, in virtual time ---------------------------------------------------------------


def test_a_missing_agent_ends_the_roll_call_with_its_name():
    """The default roll-call timeout, in protocol time: only the missing follower is named."""
    sc = load_scenario("paper")
    run = MemoryRun(sc, hand_design(sc, 0.3), T=50, skip=(3,))
    run.run()
    err = run.clock.error
    assert err is not None and err.agent == "follower 3", err
    assert str(err).startswith(f"roll call incomplete after {STARTUP_TIMEOUT:g} s: follower 3 not present"), err
    assert "follower 3" not in str(err).split("not present")[1], err  # the others are present
    assert run.clock.last_complete == -1 and run.clock.grants_sent == 0
    assert STARTUP_TIMEOUT <= run.time.monotonic() < STARTUP_TIMEOUT + 1
    assert set(run.results.values()) == {EXIT_FAILED}, run.results  # End(ok=False) reached every agent present


def test_a_stalled_step_names_the_agent_and_the_step():
    """Follower 2 is cut off the network right after sending w(10): the clock aborts at the
    first step it lacks, ``deadline`` after the last completion, naming follower 2 only, and
    keeps steps 0..last complete (the simulator's, exactly)."""
    sc = load_scenario("paper")
    deadline = 0.5
    shapes = Shapes.of(sc)
    after_w10 = {2: lambda key, payload: "/obs/" in key and codec.decode_observer_state(payload, shapes).step >= 10}
    run = MemoryRun(sc, hand_design(sc, 0.3), T=400, window=4, deadline=deadline, cut_when=after_w10)
    run.run()
    err = run.clock.error
    assert err is not None and err.agent == "follower 2", err
    s = run.clock.last_complete + 1
    assert str(err) == f"step {s} did not complete within {deadline:g} s: no state from follower 2"
    assert 0 <= run.clock.last_complete <= 10
    assert run.time.monotonic() >= deadline
    assert_exact(run)
    assert isinstance(run.results[2], int) or "no word from the clock" in str(run.results[2])


def test_agents_give_up_on_a_silent_clock():
    """The clock is cut off after its first grant: every agent gives up after
    ``clock_silence_limit(deadline)`` of silence, naming the clock, and the clock aborts at its deadline."""
    sc = load_scenario("paper")
    deadline = 0.5
    run = MemoryRun(sc, hand_design(sc, 0.3), T=100, window=4, deadline=deadline)
    run.clock_bus.cut_when = lambda key, payload: key == keys.grant(RID)
    run.run(stop_agents=False)
    assert run.clock.error is not None and "did not complete" in str(run.clock.error)
    for a in run.agents:
        e = run.results[a.agent_id]
        assert isinstance(e, RunError) and e.agent == "clock" and "no word from the clock" in str(e), (a.name, e)
    assert run.time.monotonic() > clock_silence_limit(deadline)


def test_an_agent_without_a_clock_gives_up_after_its_startup_timeout():
    sc = load_scenario("paper")
    run = MemoryRun(sc, hand_design(sc, 0.3), T=10, skip=(0, 2, 3, 4, 5))
    run.run(clock=False)
    e = run.results[1]
    assert isinstance(e, RunError) and str(e) == (
        f"follower 1: never reached the clock within {AGENT_STARTUP_TIMEOUT:g} s (its liveliness token never seen; "
        "no --connect given: check that the clock listens there); agents not seen either: 2, 4"), e
    assert AGENT_STARTUP_TIMEOUT < run.time.monotonic() < AGENT_STARTUP_TIMEOUT + 1


@pytest.mark.parametrize("rate", [32.0, 40.0])
def test_a_paced_run_takes_the_time_its_rate_implies(rate):
    """--rate HZ grants step k at k / HZ after step 0, so T steps take T / HZ of protocol time
    (no less: the bound the rate promises; and on a bus without latency, no more)."""
    sc = load_scenario("paper")
    T = 20
    run = MemoryRun(sc, hand_design(sc, 0.3), T=T, rate=rate)
    run.run()
    out = run.clock.outcome()
    assert out.error is None and out.window == 1 and out.last_complete == T
    assert T / rate <= out.run_s < (T + 1) / rate  # and not a paced step more
    assert_exact(run)


def test_heartbeats_keep_a_slow_paced_run_alive():
    """Steps 5 s apart, deadline 0.5 s: agents give up after 2 s of silence, so only the clock's
    heartbeat (every deadline / 2) carries them from one step to the next."""
    sc = load_scenario("paper")
    T, rate, deadline = 3, 0.2, 0.5
    assert 1 / rate > clock_silence_limit(deadline)
    run = MemoryRun(sc, hand_design(sc, 0.3), T=T, rate=rate, deadline=deadline)
    grants: list[Grant] = []
    run.network.bus().subscribe(keys.grant(RID), lambda b: grants.append(codec.decode_grant(b, RID)))
    run.run()
    assert run.clock.error is None and set(run.results.values()) == {EXIT_OK}, (run.clock.error, run.results)
    assert len(grants) >= T / rate / heartbeat_period(deadline) - 1
    assert [g.upto for g in grants] == sorted(g.upto for g in grants)
    assert_exact(run)


def test_the_clock_loop_can_be_driven_at_given_times():
    """``Clock.poll(now)`` is one iteration of the main loop: the roll call times out exactly
    after ``startup_timeout``, naming every absent agent."""
    sc = load_scenario("paper")
    net = MemoryNetwork()
    try:
        clock = Clock(sc, MemoryBus(net), RID, 10, None, deadline=2.0, time=VirtualTime(),
                      options=ClockOptions(startup_timeout=5.0))
        clock.start()
        assert not clock.poll(5.0 - 1e-9) and clock.error is None
        assert clock.poll(5.0)
        assert str(clock.error) == ("roll call incomplete after 5 s: leader, follower 1, follower 2, follower 3, "
                                    "follower 4, follower 5 not present")
    finally:
        net.shutdown()


def test_an_interrupted_clock_ends_the_run_for_everyone():
    """The clock's stop event set mid-run, with its wake-up (what SIGINT does in ``poscon
    clock``): it aborts, sends End, every agent exits on it, and the record up to the last
    complete step is the simulator's."""
    sc = load_scenario("paper")
    run = MemoryRun(sc, hand_design(sc, 0.3), T=100_000)
    interrupted = threading.Event()

    def on_grant(payload: bytes) -> None:
        if codec.decode_grant(payload, RID).upto >= 20 and not interrupted.is_set():
            interrupted.set()
            run.clock.wake.set()

    run.network.bus().subscribe(keys.grant(RID), on_grant)
    run.run(stop_agents=False, stop_clock=interrupted)
    assert str(run.clock.error) == "the clock was interrupted" and run.clock.error.agent == "clock"
    K = run.clock.last_complete
    assert 4 <= K < run.T
    assert set(run.results.values()) == {EXIT_FAILED}, run.results
    assert_exact(run, steps=K)  # paper switches periodically: the first K steps of any T are these


@pytest.mark.parametrize("kw, flag", [({"window": 0}, "--window"), ({"window": MAX_WINDOW + 1}, "--window"),
                                      ({"rate": 0.0}, "--rate"), ({"rate": float("inf")}, "--rate"),
                                      ({"startup_timeout": -1.0}, "--startup-timeout")])
def test_clock_options_are_validated_when_built(kw, flag):
    with pytest.raises(ScenarioError) as ei:
        ClockOptions(**kw)
    assert ei.value.where == flag
