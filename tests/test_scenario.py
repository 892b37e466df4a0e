"""Scenario files: every kind of bad file is rejected naming file, field and agent; dumps/loads round-trips."""

from __future__ import annotations

import pytest
from numpy.testing import assert_array_equal

from poscon.shared.errors import ScenarioError
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.model.dump import dumps_scenario
from poscon.shared.model.load import builtin_names, load_scenario, loads_scenario
from poscon.shared.model.seeded import switching_signal, initial_states

GOOD = """
name = "t"
steps = 10
mu = 0.2
seed = 3
[initial]
range = [0.0, 2.0]
[leader]
A = [[1]]
C = [[1]]
[[follower]]
id = 1
A = [[0.5]]
B = [[1]]
C = [[1]]
[[follower]]
id = 2
A = [[0.2, 0.1], [0.3, 0.4]]
B = [[1], [0.5]]
C = [[1, 1]]
[[graph]]
name = "G1"
edges = [[1, 2]]
leader = [1]
[[graph]]
name = "G2"
edges = [[1, 2]]
leader = [2]
[switching]
kind = "periodic"
dwell = 2
order = ["G1", "G2"]
"""

SRC = "bad.toml"


def rejected(text: str, *needles: str) -> str:
    with pytest.raises(ScenarioError) as e:
        loads_scenario(text, SRC)
    msg = str(e.value)
    assert msg.startswith(SRC), msg
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"
    return msg


def test_good_file_parses():
    sc = loads_scenario(GOOD, SRC)
    assert sc.ids == (1, 2) and sc.N == 2 and sc.mu == 0.2 and sc.follower(2).n == 2


@pytest.mark.parametrize("old,new,needles", [
    # wrong shape (B of follower 2 has 3 rows, A has 2)
    ("B = [[1], [0.5]]", "B = [[1], [0.5], [2]]", ("follower 2: B", "expected shape (2, m) but found (3, 1)")),
    # C with the wrong number of outputs
    ("C = [[1, 1]]", "C = [[1, 1], [0, 1]]", ("follower 2: C", "expected shape (1, 2)")),
    # non-square A
    ("A = [[0.2, 0.1], [0.3, 0.4]]", "A = [[0.2, 0.1]]", ("follower 2: A", "square")),
    # ragged matrix
    ("A = [[0.2, 0.1], [0.3, 0.4]]", "A = [[0.2, 0.1], [0.3]]", ("follower 2: A", "different")),
    # non-finite
    ("[leader]\nA = [[1]]", "[leader]\nA = [[nan]]", ("leader: A", "not finite")),
    ("A = [[0.5]]", "A = [[inf]]", ("follower 1: A", "not finite")),
    # not a number
    ("A = [[0.5]]", 'A = [["x"]]', ("follower 1: A", "not a number")),
    # a vector where a matrix is expected
    ("B = [[1], [0.5]]", "B = [1, 0.5]", ("follower 2: B", "list of rows")),
    # negative initial state
    ("id = 1\n", "id = 1\nx = [-1.0]\n", ("follower 1: x", "nonnegative")),
    ("C = [[1]]\n[[follower]]", "C = [[1]]\nx = [-0.5]\n[[follower]]", ("leader: x", "nonnegative")),
    # wrong initial-state length
    ("id = 2\n", "id = 2\nx = [1.0]\n", ("follower 2: x", "expected length 2")),
    # unknown keys
    ("id = 1\n", "id = 1\nK2 = [[1]]\n", ("follower 1", "unknown key 'K2'")),
    ("steps = 10", "steps = 10\nstepz = 3", ("unknown key 'stepz'",)),
    ("kind = \"periodic\"", "kind = \"periodic\"\nperiod = 3", ("switching", "unknown key 'period'")),
    # unknown agent in an edge, the leader in an edge, self-loop, edge given twice
    ("edges = [[1, 2]]\nleader = [1]", "edges = [[1, 7]]\nleader = [1]", ("graph 'G1': edges", "unknown agent 7")),
    ("edges = [[1, 2]]\nleader = [1]", "edges = [[0, 2]]\nleader = [1]", ("graph 'G1': edges", "leader")),
    ("edges = [[1, 2]]\nleader = [1]", "edges = [[1, 1]]\nleader = [1]", ("graph 'G1': edges", "self-loop")),
    ("edges = [[1, 2]]\nleader = [1]", "edges = [[1, 2], [2, 1]]\nleader = [1]", ("graph 'G1': edges", "twice")),
    # unknown agent among leader links
    ("edges = [[1, 2]]\nleader = [2]", "edges = [[1, 2]]\nleader = [9]", ("graph 'G2': leader", "unknown agent 9")),
    # duplicate id
    ("id = 2", "id = 1", ("follower 1: id", "duplicate follower id 1")),
    # duplicate graph name
    ('name = "G2"', 'name = "G1"', ("graph 'G1': name", "duplicate graph name")),
    # missing graph in the switching order
    ('order = ["G1", "G2"]', 'order = ["G1", "G3"]', ("switching: order", "'G3' is not defined")),
    # missing required key
    ("B = [[1]]\nC = [[1]]\n[[follower]]", "B = [[1]]\n[[follower]]", ("follower 1", "missing required key 'C'")),
    # bad scalars
    ("mu = 0.2", "mu = -1", ("mu", "positive number")),
    ("mu = 0.2", 'mu = "fast"', ("mu", "auto")),
    ("steps = 10", "steps = 0", ("steps", ">= 1")),
    ("range = [0.0, 2.0]", "range = [-1.0, 2.0]", ("initial: range", "0 <= lo")),
    ('kind = "periodic"', 'kind = "sometimes"', ("switching: kind",)),
    ("id = 2", "id = 0", ("id", ">= 1")),
])
def test_bad_files_are_rejected_with_file_field_agent(old, new, needles):
    assert old in GOOD, old
    rejected(GOOD.replace(old, new, 1), *needles)


