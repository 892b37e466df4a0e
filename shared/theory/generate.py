"""Random scenarios that satisfy every hypothesis (so the theorems apply), or violate a chosen one.

Followers come from a pool of at most ``pool_size`` admissible models (design caches by model, so
N followers cost at most ``pool_size`` designs), built so that Assumption 3 holds by construction. With
the leader (A0, C0) and alpha <= alpha_max = min_{j: C0_j > 0} (C0 A0)_j / C0_j:

    v >> 0 and C >= 0 with C v = 1;  A = diag(v) A_hat diag(v)^-1, A_hat >= 0 with row sums alpha
    (so A >= 0 and A v = alpha v);  B = [beta v, B_extra];  X = v C0;  U = [(C0 A0 - alpha C0) / beta; 0]

gives A X + B U = alpha v C0 + v (C0 A0 - alpha C0) = X A0, C X = C0, X >= 0, U >= 0. A is
nonnegative with Perron root alpha < 1, so (A, B) is positively stabilizable and (A, C) positively
detectable (K = 0 already works; the design finds faster gains). Graphs: per graph, a random
spanning tree on the followers plus ``extra_edges`` random edges (bidirected, connected) and a
few followers linked to the leader, so Assumption 2 holds. mu below the paper's 1/(N+1) by default.

``violate`` breaks exactly one hypothesis, for tests: "nonnegative" (a negative entry in follower
1's A), "stabilizable" (follower 1 := the paper's follower 3, best rho = 1), "regulator"
(follower 1 := A = 0.9, B = C = 1, whose unique U has a negative entry), "graph" (the first graph
loses its leader links), "bidirected" (a one-way arc added to the first graph), "mu" (mu above
the nonnegativity bound).
"""

from __future__ import annotations

import numpy as np

from poscon.shared.model.fields import frozen
from poscon.shared.model.scenario import Follower, Graph, Leader, Scenario, Switching

PAPER_A0 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
PAPER_C0 = np.array([[1.0, 1.0, 0.5]])
VIOLATIONS = ("nonnegative", "stabilizable", "regulator", "graph", "bidirected", "mu")


def _model(rng: np.random.Generator, n: int, m: int, A0: np.ndarray, C0: np.ndarray):
    c0a0 = (C0 @ A0)[0]
    pos = C0[0] > 0
    alpha_max = float(np.min(c0a0[pos] / C0[0][pos]))
    alpha = float(rng.uniform(0.05, 0.9)) * min(alpha_max, 0.95)
    C = rng.uniform(0.0, 1.0, (1, n))
    C[0, rng.integers(n)] += 0.5  # never all zero
    v = rng.uniform(0.5, 2.0, n)
    v = v / float((C @ v)[0])
    Ahat = rng.uniform(0.0, 1.0, (n, n)) * (rng.uniform(size=(n, n)) < 0.7)
    Ahat[np.arange(n), rng.integers(0, n, n)] += 0.1  # every row nonzero
    Ahat = alpha * Ahat / Ahat.sum(axis=1, keepdims=True)
    A = (v[:, None] * Ahat) / v[None, :]
    beta = float(rng.uniform(0.5, 2.0))
    B = np.column_stack([beta * v] + [rng.uniform(0.0, 1.0, n) for _ in range(m - 1)])
    return A, B, C


def _graph(rng: np.random.Generator, name: str, ids: np.ndarray, extra_edges: int, n_leader: int) -> Graph:
    N = len(ids)
    perm = rng.permutation(ids)
    edges: set[tuple[int, int]] = set()
    if N > 1:
        parents = perm[(rng.random(N - 1) * np.arange(1, N)).astype(np.int64)]
        for child, par in zip(perm[1:], parents):
            edges.add((min(child, par), max(child, par)))
    if N > 2:
        tries = 0
        target = len(edges) + extra_edges
        while len(edges) < target and tries < 4 * extra_edges + 10:
            i, j = rng.choice(ids, 2, replace=False)
            edges.add((int(min(i, j)), int(max(i, j))))
            tries += 1
    arcs = tuple(sorted({(int(i), int(j)) for i, j in edges} | {(int(j), int(i)) for i, j in edges}))
    leader = tuple(sorted(int(x) for x in rng.choice(ids, min(n_leader, N), replace=False)))
    return Graph(name=name, arcs=arcs, leader=leader)


