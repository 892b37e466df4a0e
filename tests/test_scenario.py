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
