"""model.graphs: H_p dense and sparse, neighbour lists and tables, Assumption 2 (oracle and sparse)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from poscon.shared.model.graphs import (adjacency, assumption2, assumption2_sparse, h_matrix, h_sparse,
                                        neighbour_lists, neighbour_table, neighbours, one_way_arcs,
                                        link_partners, out_neighbours, possible_neighbours)
from poscon.shared.model.load import load_scenario
from poscon.shared.theory.generate import generate_scenario


def test_h_matrix_is_laplacian_plus_leader_links(paper):
    for g in paper.graphs:
        A, b = adjacency(g, paper.ids)
        H = h_matrix(g, paper.ids)
        assert_array_equal(H @ np.ones(paper.N), b)  # rows of the Laplacian sum to 0
        assert_array_equal(np.diag(H), A.sum(axis=1) + b)
        assert_array_equal(H - np.diag(np.diag(H)), -A)


def test_h_sparse_equals_graphs_h_matrix():
    sc = generate_scenario(15, seed=4, violate="bidirected")
    for g in sc.graphs:
        assert_array_equal(h_sparse(g, sc.ids).toarray(), h_matrix(g, sc.ids))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sparse_assumption2_agrees_with_graphs(seed):
    for v in (None, "graph", "bidirected"):
        sc = generate_scenario(9, seed=seed, violate=v, n_leader=1, extra_edges=1)
        for g in sc.graphs:
            a, b = assumption2(g, sc.ids), assumption2_sparse(g, sc.ids)
            assert (a.holds, a.unreachable, a.one_way, a.strongly_connected, a.components) == \
                   (b.holds, b.unreachable, b.one_way, b.strongly_connected, b.components)


def test_assumption2_evidence():
    sc = generate_scenario(9, seed=1, violate="bidirected")
    g = sc.graphs[0]
    a = assumption2_sparse(g, sc.ids)
    assert not a.holds and not a.bidirected and a.one_way == one_way_arcs(g) != ()
    assert all((j, i) not in set(g.arcs) for i, j in a.one_way)
    cut = generate_scenario(9, seed=1, violate="graph")
    assert assumption2_sparse(cut.graphs[0], cut.ids).unreachable == cut.ids  # no leader link at all
    ok = assumption2(sc.graphs[1], sc.ids)
    assert ok.holds and ok.lambda_min > 0


def test_neighbour_lists_and_out_neighbours(paper):
    for g in paper.graphs:
        lists = neighbour_lists(g, paper.ids)
        for i in paper.ids:
            assert lists[i] == neighbours(g, i)
            assert (lists[i][0] == 0) == (i in g.leader) if lists[i] else i not in g.leader
            assert out_neighbours(g, i) == frozenset(r for r in paper.ids if i in neighbours(g, r))
    for i in paper.ids:
        assert set(possible_neighbours(paper, i)) == {j for g in paper.graphs for j in neighbours(g, i)}


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_link_partners_are_whom_an_agent_hears_or_is_heard_by_in_some_graph(seed):
    """Against the neighbour lists: i's partners are its possible neighbours and the followers
    that hear i in some graph (the leader's: the followers that ever hear it), and nobody else."""
    sc = generate_scenario(12, seed, n_graphs=3, switching="random")
    partners = link_partners(sc)
    assert set(partners) == {0, *sc.ids}
    hears = {i: set(possible_neighbours(sc, i)) for i in sc.ids}
    for a, ps in partners.items():
        assert list(ps) == sorted(set(ps)) and a not in ps
        heard_by = {i for i in sc.ids if a in hears[i]}
        assert set(ps) == hears.get(a, set()) | heard_by, a


@pytest.mark.parametrize("name", ["paper", "paper-repaired"])
def test_neighbour_table_lists_every_neighbour_in_order(name):
    """Slot s of follower r holds its s-th neighbour in ``neighbours`` order, for any follower order."""
    sc = load_scenario(name)
    order = tuple(reversed(sc.ids))
    rows = {0: 0} | {fid: r + 1 for r, fid in enumerate(order)}
    for g in sc.graphs:
        t = neighbour_table(g, order)
        assert_array_equal(t.perm[t.inverse], np.arange(len(order)))
        slots = np.split(t.flat, t.bounds)
        deg = [len(neighbours(g, order[r])) for r in t.perm]
        assert deg == sorted(deg, reverse=True)
        for k, r in enumerate(t.perm):
            got = [int(s[k]) for s in slots if len(s) > k]
            assert got == [rows[j] for j in neighbours(g, order[r])]
