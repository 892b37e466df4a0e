"""Keys, and the runtime's state machines (clock, leader, followers) on the in-memory bus.

The same objects the processes run, wired through ``transport.MemoryBus`` instead of Zenoh: a
whole run reproduces the simulator bit for bit, forged messages are dropped and counted, and a
missing agent ends the run with its name. The network itself is tested in ``test_runtime.py``.
"""

from __future__ import annotations

import inspect
import threading

import numpy as np
import pytest

from poscon.agents.follower import FollowerAgent
from poscon.agents.leader import LeaderAgent
from poscon.coordinator.runtime.clock import Clock
from poscon.shared.errors import ProtocolError
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import MAX_WINDOW, Grant, ObserverState
from poscon.shared.model.scenario import load_scenario
from poscon.shared.sim.simulator import simulate
from poscon.shared.transport.memory import MemoryBus, MemoryNetwork
from tests.conftest import hand_design

EXACT = 1e-12
"""Largest difference allowed between a distributed run and the simulator (expected: 0)."""
RID = "unit"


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


class MemoryRun:
    """Clock, leader and followers of one run on one MemoryNetwork."""

    def __init__(self, sc, design, T, seed=None, window=16, skip=(), deadline=2.0):
        self.net = MemoryNetwork()
        self.sc, self.design, self.T, self.seed = sc, design, T, seed
        self.clock = Clock(sc, MemoryBus(self.net), RID, T, seed, deadline=deadline, window=window, rate=None)
        self.agents = [LeaderAgent(sc, MemoryBus(self.net), RID, T, seed, deadline)] if 0 not in skip else []
        self.agents += [FollowerAgent(sc, design.for_follower(f.id), design.mu, f.id, MemoryBus(self.net), RID, T,
                                      seed, deadline) for f in sc.followers if f.id not in skip]

    def run(self) -> None:
        stop = threading.Event()
        self.clock.start()
        for a in self.agents:
            a.start()
        rcs: list = []
        threads = [threading.Thread(target=lambda a=a: rcs.append(a.wait(stop)), daemon=True) for a in self.agents]
        for t in threads:
            t.start()
        try:
            self.clock.run(stop)
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=10)
            self.net.shutdown()

    def assert_exact(self) -> None:
        K = self.clock.last_complete
        got = self.clock.builder.build(upto=K).arrays()
        ref = simulate(self.sc, self.design, steps=self.T, seed=self.seed)
        want = ref.arrays()
        for key, v in want.items():
            a = got[key]
            if v.dtype.kind == "f":
                cut = v[: K + 1] if key != "sigma" and not key.startswith("u_") else v[:K]
                assert a.shape == cut.shape, key
                assert np.max(np.abs(a - cut), initial=0.0) <= EXACT, key
            elif key == "sigma":
                assert np.array_equal(a, v[:K]), key


def dropped(run: MemoryRun) -> dict[int, dict[str, int]]:
    return {a.agent_id: {k: v for k, v in a.dropped.items() if v} for a in run.agents}


def test_memory_run_reproduces_the_simulator_exactly():
    sc = load_scenario("paper")
    run = MemoryRun(sc, hand_design(sc, 0.3), T=120)
    run.run()
    assert run.clock.error is None and run.clock.last_complete == 120
    run.assert_exact()
    assert all(not d for d in dropped(run).values())


@pytest.mark.parametrize("window", [1, 3, 64])
def test_windows_change_nothing_in_the_values(window):
    sc = generate_scenario(7, seed=4, switching="random", dwell=3, controller="state")
    run = MemoryRun(sc, hand_design(sc, float(sc.mu)), T=60, seed=11, window=window)
    run.run()
    assert run.clock.error is None
    run.assert_exact()


def test_agent_state_stays_bounded_over_a_long_run():
    """Per-step bookkeeping (sigma, inbox, leader states) must not grow with T: a follower that
    kept sigma(k) of every past step grew by ~50 bytes per step (seen at 2e6 steps)."""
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
    rogue = MemoryBus(run.net)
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
    run.assert_exact()
    d = dropped(run)
    others = {k: v for k, v in sent.items() if k != "wrong_sender"}
    assert d[1] == others
    assert d[3] == {"wrong_sender": sent["wrong_sender"]}
    assert d[5] == {k: v for k, v in sent.items()}
    assert d[2] == d[4] == d[0] == {}
    assert sent["not_neighbour"] == int(np.sum(run.clock.sigma == 1))


def test_a_missing_agent_ends_the_run_at_the_deadline_with_its_name():
    sc = load_scenario("paper")
    run = MemoryRun(sc, hand_design(sc, 0.3), T=50, skip=(3,), deadline=0.5)
    run.clock.startup_timeout = 0.5
    run.run()
    assert run.clock.error is not None and "follower 3" in str(run.clock.error)
    assert run.clock.last_complete == -1


def test_a_stalled_step_names_the_agent_and_the_step():
    """Follower 2 stops answering after step 10 (its callbacks are cut): the clock aborts at the
    first step it lacks, naming follower 2 only, and keeps steps 0..last complete."""
    sc = load_scenario("paper")
    run = MemoryRun(sc, hand_design(sc, 0.3), T=400, window=4, deadline=0.5)
    f2 = next(a for a in run.agents if a.agent_id == 2)
    orig = f2._pump

    def pump() -> None:
        if f2.k < 10:
            orig()

    f2._pump = pump
    run.run()
    err = run.clock.error
    assert err is not None and err.agent == "follower 2", err
    assert f"step {run.clock.last_complete + 1}" in str(err) and "no state from follower 2" in str(err)
    assert 0 <= run.clock.last_complete <= 10
    run.assert_exact()


def test_grant_carries_sigma_of_every_open_step():
    sc = load_scenario("paper")
    run = MemoryRun(sc, hand_design(sc, 0.3), T=100, window=8)
    grants: list[Grant] = []
    spy = MemoryBus(run.net)
    spy.subscribe(keys.grant(RID), lambda b: grants.append(codec.decode_grant(b, RID)))
    run.run()
    assert grants and all(g.upto - (g.first - 1) <= 8 for g in grants)
    for g in grants:
        assert list(g.sigma) == [int(p) for p in run.clock.sigma[g.first:g.first + len(g.sigma)]]
