"""Planned faults in the runtime's state machines, on the in-memory bus and in virtual time.

The clock realizes a fault plan and sends each step's drops and delays with its grants; the
followers leave dropped links out and read delayed ones from earlier steps. A whole run must equal
the simulator under the same realization bit for bit (every array, the fault record included),
for any plan, seed and window; each follower counts exactly the states that arrived on a link
the plan dropped ("link_dropped"), and nothing else. The processes are tested in
``test_runtime_faults.py``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from poscon.agents.follower import FollowerAgent
from poscon.agents.links import bits, link_counts, links_for, own_faults, own_links, step_links
from poscon.coordinator.runtime.faults import PlannedFaults, run_plan, run_realization
from poscon.shared.errors import RunError, ScenarioError
from poscon.shared.model.fault_realization import cut_record, graph_link_rows
from poscon.shared.model.faults import MAX_DELAY, graph_links, loads_faults
from poscon.shared.model.load import load_scenario
from poscon.shared.model.seeded import switching_signal
from poscon.shared.record.rows import Shapes
from poscon.shared.record.trajectory import load_trajectory
from poscon.shared.sim.simulator import simulate
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import MAX_GRANT_FAULT_BYTES, MAX_WINDOW, Grant
from tests.conftest import hand_design
from tests.memory_run import RID, MemoryRun, assert_prefix_of


def faulty_run(sc, design, plan_text: str, T: int, seed: int, window: int, **kw) -> tuple[MemoryRun, object]:
    real = run_realization(loads_faults(plan_text, "plan.toml", sc), sc, T, seed)
    run = MemoryRun(sc, design, T=T, seed=seed, window=window, faults=real, **kw)
    return run, real


def expected_link_drops(real, sc) -> dict[int, int]:
    """Per follower, the planned drops of its follower in-links: one state each arrives and is
    let go (a leader link's x0 comes in the leader's blocks, not per link)."""
    d = np.asarray(real.drops)
    return {i: int(((d[:, 2] == i) & (d[:, 1] != 0)).sum()) for i in sc.ids}


def assert_exact_and_counted(run: MemoryRun, real) -> None:
    assert run.clock.error is None and run.clock.last_complete == run.T, run.clock.error
    ref = simulate(run.sc, run.design, steps=run.T, seed=run.seed, faults=real)
    got = run.trajectory()
    assert got.steps == run.T
    assert_prefix_of(got, ref)  # every array, fault_drops / fault_delays / fault_absent included
    want = expected_link_drops(real, run.sc)
    d = run.dropped()
    assert d[0] == {}
    for i in run.sc.ids:
        assert d[i] == ({"link_dropped": want[i]} if want[i] else {}), (i, d[i], want[i])


PLANS = {
    "drop": '[[fault]]\nkind = "drop"\nlinks = [[0, 5], [2, 3], [4, 5]]\nboth = true\nfrom = 7\nto = 33\n'
            '[[fault]]\nkind = "drop"\nlinks = "all"\nfrom = 61\nto = 64\n',
    "bernoulli": '[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.35\n',
    "gilbert": '[[fault]]\nkind = "gilbert"\nlinks = [[1, 2], [2, 1], [3, 5], [5, 4], [0, 3]]\np_enter = 0.15\n'
               'p_exit = 0.4\nloss = 0.9\nloss_good = 0.05\n',
    "delay": '[[fault]]\nkind = "delay"\nlinks = "all"\nd = 4\nfrom = 12\nto = 70\n'
             '[[fault]]\nkind = "delay"\nlinks = [[0, 5], [0, 3], [4, 5]]\nd = 16\n'
             '[[fault]]\nkind = "bernoulli"\nlinks = "all"\nboth = true\np = 0.25\n',
}


@pytest.mark.parametrize("window", [1, 16, 64])
@pytest.mark.parametrize("kind", sorted(PLANS))
def test_a_planned_run_equals_the_simulator_under_the_same_plan(kind, window):
    """paper (periodic switching, every 20 steps), seed 13: each kind of plan, each window."""
    sc = load_scenario("paper")
    run, real = faulty_run(sc, hand_design(sc, 0.3), PLANS[kind], T=130, seed=13, window=window)
    assert len(real.drops) + len(real.delays) > 20  # the plan does something
    run.run()
    assert_exact_and_counted(run, real)


# -- any plan, any seed (Hypothesis) -------------------------------------------------------------


@st.composite
def link_fault(draw, sc, T: int) -> str:
    """One [[fault]] table of a link kind, as TOML text, on links of ``sc``."""
    kind = draw(st.sampled_from(["drop", "bernoulli", "gilbert", "delay"]))
    known = sorted(graph_links(sc))
    lines = [f'kind = "{kind}"']
    if draw(st.booleans()):
        lines.append('links = "all"')
        both = draw(st.booleans())
    else:
        chosen = draw(st.lists(st.sampled_from(known), min_size=1, max_size=4, unique=True))
        lines.append("links = [" + ", ".join(f"[{j}, {i}]" for j, i in chosen) + "]")
        both = draw(st.booleans()) and all(j == 0 or (i, j) in known for j, i in chosen)
    if both:
        lines.append("both = true")
    start = draw(st.integers(0, T))
    lines.append(f"from = {start}")
    if draw(st.booleans()):
        lines.append(f"to = {draw(st.integers(start + 1, T + 5))}")
    prob = st.floats(0.0, 1.0, allow_nan=False)
    if kind == "bernoulli":
        lines.append(f"p = {draw(prob)!r}")
    elif kind == "gilbert":
        lines += [f"p_enter = {draw(prob)!r}", f"p_exit = {draw(prob)!r}", f"loss = {draw(prob)!r}"]
    elif kind == "delay":
        lines.append(f"d = {draw(st.integers(1, MAX_DELAY))}")
    return "[[fault]]\n" + "\n".join(lines) + "\n"


@st.composite
def planned_runs(draw):
    N = draw(st.integers(3, 7))
    sc = generate_scenario(N, seed=draw(st.integers(0, 50)), switching=draw(st.sampled_from(["random", "periodic"])),
                           dwell=draw(st.integers(1, 6)), controller=draw(st.sampled_from(["state", "output"])),
                           n_graphs=draw(st.integers(1, 3)))
    T = draw(st.integers(20, 110))
    text = "".join(draw(st.lists(link_fault(sc, T), min_size=1, max_size=3)))
    return sc, text, T, draw(st.integers(0, 10_000)), draw(st.sampled_from([1, 2, 16, 64]))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(planned_runs())
def test_any_plan_and_seed_reproduce_the_simulator(case):
    sc, text, T, seed, window = case
    run, real = faulty_run(sc, hand_design(sc, float(sc.mu)), text, T=T, seed=seed, window=window)
    run.run()
    assert_exact_and_counted(run, real)


# -- the clock's side ----------------------------------------------------------------------------


def grant_rows(g: Grant, sc) -> tuple[list[list[int]], list[list[int]]]:
    """A grant's masks as record rows [k, j, i] and [k, j, i, d] (bits in ``graph_link_rows`` order)."""
    links = [graph_link_rows(gr).tolist() for gr in sc.graphs]
    drops, delays = [], []
    for s, p in enumerate(g.sigma):
        k = g.first + s
        if g.drops:
            drops += [[k, *links[p][b]] for b in bits(g.drops[s])]
        if g.delays:
            m, ds = g.delays[s]
            delays += [[k, *links[p][b], d] for b, d in zip(bits(m), ds)]
    return drops, delays


