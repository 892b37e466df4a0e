"""Graph algebra: adjacency a_ij(k), H_p = L_p + B_p (dense and sparse), neighbour lists and
tables, Assumption 2 (a dense oracle and a sparse check for any N).

Conventions (the paper's): a_ij = 1 when follower i receives from agent j; agent 0 is the leader;
``Graph.arcs`` holds (sender, receiver) pairs among followers; ``Graph.leader`` the followers with
a_i0 = 1. Follower ``ids`` fix the row order of every matrix (ascending id).

Agent processes import this module, and they never load scipy: the sparse functions import it
inside.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from poscon.shared.model.scenario import Graph, Scenario

if TYPE_CHECKING:
    import scipy.sparse as sp


def _arc_rows(g: Graph, ids: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(s, r): the rows (positions in ``ids``) of every arc's sender and receiver, int64 (|arcs|,)."""
    pos = {fid: k for k, fid in enumerate(ids)}
    n = len(g.arcs)
    s = np.fromiter((pos[a] for a, _ in g.arcs), dtype=np.int64, count=n)
    r = np.fromiter((pos[b] for _, b in g.arcs), dtype=np.int64, count=n)
    return s, r


def _leader_rows(g: Graph, ids: tuple[int, ...]) -> np.ndarray:
    """The rows of the followers that hear the leader, int64."""
    pos = {fid: k for k, fid in enumerate(ids)}
    return np.array([pos[i] for i in g.leader], dtype=np.int64)


def _leader_links(g: Graph, ids: tuple[int, ...]) -> np.ndarray:
    """b (N,): b[i] = a_i0, the diagonal of B_p."""
    b = np.zeros(len(ids))
    b[_leader_rows(g, ids)] = 1.0
    return b