def test_bad_toml():
    rejected(GOOD + "\n[[[", "not valid TOML")


def test_negative_system_entries_are_not_a_parse_error():
    """Design decision: negative A/B/C entries are for `follower.nonnegative` to report."""
    sc = loads_scenario(GOOD.replace("A = [[0.5]]", "A = [[-0.5]]"), SRC)
    assert sc.follower(1).A[0, 0] == -0.5


def test_load_scenario_names_the_path(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text(GOOD.replace("id = 2", "id = 1"), encoding="utf-8")
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    assert str(p) in str(e.value) and "follower 1: id" in str(e.value)
    with pytest.raises(ScenarioError) as e:
        load_scenario(tmp_path / "absent.toml")
    assert "no such scenario" in str(e.value)


def test_builtins_exist():
    assert {"paper", "paper-copositive", "paper-repaired"} <= set(builtin_names())


def _same(a, b) -> None:
    assert (a.name, a.steps, a.controller, a.mu, a.seed, a.initial_range, a.description) == \
           (b.name, b.steps, b.controller, b.mu, b.seed, b.initial_range, b.description)
    assert_array_equal(a.leader.A, b.leader.A)
    assert_array_equal(a.leader.C, b.leader.C)
    assert a.ids == b.ids
    for f, g in zip(a.followers, b.followers):
        for k in ("A", "B", "C", "K1", "K3", "x"):
            u, v = getattr(f, k), getattr(g, k)
            assert (u is None) == (v is None), (f.id, k)
            if u is not None:
                assert_array_equal(u, v, err_msg=f"{f.id} {k}")
    assert a.graphs == b.graphs and a.switching == b.switching


@pytest.mark.parametrize("name", ["paper", "paper-copositive", "paper-repaired"])
def test_round_trip_builtins(name):
    sc = load_scenario(name)
    _same(sc, loads_scenario(dumps_scenario(sc), "again.toml"))


def test_round_trip_generated_with_one_way_arcs_and_random_switching():
    sc = generate_scenario(12, seed=5, switching="random", violate="bidirected")
    assert any((j, i) not in set(g.arcs) for g in sc.graphs for i, j in g.arcs)
    back = loads_scenario(dumps_scenario(sc), "gen.toml")
    _same(sc, back)
    assert_array_equal(switching_signal(sc), switching_signal(back))


def test_resolve_random_writes_out_the_draws():
    sc = generate_scenario(6, seed=2, switching="random")
    back = loads_scenario(dumps_scenario(sc, resolve_random=True), "r.toml")
    assert back.switching.kind == "sequence"
    assert_array_equal(switching_signal(sc), switching_signal(back))
    x0, xs = initial_states(sc)
    y0, ys = initial_states(back)
    assert_array_equal(x0, y0)
    assert xs.keys() == ys.keys()
    for i in xs:
        assert_array_equal(xs[i], ys[i])


def test_defaults_of_optional_sections():
    """Without [initial] and [switching]: range [0, 1]; every graph in file order, one step each."""
    text = GOOD.split("[switching]")[0].replace("[initial]\nrange = [0.0, 2.0]\n", "")
    sc = loads_scenario(text, SRC)
    assert sc.initial_range == (0.0, 1.0)
    assert (sc.switching.kind, sc.switching.dwell, sc.switching.order) == ("periodic", 1, ("G1", "G2"))
    sc = loads_scenario(text.replace("mu = 0.2\n", "").replace("steps = 10\n", ""), SRC)
    assert sc.mu == "auto" and sc.steps == 200 and sc.controller == "output"


@pytest.mark.parametrize("old,new,needles", [
    ("id = 2", "id = true", ("follower #2: id", "expected an integer")),
    ("[leader]\nA = [[1]]", "[leader]\nA = [[1, 0]]", ("leader: A", "square")),
    ('kind = "periodic"', 'kind = "sequence"', ("switching", "unknown key 'order'")),
    ('name = "G2"', "name = 3", ("graph #2: name", "non-empty string")),
    ("edges = [[1, 2]]\nleader = [2]", "edges = [[1, 2]]\narcs = [[2, 1]]\nleader = [2]",
     ("graph 'G2': arcs", "already given")),
    ("edges = [[1, 2]]\nleader = [2]", "edges = [[1, 2]]\nleader = [2, 2]", ("graph 'G2': leader", "twice")),
])
def test_more_bad_files(old, new, needles):
    assert old in GOOD, old
    rejected(GOOD.replace(old, new, 1), *needles)


# ---- [[fault]] tables and what-if variants (issues 10, 11) --------------------------------------

FAULTS = """
[[fault]]
kind = "bernoulli"
links = "all"
both = true
p = 0.3
[[fault]]
kind = "drop"
links = [[0, 1], [2, 1]]
from = 2
to = 8
[[fault]]
kind = "gilbert"
links = [[1, 2]]
p_enter = 0.1
p_exit = 0.6
loss = 0.9
[[fault]]
kind = "delay"
links = [[1, 2]]
both = true
d = 4
to = 9
[[fault]]
kind = "crash"
agent = 2
step = 3
restart_after = 4
[[fault]]
kind = "crash"
agent = 1
step = 7
[[fault]]
kind = "freeze"
agent = 1
step = 1
seconds = 0.25
"""


def test_fault_tables_parse_with_the_scenario_and_round_trip():
    from poscon.shared.model.faults import Bernoulli, Crash, Delay, Drop, Freeze, Gilbert

    sc = loads_scenario(GOOD + FAULTS, SRC)
    f = sc.faults.faults
    assert sc.faults.source == SRC and [type(x) for x in f] == [Bernoulli, Drop, Gilbert, Delay, Crash, Crash, Freeze]
    assert f[1] == Drop(number=2, links=((0, 1), (2, 1)), both=False, start=2, stop=8)
    assert f[3].links == ((1, 2), (2, 1)) and f[5].restart_after is None
    _same(sc, loads_scenario(dumps_scenario(sc), "again.toml"))
    for text in (dumps_scenario(sc), dumps_scenario(sc, resolve_random=True)):  # a run directory's copy too
        back = loads_scenario(text, "again.toml")
        assert back.faults.faults == f and back.faults.source == "again.toml"
    assert loads_scenario(GOOD, SRC).faults is None and "[[fault]]" not in dumps_scenario(loads_scenario(GOOD, SRC))


@pytest.mark.parametrize("old,new,needles", [
    ('links = [[0, 1], [2, 1]]', 'links = [[0, 2], [2, 7]]', ("fault #2 (drop): links", "unknown agent 7")),
    ('links = [[0, 1], [2, 1]]', 'links = [[0, 1], [2, 2]]', ("fault #2 (drop): links", "self-loop")),
    ("p = 0.3", "p = 1.3", ("fault #1 (bernoulli): p", "[0, 1]")),
    ("d = 4", "d = 99", ("fault #4 (delay): d", "beyond the maximum")),
    ("agent = 2", "agent = 0", ("fault #5 (crash): agent", "leader")),
    ("from = 2\nto = 8", "from = 8\nto = 2", ("fault #2 (drop): to", "reversed")),
])
def test_bad_fault_tables_in_a_scenario_name_file_fault_and_field(old, new, needles):
    text = GOOD + FAULTS
    assert old in text, old
    with pytest.raises(ScenarioError) as e:
        loads_scenario(text.replace(old, new, 1), SRC)
    assert str(e.value).startswith(SRC) and all(n in str(e.value) for n in needles), str(e.value)


def test_replace_makes_validated_what_if_variants():
    import numpy as np

    from poscon.shared.model.faults import parse_faults
    from poscon.shared.model.scenario import Follower, Graph, Switching

    sc = loads_scenario(GOOD, SRC)
    a = sc.replace(mu=0.1)
    assert a.mu == 0.1 and sc.mu == 0.2 and a.source == SRC
    _same(a, sc.with_changes(mu=0.1))
    b = sc.replace(steps=500, seed=3)
    assert (b.steps, b.seed) == (500, 3)
    # a follower of a known id is replaced, a new one added (and the arrays come back frozen)
    f2 = Follower(id=2, A=np.array([[0.1, 0.0], [0.0, 0.3]]), B=np.array([[1.0], [0.0]]), C=np.array([[1.0, 0.0]]))
    c = sc.replace(follower=f2)
    assert c.ids == (1, 2) and c.follower(2).A[1, 1] == 0.3 and not c.follower(2).A.flags.writeable
    d = sc.replace(follower=Follower(id=9, A=np.eye(1), B=np.eye(1), C=np.eye(1)))
    assert d.ids == (1, 2, 9)
    # a graph of a known name is replaced, a new one added and used once switching names it
    e = sc.replace(graph=Graph(name="G2", arcs=((1, 2),), leader=(1,)))
    assert e.graphs[1].arcs == ((1, 2),) and e.graphs[1].leader == (1,)
    g3 = Graph(name="G3", arcs=((1, 2), (2, 1)), leader=(1, 2))
    f = sc.replace(graph=g3, switching=Switching("periodic", 1, ("G3",)))
    assert [g.name for g in f.graphs] == ["G1", "G2", "G3"] and switching_signal(f, 3).tolist() == [2, 2, 2]
    plan = parse_faults([{"kind": "bernoulli", "links": "all", "p": 0.5}], "plan.toml", sc)
    g = sc.replace(faults=plan)
    assert g.faults.faults == plan.faults and g.faults.source == "plan.toml"
    assert loads_scenario(dumps_scenario(g), "x.toml").faults.faults == plan.faults
    assert g.replace(faults=None).faults is None


@pytest.mark.parametrize("changes,needles", [
    ({"mu": -1}, ("bad.toml: mu", "positive number")),
    ({"steps": 0}, ("bad.toml: steps", ">= 1")),
    ({"steps": "many"}, ("bad.toml: steps", "expected an integer")),
    ({"controller": "pid"}, ("bad.toml: controller",)),
    ({"mux": 0.1}, ("bad.toml: replace", "unknown field 'mux'")),
    ({"follower": "x"}, ("bad.toml: replace", "follower= expects a Follower")),
    ({"faults": 3}, ("bad.toml: replace", "faults= expects a FaultPlan")),
    ({"mu": object()}, ("bad.toml: replace", "cannot write")),
])
def test_a_bad_what_if_raises_what_the_file_would(changes, needles):
    sc = loads_scenario(GOOD, SRC)
    with pytest.raises(ScenarioError) as e:
        sc.replace(**changes)
    assert all(n in str(e.value) for n in needles), str(e.value)


def test_a_what_if_that_breaks_the_rest_is_named_like_the_file():
    import numpy as np

    from poscon.shared.model.faults import parse_faults
    from poscon.shared.model.scenario import Follower, Graph

    sc = loads_scenario(GOOD, SRC)
    bad_B = Follower(id=2, A=np.eye(2), B=np.ones((3, 1)), C=np.ones((1, 2)))
    with pytest.raises(ScenarioError, match="bad.toml: follower 2: B: expected shape"):
        sc.replace(follower=bad_B)
    with pytest.raises(ScenarioError, match="bad.toml: graph 'G1': edges: entry 0 \\[1, 7\\]: unknown agent 7"):
        sc.replace(graph=Graph(name="G1", arcs=((1, 7), (7, 1)), leader=(1,)))
    # a plan made for the original checked against the variant: the plan's file is named
    plan = parse_faults([{"kind": "drop", "links": [[0, 2]]}], "plan.toml", sc)
    with pytest.raises(ScenarioError, match="plan.toml: fault #1 \\(drop\\): links: .*0 -> 2 exists in no graph"):
        sc.replace(graph=Graph(name="G2", arcs=((1, 2), (2, 1)), leader=(1,)), faults=plan)