def test_grants_carry_the_realization_of_their_steps():
    sc = load_scenario("paper")
    run, real = faulty_run(sc, hand_design(sc, 0.3), PLANS["delay"], T=150, seed=2, window=8)
    grants: list[Grant] = []
    width = link_counts(sc.graphs)
    run.network.bus().subscribe(keys.grant(RID), lambda b: grants.append(codec.decode_grant(b, RID, links=width)))
    run.run()
    assert run.clock.error is None
    for g in grants:
        last = g.first + len(g.sigma) - 1
        drops, delays = grant_rows(g, sc)
        assert drops == [r for r in real.drops.tolist() if g.first <= r[0] <= last]
        assert delays == [r for r in real.delays.tolist() if g.first <= r[0] <= last]
    assert {r[0] for g in grants for r in grant_rows(g, sc)[1]} == set(real.delays[:, 0].tolist())


def test_a_grants_link_masks_stay_within_their_byte_budget():
    """3000 followers, 9058 links a graph, half lost at every step: 257 steps of masks would not
    fit the budget; the clock opens as many as fit (one step at least), and they carry the plan."""
    sc = generate_scenario(3000, seed=1, extra_edges=1500)
    T = 300
    sigma = switching_signal(sc, T, 0)
    real = run_realization(loads_faults('[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.5\n', "p", sc), sc, T, 0)
    pf = PlannedFaults(real, sc, T, sigma)
    for first in (0, 150):
        last = pf.limit(first, first + MAX_WINDOW - 1)
        assert first < last < first + MAX_WINDOW - 1
        drops, delays = pf.masks(first, last)
        g = Grant(run_id=RID, upto=last, first=first, sigma=tuple(int(p) for p in sigma[first:last + 1]),
                  window=MAX_WINDOW, drops=drops, delays=delays)
        payload = codec.encode(g)
        assert MAX_GRANT_FAULT_BYTES // 4 < len(payload) <= MAX_GRANT_FAULT_BYTES
        back = codec.decode_grant(payload, RID, links=link_counts(sc.graphs))
        assert back == g and grant_rows(back, sc)[0] == [r for r in real.drops.tolist() if first <= r[0] <= last]
    assert pf.limit(T - 3, T) == T  # the final step T has no masks


