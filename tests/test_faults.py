"""Fault plans and their realization: every bad plan is rejected naming file, fault and field; the
seeded realization is reproducible, has the loss statistics its kind promises, touches only links
in use, and survives its record form."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from poscon.shared.errors import ScenarioError
from poscon.shared.model.fault_realization import (RECORD_KEYS, FaultRealization, graph_link_rows,
                                                   realization_from_arrays, realize)
from poscon.shared.model.faults import (MAX_DELAY, Bernoulli, Crash, Delay, Drop, Freeze, Gilbert, load_faults,
                                        parse_faults)
from poscon.shared.model.scenario import Follower, Graph, Leader, Scenario, Switching

PAPER_A0 = np.array([[1.0, 0, 0], [0, 0, 1], [0, 1, 0]])
SIGMAS = 5.0
"""Statistical checks allow 5 standard deviations (a false failure about once in 2 million)."""


def make_scenario(N: int, graphs: list[tuple[list[tuple[int, int]], list[int]]], A0: np.ndarray = PAPER_A0,
                  seed: int = 0) -> Scenario:
    """Followers 1..N (1-state plants: only the graphs matter here); graphs as (arcs, leader)."""
    n0 = A0.shape[0]
    followers = tuple(Follower(id=i, A=np.array([[0.5]]), B=np.array([[1.0]]), C=np.ones((1, 1)))
                      for i in range(1, N + 1))
    gs = tuple(Graph(name=f"G{p + 1}", arcs=tuple(sorted(set(arcs))), leader=tuple(sorted(lead)))
               for p, (arcs, lead) in enumerate(graphs))
    return Scenario(name="t", steps=10, controller="state", mu=0.1, seed=seed, initial_range=(0.0, 1.0),
                    leader=Leader(A=A0, C=np.ones((1, n0))), followers=followers, graphs=gs,
                    switching=Switching("periodic", 1, tuple(g.name for g in gs)), source="t.toml")


def edges(*pairs: tuple[int, int]) -> list[tuple[int, int]]:
    """Both arcs of each undirected edge."""
    return [a for i, j in pairs for a in ((i, j), (j, i))]


# G1: path 1-2-3 with the leader at 1 and the one-way arc 3 -> 1; G2: edge 2-3, leader at 2 and 3
SC = make_scenario(3, [(edges((1, 2), (2, 3)) + [(3, 1)], [1]), (edges((2, 3)), [2, 3])])


def alternating(T: int) -> np.ndarray:
    return np.arange(T, dtype=np.int64) % 2


def plan(*tables: dict):
    return parse_faults(list(tables), "plan.toml", SC)


# ---- parsing ---------------------------------------------------------------------------------

def test_every_kind_parses_with_its_defaults():
    p = plan({"kind": "drop", "links": [[2, 1]], "both": True, "from": 3, "to": 7},
             {"kind": "bernoulli", "links": "all", "p": 0.25},
             {"kind": "gilbert", "links": [[0, 1]], "p_enter": 0.1, "p_exit": 0.5},
             {"kind": "delay", "links": [[3, 2], [2, 3]], "d": MAX_DELAY, "to": 9},
             {"kind": "crash", "agent": 2, "step": 4, "restart_after": 3},
             {"kind": "crash", "agent": 3, "step": 1},
             {"kind": "freeze", "agent": 1, "step": 2, "seconds": 1.5})
    f = p.faults
    assert f[0] == Drop(number=1, links=((1, 2), (2, 1)), both=True, start=3, stop=7)
    assert f[1] == Bernoulli(number=2, links=None, both=False, start=0, stop=None, p=0.25)
    assert f[2] == Gilbert(number=3, links=((0, 1),), both=False, start=0, stop=None, p_enter=0.1, p_exit=0.5,
                           loss=1.0, loss_good=0.0)
    assert f[3] == Delay(number=4, links=((2, 3), (3, 2)), both=False, start=0, stop=9, d=MAX_DELAY)
    assert f[4] == Crash(number=5, agent=2, step=4, restart_after=3)
    assert f[5] == Crash(number=6, agent=3, step=1, restart_after=None)
    assert f[6] == Freeze(number=7, agent=1, step=2, seconds=1.5)
    assert p.has_delays and p.has_crashes and p.freezes == (f[6],)


def test_load_faults_reads_a_plan_file(tmp_path):
    path = tmp_path / "plan.toml"
    path.write_text('description = "x"\n[[fault]]\nkind = "bernoulli"\nlinks = [[1, 2]]\np = 0.5\n')
    p = load_faults(path, SC)
    assert p.source == str(path) and p.faults == (Bernoulli(1, ((1, 2),), False, 0, None, 0.5),)


BAD = [
    ({"links": "all"}, "fault #1", "missing required key 'kind'"),
    ({"kind": "lose", "links": "all"}, "fault #1: kind", "unknown kind 'lose'"),
    ({"kind": "drop", "links": "all", "prob": 1}, "fault #1 (drop): prob", "unknown key"),
    ({"kind": "bernoulli", "links": "all"}, "fault #1 (bernoulli): p", "missing required key"),
    ({"kind": "drop", "links": [[9, 1]]}, "fault #1 (drop): links", "unknown agent 9"),
    ({"kind": "drop", "links": [[1, 3]]}, "fault #1 (drop): links", "1 -> 3 exists in no graph"),
    ({"kind": "drop", "links": [[0, 2], [0, 3], [0, 2], [1, 0]]}, "(drop): links", "leader (0) hears no one"),
    ({"kind": "drop", "links": [[2, 2]]}, "(drop): links", "self-loop"),
    ({"kind": "drop", "links": [[1, 2, 3]]}, "(drop): links", "expected a pair"),
    ({"kind": "drop", "links": []}, "(drop): links", "non-empty list"),
    ({"kind": "drop", "links": "some"}, "(drop): links", '"all"'),
    ({"kind": "drop", "links": [[3, 1]], "both": True}, "fault #1 (drop): both", "reverse link 1 -> 3"),
    ({"kind": "drop", "links": "all", "both": "yes"}, "(drop): both", "true or false"),
    ({"kind": "bernoulli", "links": "all", "p": 1.5}, "fault #1 (bernoulli): p", "must be in [0, 1]"),
    ({"kind": "bernoulli", "links": "all", "p": -0.1}, "(bernoulli): p", "must be in [0, 1]"),
    ({"kind": "bernoulli", "links": "all", "p": True}, "(bernoulli): p", "finite number"),
    ({"kind": "bernoulli", "links": "all", "p": math.nan}, "(bernoulli): p", "finite number"),
    ({"kind": "gilbert", "links": "all", "p_enter": 0.1, "p_exit": 2}, "(gilbert): p_exit", "[0, 1]"),
    ({"kind": "gilbert", "links": "all", "p_enter": 0.1, "p_exit": 0.2, "loss": -1}, "(gilbert): loss", "[0, 1]"),
    ({"kind": "gilbert", "links": "all", "p_enter": 0.1, "p_exit": 0.2, "loss_good": 3}, "(gilbert): loss_good",
     "[0, 1]"),
    ({"kind": "drop", "links": "all", "from": 5, "to": 3}, "fault #1 (drop): to", "reversed step range"),
    ({"kind": "drop", "links": "all", "from": 5, "to": 5}, "(drop): to", "empty step range"),
    ({"kind": "drop", "links": "all", "from": -1}, "(drop): from", "must be >= 0"),
    ({"kind": "drop", "links": "all", "to": 2.5}, "(drop): to", "expected an integer"),
    ({"kind": "delay", "links": "all", "d": MAX_DELAY + 1}, "fault #1 (delay): d", "beyond the maximum"),
    ({"kind": "delay", "links": "all", "d": 0}, "(delay): d", "must be >= 1"),
    ({"kind": "crash", "agent": 0, "step": 3}, "fault #1 (crash): agent", "crash of the leader (0) is not supported"),
    ({"kind": "freeze", "agent": 0, "step": 3, "seconds": 1}, "(freeze): agent", "not supported"),
    ({"kind": "crash", "agent": 7, "step": 3}, "(crash): agent", "unknown agent 7"),
    ({"kind": "crash", "agent": 1, "step": -3}, "(crash): step", "must be >= 0"),
    ({"kind": "crash", "agent": 1, "step": 3, "restart_after": 0}, "(crash): restart_after", "must be >= 1"),
    ({"kind": "crash", "agent": 1, "step": 3, "links": "all"}, "(crash): links", "unknown key"),
    ({"kind": "freeze", "agent": 1, "step": 3, "seconds": 0}, "(freeze): seconds", "must be > 0"),
    ({"kind": "freeze", "agent": 1, "step": 3, "seconds": -2}, "(freeze): seconds", "must be in"),
    ({"kind": "freeze", "agent": 1, "step": 3, "seconds": math.inf}, "(freeze): seconds", "finite"),
]


@pytest.mark.parametrize("table, where, problem", BAD)
def test_bad_fault_is_named_with_its_field(table, where, problem):
    with pytest.raises(ScenarioError) as e:
        plan({"kind": "drop", "links": "all"}, table)  # the bad one is the second fault
    assert e.value.where.startswith("plan.toml: ")
    assert where.replace("fault #1", "fault #2") in e.value.where, str(e.value)
    assert problem in e.value.problem, str(e.value)


@pytest.mark.parametrize("text, where, problem", [
    ("[[fault]\n", "plan.toml", "not valid TOML"),
    ('name = "x"\n[[fault]]\nkind = "drop"\nlinks = "all"\n', "plan.toml: name", "unknown key"),
    ('description = "nothing"\n', "plan.toml", "at least one fault"),
    ("fault = 3\n", "plan.toml: fault", "[[fault]] tables"),
])
def test_bad_plan_file(tmp_path, text, where, problem):
    path = tmp_path / "plan.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as e:
        load_faults(path, SC)
    assert e.value.where == str(tmp_path / where) and problem in e.value.problem, str(e.value)


def test_missing_plan_file(tmp_path):
    with pytest.raises(ScenarioError, match="no such fault plan file"):
        load_faults(tmp_path / "none.toml", SC)


# ---- realization -----------------------------------------------------------------------------

def rows_of(r: FaultRealization) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in r.arrays().items()}


def assert_same(a: FaultRealization, b: FaultRealization) -> None:
    for k in RECORD_KEYS:
        assert_array_equal(a.arrays()[k], b.arrays()[k])


def in_use(sc: Scenario, p: int, j: int, i: int) -> bool:
    g = sc.graphs[p]
    return (j == 0 and i in g.leader) or (j, i) in g.arcs


RANDOM = ({"kind": "bernoulli", "links": "all", "p": 0.5},
          {"kind": "gilbert", "links": "all", "p_enter": 0.3, "p_exit": 0.4, "loss": 0.9, "loss_good": 0.1},
          {"kind": "delay", "links": "all", "d": 3, "from": 2, "to": 40})


def test_same_seed_same_realization_other_seed_other():
    p, sig = plan(*RANDOM), alternating(300)
    assert_same(realize(p, SC, sig, seed=11), realize(p, SC, sig, seed=11))
    for kind in range(2):  # each random kind on its own: another seed draws other losses
        one = plan(RANDOM[kind])
        assert not np.array_equal(realize(one, SC, sig, seed=11).drops, realize(one, SC, sig, seed=12).drops)
    # the scenario's seed is the default
    assert_same(realize(p, SC, sig), realize(p, SC, sig, seed=SC.seed))


def test_only_links_in_use_drop_and_a_longer_run_extends_a_shorter_one():
    p = plan(*RANDOM)
    long = realize(p, SC, alternating(400), seed=3)
    for k, j, i in long.drops.tolist():
        assert in_use(SC, k % 2, j, i)
    for k, j, i, d in long.delays.tolist():
        assert in_use(SC, k % 2, j, i) and 1 <= d <= min(3, k)
    short = realize(p, SC, alternating(150), seed=3)
    assert_array_equal(short.drops, long.drops[long.drops[:, 0] < 150])
    assert_array_equal(short.delays, long.delays[long.delays[:, 0] < 150])


def test_drop_window_is_exact_and_a_link_not_in_use_changes_nothing():
    T = 30
    r = realize(plan({"kind": "drop", "links": [[1, 2], [0, 3]], "both": True, "from": 4, "to": 17}), SC,
                alternating(T))
    want = [[k, j, i] for k in range(4, 17) for j, i in ((0, 3), (1, 2), (2, 1)) if in_use(SC, k % 2, j, i)]
    assert_array_equal(r.drops, np.array(want))
    for k in range(T):
        kept = r.effective_graph(SC, k)
        full = SC.graphs[k % 2]
        gone = {(j, i) for j, i in r.dropped(k).tolist()}
        assert set(kept.arcs) | {(0, i) for i in kept.leader} == ({*full.arcs} | {(0, i) for i in full.leader}) - gone
        assert bool(gone) == (4 <= k < 17)  # G1 uses 1 <-> 2, G2 uses 0 -> 3


def test_bernoulli_frequency_within_a_binomial_bound_and_pairs_drop_together():
    sc = make_scenario(2, [(edges((1, 2)), [1])])
    T, p = 20000, 0.3
    r = realize(parse_faults([{"kind": "bernoulli", "links": "all", "p": p}], "p.toml", sc), sc, np.zeros(T, int), 5)
    for j, i in ((0, 1), (1, 2), (2, 1)):
        n = int(np.sum((r.drops[:, 1] == j) & (r.drops[:, 2] == i)))
        assert abs(n - p * T) <= SIGMAS * math.sqrt(T * p * (1 - p)), (j, i, n)
    steps = [set(r.drops[(r.drops[:, 1] == a) & (r.drops[:, 2] == b), 0].tolist()) for a, b in ((1, 2), (2, 1))]
    both = len(steps[0] & steps[1])  # independent directions: both down p^2 of the time
    assert abs(both - p * p * T) <= SIGMAS * math.sqrt(T * p * p * (1 - p * p))
    paired = realize(parse_faults([{"kind": "bernoulli", "links": [[1, 2]], "both": True, "p": p}], "p.toml", sc),
                     sc, np.zeros(T, int), 5)
    a = paired.drops[(paired.drops[:, 1] == 1), 0]
    assert_array_equal(a, paired.drops[(paired.drops[:, 1] == 2), 0])
    assert abs(len(a) - p * T) <= SIGMAS * math.sqrt(T * p * (1 - p))


def runs(steps: np.ndarray, T: int) -> tuple[list[int], list[int]]:
    """(lengths of the runs of consecutive steps in ``steps``, of the gaps between), runs touching
    step 0 or T excluded (cut by the window)."""
    down = np.zeros(T, bool)
    down[steps] = True
    edges_ = np.flatnonzero(np.diff(down.astype(int))) + 1
    bounds = np.concatenate([[0], edges_, [T]])
    lengths = np.diff(bounds)[1:-1]
    first_down = down[bounds[1]]
    bursts = lengths[0 if first_down else 1::2]
    gaps = lengths[1 if first_down else 0::2]
    return bursts.tolist(), gaps.tolist()


def test_gilbert_bursts_last_one_over_p_exit():
    sc = make_scenario(2, [(edges((1, 2)), [1])])
    T, p_enter, p_exit = 60000, 0.05, 0.25
    f = {"kind": "gilbert", "links": [[1, 2]], "p_enter": p_enter, "p_exit": p_exit}
    r = realize(parse_faults([f], "p.toml", sc), sc, np.zeros(T, int), 9)
    bursts, gaps = runs(r.drops[:, 0], T)
    for lengths, q in ((bursts, p_exit), (gaps, p_enter)):  # geometric: mean 1/q, variance (1-q)/q^2
        n = len(lengths)
        assert n > 500
        assert abs(np.mean(lengths) - 1 / q) <= SIGMAS * math.sqrt((1 - q) / q ** 2 / n), (q, np.mean(lengths))
    bad_share = p_enter / (p_enter + p_exit)  # the chain's stationary share of bad steps
    assert abs(len(r.drops) / T - bad_share) < 0.02  # ~5 sd: 60000 steps are ~2500 independent cycles
    # a lossless bad state drops nothing; p_enter = 0 never enters it
    for g in ({"loss": 0.0}, {"p_enter": 0.0}):
        quiet = parse_faults([{**f, **g}], "p.toml", sc)
        assert len(realize(quiet, sc, np.zeros(2000, int), 9).drops) == 0


def test_delays_take_the_largest_d_never_reach_before_0_and_yield_to_drops():
    r = realize(plan({"kind": "delay", "links": [[1, 2]], "d": 2, "to": 10},
                     {"kind": "delay", "links": [[1, 2]], "d": 5, "from": 4, "to": 8},
                     {"kind": "drop", "links": [[1, 2]], "from": 6, "to": 7}), SC, np.zeros(12, int))
    want = [[1, 1, 2, 1], [2, 1, 2, 2], [3, 1, 2, 2], [4, 1, 2, 4], [5, 1, 2, 5], [7, 1, 2, 5], [8, 1, 2, 2],
            [9, 1, 2, 2]]
    assert_array_equal(r.delays, np.array(want))
    assert_array_equal(r.delayed(4), [[1, 2, 4]])
    assert len(r.delayed(6)) == 0 and r.dropped(6).tolist() == [[1, 2]]


def test_crash_drops_every_link_of_the_follower_until_it_restarts():
    T = 20
    r = realize(plan({"kind": "crash", "agent": 2, "step": 5, "restart_after": 4},
                     {"kind": "crash", "agent": 2, "step": 8, "restart_after": 2},  # merges with the first
                     {"kind": "crash", "agent": 3, "step": 15},
                     {"kind": "crash", "agent": 1, "step": 40},  # beyond the run
                     {"kind": "delay", "links": "all", "d": 1},
                     {"kind": "freeze", "agent": 1, "step": 3, "seconds": 2.0}), SC, alternating(T))
    assert r.absent.tolist() == [[2, 5, 10], [3, 15, 20]]
    for k in range(T):
        who = {2} if 5 <= k < 10 else {3} if k >= 15 else set()
        assert set(r.absent_at(k).tolist()) == who
        links = graph_link_rows(SC.graphs[k % 2]).tolist()
        assert r.dropped(k).tolist() == [[j, i] for j, i in links if {j, i} & who]
        assert all(not {j, i} & who for j, i, _ in r.delayed(k).tolist())
    assert len(r.drops) == 0  # absence is not written as drop rows


def test_record_round_trip_through_npz(tmp_path):
    r = realize(plan(*RANDOM, {"kind": "crash", "agent": 1, "step": 20, "restart_after": 5}), SC, alternating(90), 4)
    np.savez(tmp_path / "t.npz", **r.arrays())
    with np.load(tmp_path / "t.npz") as z:
        back = realization_from_arrays(dict(z), SC, alternating(90), "t.npz")
    assert_same(r, back)
    for k in range(90):
        assert_array_equal(r.dropped(k), back.dropped(k))
        assert_array_equal(r.delayed(k), back.delayed(k))
    empty = realization_from_arrays({}, SC, alternating(5))
    assert not empty.has_delays and not empty.has_absence and len(empty.dropped(3)) == 0


@pytest.mark.parametrize("key, rows, problem", [
    ("fault_drops", [[0, 0, 2]], "0 -> 2 is not in use at step 0 (graph 'G1')"),
    ("fault_drops", [[2, 1, 2], [0, 1, 2]], "not sorted"),
    ("fault_drops", [[2, 1, 2], [2, 1, 2]], "given twice"),
    ("fault_drops", [[9, 1, 2]], "step outside [0, 6)"),
    ("fault_drops", [[0.0, 1, 2]], "integer array"),
    ("fault_drops", [[0, 1]], "shape (rows, 3)"),
    ("fault_delays", [[2, 1, 2, 3]], "1 <= d <= min(k, MAX_DELAY"),
    ("fault_delays", [[4, 1, 2, 0]], "1 <= d"),
    ("fault_absent", [[2, 3, 3]], "start < stop"),
    ("fault_absent", [[2, 0, 3], [2, 3, 5]], "touches"),
    ("fault_absent", [[5, 0, 3]], "unknown follower 5"),
])
def test_bad_record_is_named(key, rows, problem):
    with pytest.raises(ScenarioError) as e:
        realization_from_arrays({key: np.array(rows)}, SC, alternating(6), "run/trajectory.npz")
    assert e.value.where == f"run/trajectory.npz: {key}" and problem in e.value.problem, str(e.value)


def test_record_delay_on_a_link_not_used_is_rejected():
    for arrays in ({"fault_drops": np.array([[2, 1, 2]]), "fault_delays": np.array([[2, 1, 2, 1]])},
                   {"fault_absent": np.array([[1, 0, 4]]), "fault_delays": np.array([[2, 1, 2, 1]])}):
        with pytest.raises(ScenarioError, match="not used at that step"):
            realization_from_arrays(arrays, SC, alternating(6))
