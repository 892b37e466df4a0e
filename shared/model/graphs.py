"""Graph algebra: adjacency a_ij(k), H_p = L_p + B_p, neighbour lists, Assumption 2.

Conventions (the paper's): a_ij = 1 when follower i receives from agent j; agent 0 is the leader;
``Graph.arcs`` holds (sender, receiver) pairs among followers; ``Graph.leader`` the followers with
a_i0 = 1. Follower ``ids`` fix the row order of every matrix (ascending id).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from poscon.shared.model.scenario import Graph, Scenario


def adjacency(g: Graph, ids: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(A, b): A (N, N) with A[i, j] = a_ij among followers, b (N,) with b[i] = a_i0."""
    pos = {fid: r for r, fid in enumerate(ids)}
    A = np.zeros((len(ids), len(ids)))
    for s, r in g.arcs:
        A[pos[r], pos[s]] = 1.0
    b = np.zeros(len(ids))
    for fid in g.leader:
        b[pos[fid]] = 1.0
    return A, b


def h_matrix(g: Graph, ids: tuple[int, ...]) -> np.ndarray:
    """H_p = L_p + B_p (N, N): the Laplacian of the follower subgraph plus diag(a_i0)."""
    A, b = adjacency(g, ids)
    return np.diag(A.sum(axis=1) + b) - A


def neighbours(g: Graph, fid: int) -> tuple[int, ...]:
    """The agents follower ``fid`` receives from in ``g``, ascending, the leader (0) first if linked.

    This order is the summation order of the consensus term in every implementation.
    """
    nb = sorted(s for s, r in g.arcs if r == fid)
    return ((0,) if fid in g.leader else ()) + tuple(nb)


def neighbour_lists(g: Graph, ids: tuple[int, ...]) -> dict[int, tuple[int, ...]]:
    """``neighbours(g, i)`` for every follower at once, in O(|arcs|) (for large N)."""
    lead = set(g.leader)
    heard: dict[int, list[int]] = {i: [] for i in ids}
    for s, r in g.arcs:
        heard[r].append(s)
    return {i: ((0,) if i in lead else ()) + tuple(sorted(heard[i])) for i in ids}


def out_neighbours(g: Graph, fid: int) -> frozenset[int]:
    """The followers that receive from follower ``fid`` in ``g`` (who listens to its w)."""
    return frozenset(r for s, r in g.arcs if s == fid)


def possible_neighbours(sc: Scenario, fid: int) -> tuple[int, ...]:
    """Every agent ``fid`` may receive from in any graph (what a follower subscribes to)."""
    return tuple(sorted({j for g in sc.graphs for j in neighbours(g, fid)}))


@dataclass(frozen=True)
class Assumption2Structure:
    """The combinatorial part of Assumption 2 for one graph, with the evidence (what the sparse
    check in ``checks`` computes at any N)."""

    rooted_spanning_tree: bool
    unreachable: tuple[int, ...]
    """Followers with no directed path from the leader."""
    bidirected: bool
    one_way: tuple[tuple[int, int], ...]
    """Follower arcs without their reverse."""
    strongly_connected: bool
    components: int
    """Number of connected components of the follower subgraph (as an undirected graph)."""

    @property
    def holds(self) -> bool:
        return self.rooted_spanning_tree and self.bidirected and self.strongly_connected


@dataclass(frozen=True)
class Assumption2(Assumption2Structure):
    """Assumption 2 for one graph, with the evidence and the spectrum (dense in N: the oracle)."""

    lambda_min: float
    """lambda_min of (H + H^T)/2 (equal to H's when bidirected); > 0 iff H is positive definite."""


def assumption2(g: Graph, ids: tuple[int, ...]) -> Assumption2:
    arcs = set(g.arcs)
    out: dict[int, list[int]] = {i: [] for i in (0, *ids)}
    for s, r in arcs:
        out[s].append(r)
    for r in g.leader:
        out[0].append(r)
    seen = {0}
    todo = deque([0])
    while todo:
        v = todo.popleft()
        for w in out[v]:
            if w not in seen:
                seen.add(w)
                todo.append(w)
    unreachable = tuple(i for i in ids if i not in seen)
    one_way = tuple(sorted(a for a in arcs if (a[1], a[0]) not in arcs))
    # strong connectivity of the follower subgraph: every node reaches and is reached from ids[0]
    def reach(start: int, reverse: bool) -> set[int]:
        adj: dict[int, list[int]] = {i: [] for i in ids}
        for s, r in arcs:
            (adj[r] if reverse else adj[s]).append(s if reverse else r)
        got, dq = {start}, deque([start])
        while dq:
            v = dq.popleft()
            for w in adj[v]:
                if w not in got:
                    got.add(w)
                    dq.append(w)
        return got
    strongly = len(ids) <= 1 or (len(reach(ids[0], False)) == len(ids) and len(reach(ids[0], True)) == len(ids))
    # undirected components, for the message
    parent = {i: i for i in ids}
    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    for s, r in arcs:
        parent[find(s)] = find(r)
    components = len({find(i) for i in ids})
    H = h_matrix(g, ids)
    lam = float(np.linalg.eigvalsh((H + H.T) / 2).min())
    return Assumption2(
        rooted_spanning_tree=not unreachable, unreachable=unreachable, bidirected=not one_way,
        one_way=one_way, strongly_connected=strongly, components=components, lambda_min=lam,
    )