def test_a_realization_of_another_run_is_refused():
    sc = load_scenario("paper")
    real = run_realization(loads_faults(PLANS["bernoulli"], "p", sc), sc, 100, 1)
    with pytest.raises(ScenarioError, match="another switching signal"):
        PlannedFaults(real, sc, 120, switching_signal(sc, 120, 1))


def test_a_crash_plan_drops_every_link_of_the_absent_follower_in_the_grants():
    """The clock sends a crashed follower's links as dropped while it is absent (its own row of
    the first absent step aside, it neither sends nor is waited for)."""
    sc = load_scenario("paper")
    plan = loads_faults('[[fault]]\nkind = "crash"\nagent = 3\nstep = 10\nrestart_after = 5\n', "p", sc)
    T = 40
    sigma = switching_signal(sc, T, 1)
    real = run_realization(plan, sc, T, 1)
    drops, _ = PlannedFaults(real, sc, T, sigma).masks(0, T - 1)
    for k in range(T):
        rows = real.links[sigma[k]]
        touching = {b for b, (j, i) in enumerate(rows.tolist()) if 3 in (j, i)}
        got = {b for b in range(len(rows)) if drops[k] >> b & 1}
        assert got == (touching if 10 <= k < 15 else set()), k


def test_a_given_plan_replaces_the_scenarios_own(tmp_path):
    sc = load_scenario("paper")
    own = sc.with_changes(faults=loads_faults(PLANS["drop"], "own", sc))
    path = tmp_path / "given.toml"
    path.write_text(PLANS["gilbert"])
    assert run_plan(own, None).source == "own"
    assert run_plan(own, path).source == str(path)
    assert run_plan(sc, None) is None


# -- what the followers let go -------------------------------------------------------------------


def test_a_grant_whose_masks_do_not_fit_the_graphs_is_dropped_as_malformed():
    """A rogue repeats every grant with one more bit in the first step's drop mask, beyond the
    links of that step's graph: every agent drops each copy ("malformed"), nothing changes."""
    sc = load_scenario("paper")
    run, real = faulty_run(sc, hand_design(sc, 0.3), PLANS["bernoulli"], T=120, seed=5, window=16)
    rogue = run.network.bus()
    pub = rogue.publisher(keys.grant(RID))
    width = link_counts(sc.graphs)
    forged = []

    def on_grant(payload: bytes) -> None:
        g = codec.decode_grant(payload, RID)
        if g.drops and len(forged) < 50 and not g.drops[0] >> width[g.sigma[0]]:  # not our own copy
            forged.append(g)
            drops = (g.drops[0] | 1 << width[g.sigma[0]], *g.drops[1:])
            pub.put(codec.encode(Grant(run_id=RID, upto=g.upto, first=g.first, sigma=g.sigma, window=g.window,
                                       drops=drops, delays=g.delays)))

    rogue.subscribe(keys.grant(RID), on_grant)
    run.run()
    assert forged
    d = run.dropped()
    for a in (0, *sc.ids):
        assert d[a].pop("malformed") == len(forged), a
    assert_prefix_of(run.trajectory(), simulate(sc, run.design, steps=run.T, seed=5, faults=real))
    want = expected_link_drops(real, sc)
    assert all(d[i] == ({"link_dropped": want[i]} if want[i] else {}) for i in sc.ids), d


def test_a_followers_bits_name_its_in_links_and_keep_the_summation_order():
    sc = load_scenario("paper")  # G1: follower 5 hears 0, 3, 4; G2: follower 3 hears 0, 2, 4
    own = own_links(sc.graphs, 5)
    rows = [graph_link_rows(g).tolist() for g in sc.graphs]
    assert sorted(own[0].sender.values()) == [0, 3, 4] and all(rows[0][b] == [j, 5] for b, j in own[0].sender.items())
    everything = sum(1 << b for b in range(len(rows[0])))
    g = Grant(run_id=RID, upto=3, first=2, sigma=(0, 0), window=4, drops=(everything, 0),
              delays=((0, ()), (own[0].mask & -own[0].mask, (2,))))
    assert own_faults(g, own, 0) == {2: ([0, 3, 4], {}), 3: ([], {0: 2})}
    assert own_faults(g, own, 3) == {3: ([], {0: 2})}
    sl = step_links((0, 2, 4, 6), 1, 7, [2], {4: 3})
    assert sl.nb == (0, 4, 6) and sl.reads == ((0, 7), (4, 4), (6, 7)) and sl.cut == frozenset({2})
    assert sl.need == ((4, 1), (6, 1)) and sl.hears_leader
    cache: dict = {}
    a, b = links_for(cache, (0, 2, 4), 1, 7, [0, 4], {}), links_for(cache, (0, 2, 4), 1, 9, [0, 4], {})
    assert a is b and a.nb == (2,) and a.reads is None and not a.hears_leader  # drops only: shared


