"""coordinator/viz/columns.py, encoding.py and report.py: the columns sent to Rerun, and the run/info page.

The encoder builds its Scalars, GraphEdges and GraphNodes columns from Rerun's public parts
(``ComponentColumn``, the archetypes' descriptors, the component batches, Arrow arrays) instead of
calling the archetypes' ``columns()`` for every entity of every block. These tests fail if that ever stops being the
column ``columns()`` would build: the descriptor and the Arrow data must be equal.
"""

from __future__ import annotations

import numpy as np
import pytest

from poscon.coordinator.viz.columns import edge_column, node_columns, scalar_column
from poscon.coordinator.viz.encoding import MAX_NEGATIVE_SHOWN, negative_text
from poscon.coordinator.viz.report import checks_markdown, info_markdown

from .conftest import hand_design


def assert_same_column(got, want) -> None:
    assert got.component_descriptor() == want.component_descriptor()
    a, b = got.as_arrow_array(), want.as_arrow_array()
    assert a.type == b.type
    assert a.equals(b), f"{a}\n!=\n{b}"


@pytest.mark.parametrize("shape", [(1, 1), (5, 1), (7, 3), (2048, 4)])
def test_scalar_column_is_the_public_scalars_column(shape):
    import rerun as rr

    values = np.random.default_rng(1).normal(size=shape)
    [want] = list(rr.Scalars.columns(scalars=values))
    assert_same_column(scalar_column(values), want)
    assert_same_column(scalar_column(values[::2]), list(rr.Scalars.columns(scalars=values[::2]))[0])  # a view


def flat_edges(rows):
    return [a for r in rows for a, _ in r], [b for r in rows for _, b in r], [len(r) for r in rows]


def test_edge_column_is_the_public_graph_edges_column():
    import rerun as rr

    g1 = (("0", "1"), ("1", "2"), ("2", "3"))
    g2 = (("0", "2"), ("3", "1"))
    many = [tuple((str(i), str(j)) for j in range(i % 3 + 1)) + (("x", str(i)),) for i in range(70)]
    for rows in ([g1], [g1, g2, g1], [g2, (), g2], [()], many):
        [want] = list(rr.GraphEdges.columns(edges=[e for r in rows for e in r]).partition([len(r) for r in rows]))
        assert_same_column(edge_column(*flat_edges(rows)), want)
    firsts, seconds, lengths = flat_edges([g1, g2])  # numpy object arrays, as the encoder passes them
    [want] = list(rr.GraphEdges.columns(edges=list(g1 + g2)).partition([3, 2]))
    assert_same_column(edge_column(np.array(firsts, dtype=object), np.array(seconds, dtype=object),
                                   np.array(lengths)), want)


def test_node_columns_are_the_public_graph_nodes_columns():
    import rerun as rr

    rows = [[("1", "1", (1.0, 2.5), (214, 39, 40), 5.0), ("2", "2 absent", (-3.0, 4.0), (90, 90, 90), 5.0)], [],
            [("0", "leader", (0.0, -120.0), (1, 2, 3), 4.0)]]
    flat = [nd for r in rows for nd in r]
    lengths = [len(r) for r in rows]
    want = list(rr.GraphNodes.columns(node_ids=[nd[0] for nd in flat], labels=[nd[1] for nd in flat],
                                      positions=[nd[2] for nd in flat], colors=[nd[3] for nd in flat],
                                      radii=[nd[4] for nd in flat]).partition(lengths))
    got = node_columns(np.array([nd[0] for nd in flat], dtype=object), np.array([nd[1] for nd in flat], dtype=object),
                       np.array([nd[2] for nd in flat]), np.array([nd[3] for nd in flat]),
                       np.array([nd[4] for nd in flat]), np.array(lengths))
    assert len(got) == len(want) == 5
    for g, w in zip(got, want):
        assert_same_column(g, w)


def test_negative_text_names_the_first_entries_and_counts_the_rest():
    x = np.array([[-1.0, -2.0, 3.0]])
    w = np.array([[-3.0, -4.0, -5.0]])
    text = negative_text(12, 4, [("x", x), ("w", w)], 0)
    assert text.startswith("step 12: follower 4: negative entries x4[1] = -1.000e+00, x4[2] = -2.000e+00, w4[1]")
    assert text.count(" = ") == MAX_NEGATIVE_SHOWN and text.endswith("(+1 more)")


def test_info_markdown(paper):
    design = hand_design(paper, 0.3)
    text = info_markdown(paper, design, {"steps": 50, "run_id": "r-2", "transport": {"kind": "unix"}})
    assert text.startswith("# paper\n")
    assert "- followers: N = 5 (ids 1, 2, 3, 4, 5), leader n0 = 3, q = 1" in text
    assert "- mu = 0.3" in text and "- steps: 50" in text and "- run_id: r-2" in text
    assert "- gains: given (method" in text
    assert '- transport:\n\n```json\n{\n  "kind": "unix"\n}\n```' in text
    assert "- steps: 200" in info_markdown(paper, None, {})


def test_checks_markdown():
    ok = {"checks": [{"id": "a", "passed": True}, {"id": "b", "passed": True}]}
    assert checks_markdown(ok) == ["- checks: OK, 2 of 2 passed"]
    bad = {"ok": False, "checks": [
        {"id": "lead", "agent": 0, "graph": None, "passed": False, "value": None, "detail": "d0"},
        {"id": "g", "agent": None, "graph": "G2", "passed": False, "value": 1.5, "detail": "d1"}]}
    assert checks_markdown(bad) == ["- checks: FAILED, 0 of 2 passed; not passed (informational ones say so):",
                                    "    - lead leader: d0", "    - g graph G2 (value 1.5): d1"]