def generate_scenario(n_followers: int, seed: int, sizes: tuple[int, ...] = (1, 2, 3, 4), n_graphs: int = 2,
                      steps: int = 200, dwell: int = 10, controller: str = "output",
                      extra_edges: int | None = None, switching: str = "periodic", pool_size: int = 32,
                      inputs: tuple[int, ...] = (1,), n_leader: int | None = None,
                      violate: str | None = None, name: str | None = None,
                      mu: float | str = "paper") -> Scenario:
    """A seeded random scenario; see the module docstring. Fast for n_followers = 10,000.

    extra_edges: edges added to each graph's spanning tree (default N // 2); n_leader: followers
    linked to the leader per graph (default max(1, N // 50)); switching: "periodic" | "random".
    mu: "paper" (default) = min(auto, 0.9 / (N + 1)), so that even the paper's Lemma bound holds
    (slow for large N: the contraction is ~1 - mu lambda_min); "auto"; or a number.
    """
    if n_followers < 1:
        raise ValueError("n_followers must be >= 1")
    if violate is not None and violate not in VIOLATIONS:
        raise ValueError(f"violate must be one of {VIOLATIONS}")
    rng = np.random.default_rng([seed, 7])
    A0, C0 = PAPER_A0, PAPER_C0
    pool: dict[int, list[tuple[np.ndarray, ...]]] = {n: [] for n in sizes}
    per_size = max(1, pool_size // len(sizes))
    for n in sizes:
        for _ in range(per_size):
            pool[n].append(_model(rng, n, int(rng.choice(inputs)), A0, C0))
    ids = np.arange(1, n_followers + 1)
    followers = []
    for fid in ids:
        n = int(rng.choice(sizes))
        A, B, C = pool[n][int(rng.integers(len(pool[n])))]
        followers.append([int(fid), A, B, C])
    if violate == "nonnegative":
        A = followers[0][1].copy()
        A[0, 0] = -0.1
        followers[0][1] = A
    elif violate == "stabilizable":
        followers[0][1:] = [np.array([[0.0, 1.0], [1.0, 0.0]]), np.array([[1.0], [2.0]]), np.array([[1.0, 0.0]])]
    elif violate == "regulator":
        followers[0][1:] = [np.array([[0.9]]), np.array([[1.0]]), np.array([[1.0]])]
    fl = tuple(Follower(id=fid, A=frozen(A), B=frozen(B), C=frozen(C)) for fid, A, B, C in followers)
    ee = n_followers // 2 if extra_edges is None else extra_edges
    nl = max(1, n_followers // 50) if n_leader is None else n_leader
    graphs = [_graph(rng, f"G{p + 1}", ids, ee, nl) for p in range(n_graphs)]
    if violate == "graph":
        graphs[0] = Graph(name=graphs[0].name, arcs=graphs[0].arcs, leader=())
    elif violate == "bidirected" and n_followers >= 2:
        arcs = set(graphs[0].arcs)
        extra = next(((i, j) for i in ids for j in ids if i != j and (int(i), int(j)) not in arcs), None)
        if extra is not None:
            i, j = int(extra[0]), int(extra[1])
            graphs[0] = Graph(name=graphs[0].name, arcs=tuple(sorted(arcs | {(i, j)})), leader=graphs[0].leader)
    sw = Switching(kind="random" if switching == "random" else "periodic", dwell=dwell,
                   order=tuple(g.name for g in graphs))
    sc = Scenario(
        name=name or f"generated-{n_followers}-{seed}" + (f"-{violate}" if violate else ""),
        steps=steps, controller=controller, mu=mu, seed=seed, initial_range=(0.0, 10.0),
        leader=Leader(A=frozen(A0), C=frozen(C0)), followers=fl, graphs=tuple(graphs), switching=sw,
        description=f"generated by poscon.shared.theory.generate (seed {seed})", source=f"<generated seed {seed}>",
    )
    if violate == "mu":
        return sc.with_changes(mu=1.5)
    if mu == "paper":
        from poscon.shared.theory.stepsize import auto_mu

        return sc.with_changes(mu=float(min(auto_mu(sc), 0.9 / (n_followers + 1))))
    return sc.with_changes(mu=mu)