def test_a_follower_without_delays_refuses_a_plan_with_delays():
    """Followers started without --delays keep no earlier states: under a plan that delays their
    links each one that gets a delay fails naming --delays, and the clock aborts the run."""
    sc = load_scenario("paper")
    run, real = faulty_run(sc, hand_design(sc, 0.3), PLANS["delay"], T=100, seed=3, window=16, delays=False,
                           deadline=0.5)
    run.run(stop_agents=False)
    assert run.clock.error is not None and run.clock.last_complete < 100
    delayed = {int(i) for i in real.delays[:, 2]}
    assert delayed
    for i in delayed:
        e = run.results[i]
        assert isinstance(e, RunError) and "started without --delays" in str(e), (i, e)


# -- the record ----------------------------------------------------------------------------------


class FaultSink:
    """Keeps what every ``log_block`` call was given of the steps and of the fault record."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, int, object]] = []

    def log_block(self, first, sigma, x0, rows, faults=None) -> None:
        self.calls.append((first, len(sigma), faults))


def test_the_sink_gets_each_blocks_fault_rows_with_the_block():
    """The sink draws the effective graph from the fault rows of the steps it is handed: every
    drop and delay row reaches it once, in the call holding its step (as ``poscon replay``)."""
    sc = load_scenario("paper")
    sink = FaultSink()
    run, real = faulty_run(sc, hand_design(sc, 0.3), PLANS["drop"] + PLANS["delay"], T=140, seed=21,
                           window=16, sink=sink)
    run.run()
    assert run.clock.error is None and len(sink.calls) > 1
    drops, delays = [], []
    for first, n, f in sink.calls:
        if f is None:
            continue
        assert all(first <= k < first + n for k in f.drops[:, 0].tolist() + f.delays[:, 0].tolist())
        drops += f.drops.tolist()
        delays += f.delays.tolist()
    assert drops == real.drops.tolist() and delays == real.delays.tolist()
    assert [c[0] for c in sink.calls] == sorted(c[0] for c in sink.calls)


def test_an_aborted_faulty_run_keeps_the_faults_of_the_steps_it_has(tmp_path):
    """Follower 2 is cut off after sending w(40): the record stops at the last complete step and
    its fault arrays are the realization's rows of those steps; summary.json has the faults."""
    sc = load_scenario("paper")
    shapes = Shapes.of(sc)
    cut = {2: lambda key, p: "/obs/" in key and codec.decode_observer_state(p, shapes).step >= 40}
    run, real = faulty_run(sc, hand_design(sc, 0.3), PLANS["bernoulli"], T=300, seed=9, window=4,
                           deadline=0.5, cut_when=cut)
    run.run()
    K = run.clock.last_complete
    assert run.clock.error is not None and 30 <= K <= 40
    traj = run.trajectory()
    assert_prefix_of(traj, simulate(sc, run.design, steps=300, seed=9, faults=real))
    for key, want in cut_record(real.arrays(), K).items():
        np.testing.assert_array_equal(traj.faults[key], want, strict=True)
    run.recorder.write(tmp_path / "run", run.design, {"status": "aborted"}, last_complete=K, seed=9)
    back = load_trajectory(tmp_path / "run")
    for key, want in cut_record(real.arrays(), K).items():
        np.testing.assert_array_equal(back.faults[key], want, strict=True)
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["faults"]["drops"] == len(cut_record(real.arrays(), K)["fault_drops"]) > 0
    assert s["faults"]["steps"] == K and s["faults"]["error_bound"]["certified"] in (True, False)


def test_follower_state_stays_bounded_under_faults():
    """Kept states (MAX_DELAY steps under delays) and per-step links must not grow with T."""
    sc = load_scenario("paper")
    T = 3 * MAX_WINDOW + 17
    run, real = faulty_run(sc, hand_design(sc, 0.3), PLANS["delay"].replace("to = 70", f"to = {T}"), T=T, seed=4,
                           window=64)
    run.run()
    assert run.clock.error is None
    for a in run.agents:
        if isinstance(a, FollowerAgent):
            assert len(a.inbox) <= MAX_DELAY + 1 and len(a.lead) <= MAX_DELAY + 1, a.name
            assert len(a.links_at) <= MAX_WINDOW + 64 and len(a.sigma) <= MAX_WINDOW, a.name