def adjacency(g: Graph, ids: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(A, b): A (N, N) with A[i, j] = a_ij among followers, b (N,) with b[i] = a_i0."""
    s, r = _arc_rows(g, ids)
    A = np.zeros((len(ids), len(ids)))
    A[r, s] = 1.0
    return A, _leader_links(g, ids)


def h_matrix(g: Graph, ids: tuple[int, ...]) -> np.ndarray:
    """H_p = L_p + B_p (N, N): the Laplacian of the follower subgraph plus diag(a_i0)."""
    A, b = adjacency(g, ids)
    return np.diag(A.sum(axis=1) + b) - A


def h_sparse(g: Graph, ids: tuple[int, ...]) -> "sp.csr_matrix":
    """H_p as a sparse (N, N) matrix, rows in ``ids`` order, equal to ``h_matrix`` (for large N)."""
    import scipy.sparse as sp

    N = len(ids)
    s, r = _arc_rows(g, ids)
    adj = sp.csr_matrix((np.ones(len(s)), (r, s)), shape=(N, N))
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return (sp.diags(deg + _leader_links(g, ids)) - adj).tocsr()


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


def link_partners(sc: Scenario) -> dict[int, tuple[int, ...]]:
    """agent id (0: the leader) -> the agents it exchanges states with in any graph, either way
    round, sorted: the pairs a mesh must keep linked (``poscon launch`` dials them)."""
    partners: dict[int, set[int]] = {0: set(), **{i: set() for i in sc.ids}}
    for g in sc.graphs:
        for j, i in g.links:
            partners[j].add(i)
            partners[i].add(j)
    return {a: tuple(sorted(ps)) for a, ps in partners.items()}


@dataclass(frozen=True, eq=False)
class NeighbourTable:
    """In-neighbour lists of one graph, laid out for ``laws.consensus_term`` over all followers.

    Followers are visited in ``perm`` order (non-increasing neighbour count); slot s lists, for the
    first len(slots[s]) of them, the row of their s-th neighbour in [x0; w_1; ..; w_N]."""

    perm: np.ndarray
    """(N,) positions on the follower axis, by non-increasing neighbour count."""
    inverse: np.ndarray
    """(N,) perm's inverse."""
    flat: np.ndarray
    """Every slot's rows, slot after slot: one gather per step."""
    bounds: tuple[int, ...]
    """Where each slot ends in ``flat``."""

    def split(self, gathered: np.ndarray) -> list[np.ndarray]:
        """``gathered`` (len(flat), n0) cut into its slots (views), as ``np.split(gathered, bounds)``
        but without its per-call overhead (the simulator does this every step)."""
        edges = (0, *self.bounds, len(gathered))
        return [gathered[a:b] for a, b in zip(edges[:-1], edges[1:])]


def neighbour_table(g: Graph, order: tuple[int, ...]) -> NeighbourTable:
    """The table of ``g`` over followers in ``order`` (ids); row 0 of the gathered array is the
    leader, row r + 1 the follower order[r]. Slot s holds every follower's s-th neighbour in
    ``neighbours`` order, so each consensus sum is formed in the agents' order."""
    pos = {fid: r + 1 for r, fid in enumerate(order)}
    pos[0] = 0
    lists = neighbour_lists(g, order)
    rows = [[pos[j] for j in lists[fid]] for fid in order]
    perm = np.array(sorted(range(len(rows)), key=lambda r: -len(rows[r])), dtype=np.int64)
    D = len(rows[perm[0]]) if len(perm) else 0
    slots = [np.array([rows[r][s] for r in perm if len(rows[r]) > s], dtype=np.int64) for s in range(D)]
    flat = np.concatenate(slots) if slots else np.zeros(0, dtype=np.int64)
    return NeighbourTable(perm=perm, inverse=np.argsort(perm), flat=flat,
                          bounds=tuple(int(b) for b in np.cumsum([len(x) for x in slots])[:-1]))


def one_way_arcs(g: Graph) -> tuple[tuple[int, int], ...]:
    """The follower arcs of ``g`` without their reverse, sorted (empty iff ``g`` is bidirected)."""
    arcs = set(g.arcs)
    return tuple(sorted(a for a in arcs if (a[1], a[0]) not in arcs))


@dataclass(frozen=True)
class Assumption2Structure:
    """The combinatorial part of Assumption 2 for one graph, with the evidence (what
    ``assumption2_sparse`` computes at any N)."""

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


def _reached(adj: dict[int, list[int]], start: int) -> set[int]:
    """The nodes a breadth-first search from ``start`` reaches along ``adj`` (start included)."""
    got, todo = {start}, deque([start])
    while todo:
        for w in adj[todo.popleft()]:
            if w not in got:
                got.add(w)
                todo.append(w)
    return got


def assumption2(g: Graph, ids: tuple[int, ...]) -> Assumption2:
    """Assumption 2 by breadth-first searches and a dense eigenvalue: O(N^3), the oracle the
    sparse check is tested against."""
    arcs = set(g.arcs)
    fwd: dict[int, list[int]] = {i: [] for i in (0, *ids)}
    back: dict[int, list[int]] = {i: [] for i in ids}
    for s, r in arcs:
        fwd[s].append(r)
        back[r].append(s)
    fwd[0].extend(g.leader)
    seen = _reached(fwd, 0)
    unreachable = tuple(i for i in ids if i not in seen)
    one_way = one_way_arcs(g)
    # strong connectivity of the follower subgraph: every node reaches and is reached from ids[0]
    # (no arc enters the leader, node 0, so a search from a follower stays among followers)
    strongly = len(ids) <= 1 or (len(_reached(fwd, ids[0])) == len(ids)
                                 and len(_reached(back, ids[0])) == len(ids))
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


def assumption2_sparse(g: Graph, ids: tuple[int, ...]) -> Assumption2Structure:
    """The structure of Assumption 2 with scipy.sparse.csgraph, in O(N + |arcs|) (any N)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    N = len(ids)
    s, r = _arc_rows(g, ids)
    F = sp.csr_matrix((np.ones(len(s)), (s, r)), shape=(N, N))  # F[s, r]: s -> r
    one_way = one_way_arcs(g)
    ncomp, _ = connected_components(F, directed=True, connection="strong")
    ucomp, _ = connected_components(F, directed=False)
    # the leader is node N, with arcs to its followers
    lead = _leader_rows(g, ids)
    G = sp.csr_matrix((np.ones(len(s) + len(lead)), (np.concatenate([s, np.full(len(lead), N)]),
                                                     np.concatenate([r, lead]))), shape=(N + 1, N + 1))
    reached = breadth_first_order(G, N, directed=True, return_predecessors=False)
    seen = np.zeros(N + 1, bool)
    seen[reached] = True
    unreachable = tuple(ids[k] for k in range(N) if not seen[k])
    return Assumption2Structure(rooted_spanning_tree=not unreachable, unreachable=unreachable,
                                bidirected=not one_way, one_way=one_way,
                                strongly_connected=ncomp == 1 or N <= 1, components=int(ucomp))
