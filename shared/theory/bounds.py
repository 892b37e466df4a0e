"""What poscon certifies about a faulty run (../FAULTS-THEORY.md): positivity under every drop
pattern, and a bound on the observer error computed from the run's effective graphs.

Positivity (``drop_positivity``): w_i(k+1) = A0 [(1 - mu (sum_j a_ij(k) + b_i(k))) w_i(k) + mu sum_j
a_ij(k) w_j(k) + mu b_i(k) x0(k)]. Drops only lower the degree, so mu <= 1 / max_p max_i (H_p)_ii
over the ORIGINAL graphs (``stepsize.MuBounds.nonnegativity_bound``) keeps every coefficient >= 0
whatever drops; delays (w_j(k - d) >= 0 with the same weight) and absences (a held w_i >= 0) too.

Error bound (``certify``), drops only: with H(k) = L + B of the links used at step k,

    w~(k+1) = ((I - mu H(k)) (x) A0) w~(k),   so   w~(T) = (Phi(T) (x) A0^T) w~(0),
    Phi(T) = M_{T-1} ... M_1 M_0,  M_k = I - mu H(k),  A0^T the T-th power of A0,

and in the norm ||v||_P0 = ||(I (x) S) v||, S = P0^{1/2}:

    ||w~(T)||_P0 <= ||Phi(T)||_2 ||S A0^T S^-1||_2 ||w~(0)||_P0 <= ||Phi(T)||_2 ||w~(0)||_P0,

the last step under Assumption 1 (||S A0 S^-1||_2 <= 1), with w~(0) = 1 (x) x0(0) (w(0) = 0). The
first bound is the sharpest valid for every x0(0), and holds for any diagonal P0 > 0.
||Phi(T)||_2 is computed from the product itself: dense for N <= DENSE_MAX_N (for N <= BATCH_MAX_N
whole blocks of factors at once), else by Lanczos (a Krylov-accelerated power iteration, scipy
eigsh) on Phi^T Phi, applying the T sparse factors and their transposes per iteration. Factors are rescaled along the way and norms kept as logarithms,
so long runs neither underflow nor overflow. The product of the per-step norms is reported beside
it, to show how much it overstates.

Not certified (a ``NotCertified`` result, never a number): delays (w~(k+1) then depends on
w~(k - d); a bound needs the augmented state (w~(k), ..., w~(k - MAX_DELAY))), and absent
followers unless A0 = I (a held w_i(k+1) = w_i(k) is not A0 (...), so the error recursion is not
of the form above; with A0 = I it is, absence being the drop of all the follower's links).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp

from poscon.shared.errors import SolverError
from poscon.shared.model.fault_realization import FaultRealization
from poscon.shared.model.scenario import Scenario
from poscon.shared.theory.stepsize import MuBounds

DENSE_MAX_N = 200
"""Up to this many followers Phi(T) is formed densely (cost T nnz(H) N); beyond, Lanczos (cost
iterations x 2 T nnz(H)) is cheaper, since it needs far fewer than N / 2 iterations."""

LANCZOS_TOL = 1e-12
"""Relative accuracy asked of eigsh for lambda_max(Phi^T Phi) (||Phi||_2 to ~half of it)."""

RESCALE_AT = 1e150
"""The dense product is rescaled when its largest entry leaves [1 / RESCALE_AT, RESCALE_AT]."""

BOUND_RTOL = 1e-9
"""A measured error counts as within the bound up to this relative slack: ||Phi||_2 comes from an
SVD or eigsh accurate to ~1e-12, and the T factors are applied with rounding ~T eps."""

ROUNDING_ULPS = 8.0
"""A simulated w~ = x0 - w carries rounding of a few ulps of ||x0|| per step; a measured error
within ROUNDING_ULPS * eps * (T + 1) * ||w~(0)||_P0 above the bound is rounding, not a violation."""

BATCH_MAX_N = 16
"""Up to this many followers the dense product is formed in batches: every factor of a block of
steps built at once from the kept masks, multiplied pairwise (a balanced tree of batched products,
rescaled per level), with no Python work per step; beyond, one sparse step at a time is cheaper."""

BATCH_FLOATS = 4_000_000
"""Entries of the factors of one block (~32 MB): a block holds BATCH_FLOATS / N^2 steps."""

FACTOR_CACHE_ENTRIES = 5_000_000
"""The factors are kept between sweeps when T x max_p |links of G_p| is at most this (~60 MB);
beyond, each sweep rebuilds them from the realization (slower, flat memory)."""

Method = Literal["auto", "dense", "lanczos"]


@dataclass(frozen=True)
class DropPositivity:
    """Whether mu keeps I - mu H(k) >= 0 for every drop pattern of the scenario's graphs."""

    holds: bool
    """mu <= bound: w_i(k) >= 0 under every drop pattern, delay and absence (with w(0) = 0)."""
    mu: float
    """The observer step size checked."""
    bound: float
    """1 / max_p max_i (H_p)_ii over the original graphs (exact, non-strict)."""
    graph: str
    """The graph with the largest diagonal entry of H_p."""
    follower: int
    """The follower with that entry: the first coefficient to turn negative above the bound."""
    detail: str
    """One sentence for ``poscon check``."""


def _largest_degree(sc: Scenario) -> tuple[str, int, int]:
    """(graph, follower, (H_p)_ii) of the largest diagonal entry over every graph."""
    best = ("", 0, -1)
    for g in sc.graphs:
        deg = {i: 0 for i in sc.ids}
        for _, i in g.arcs:
            deg[i] += 1
        for i in g.leader:
            deg[i] += 1
        i = max(deg, key=lambda f: (deg[f], -f))
        if deg[i] > best[2]:
            best = (g.name, i, deg[i])
    return best


def drop_positivity(sc: Scenario, mu: float, bounds: MuBounds | None = None) -> DropPositivity:
    """Positivity under any drop pattern (module docstring): holds iff mu <= the exact
    nonnegativity bound of the original graphs."""
    name, i, d = _largest_degree(sc)
    # the bound is 1 / the largest degree: no spectrum needed (``bounds``, when given, is the same)
    nb = float(bounds.nonnegativity_bound) if bounds is not None else (1.0 / d if d > 0 else math.inf)
    if mu <= nb:
        detail = (f"mu = {mu:.6g} <= 1 / max_p max_i (H_p)_ii = {nb:.6g}: dropping links only lowers the degrees, "
                  "so I - mu H(k) >= 0 and w >= 0 under every drop pattern (and delays, and absences)")
    else:
        detail = (f"mu = {mu:.6g} > 1 / max_p max_i (H_p)_ii = {nb:.6g}: follower {i} in graph {name!r} has "
                  f"(H_p)_ii = {d}, so 1 - mu (H_p)_ii = {1 - mu * d:.3g} < 0 while its links are intact: "
                  "positivity is not certified")
    return DropPositivity(holds=mu <= nb, mu=float(mu), bound=nb, graph=name, follower=i, detail=detail)


@dataclass(frozen=True)
class ErrorBound:
    """The certified bound on ||w~(T)||_P0 of one faulty run (module docstring)."""

    steps: int
    """T."""
    method: Literal["dense", "lanczos"]
    """How ||Phi(T)||_2 was computed."""
    log10_phi_norm: float
    """log10 ||Phi(T)||_2 (-inf when Phi(T) = 0)."""
    phi_norm: float
    """||Phi(T)||_2, the worst-case contraction (0.0 below the float range: see the log)."""
    leader_factor: float
    """||S A0^T S^-1||_2; <= 1 under Assumption 1."""
    initial_error: float
    """||w~(0)||_P0 = sqrt(N) ||S x0(0)||."""
    bound: float
    """phi_norm * leader_factor * initial_error: the sharpest bound valid for every x0(0)."""
    contraction_bound: float
    """phi_norm * initial_error: >= bound when leader_factor <= 1 (Assumption 1)."""
    log10_per_step: float | None
    """sum_k log10 ||I - mu H(k)||_2, the per-step norms' product; None when not computed."""
    per_step_bound: float | None
    """prod_k ||I - mu H(k)||_2 * initial_error (inf beyond the float range); None when not computed."""
    overstatement: float | None
    """prod_k ||I - mu H(k)||_2 / ||Phi(T)||_2 (>= 1): how much the per-step product overstates."""


@dataclass(frozen=True)
class NotCertified:
    """No error bound for this run, and why (what is still certified is in ``detail``)."""

    reasons: tuple[str, ...]
    """"delays", "absent followers"."""
    detail: str
    """What is and is not certified, for the terminal and summary.json."""


class _Factors:
    """The factors M_k = I - mu H(k) of one realization, applied to vectors or blocks (N, c)."""

    def __init__(self, real: FaultRealization, sc: Scenario, mu: float) -> None:
        self.real, self.mu, self.N = real, float(mu), sc.N
        pos = np.full(max(sc.ids, default=0) + 1, -1, dtype=np.int64)
        pos[list(sc.ids)] = np.arange(sc.N)
        # per graph: the rows hearing the leader, and the follower links as A (A[i, j] = a_ij) in
        # CSC order: links are sorted by (sender, receiver) id and ids are ascending, so column j
        # (sender j) holds its receivers in order, and a step's kept mask is A's data as it stands
        self.nlead, self.lead_rows, self.recv, self.indptr = [], [], [], []
        for L in real.links:
            nl = int(np.count_nonzero(L[:, 0] == 0))
            self.nlead.append(nl)
            self.lead_rows.append(pos[L[:nl, 1]])
            self.recv.append(pos[L[nl:, 1]])
            self.indptr.append(np.concatenate([[0], np.cumsum(np.bincount(pos[L[nl:, 0]], minlength=sc.N))]))
        self.pos = pos
        self._incidence: dict[int, np.ndarray] = {}
        widest = max((len(L) for L in real.links), default=0)
        self._cache: dict[int, tuple[sp.csc_matrix, np.ndarray]] | None = (
            {} if real.T * widest <= FACTOR_CACHE_ENTRIES else None)

    def _parts(self, k: int) -> tuple[sp.csc_matrix, np.ndarray]:
        """(A(k), deg(k)): the used follower links and the diagonal of H(k)."""
        if self._cache is not None and k in self._cache:
            return self._cache[k]
        p = int(self.real.sigma[k])
        kept = self.real.kept(k).astype(float)
        nl = self.nlead[p]
        A = sp.csc_matrix((kept[nl:], self.recv[p], self.indptr[p]), shape=(self.N, self.N))
        deg = np.bincount(self.recv[p], weights=kept[nl:], minlength=self.N).astype(float)  # int if no arcs
        deg[self.lead_rows[p]] += kept[:nl]
        if self._cache is not None:
            self._cache[k] = (A, deg)
        return A, deg

    def incidence(self, p: int) -> np.ndarray:
        """(L_p, N * N): row l is H of link l of graph p alone, flattened (dense, for small N)."""
        if p not in self._incidence:
            L, N = self.real.links[p], self.N
            E = np.zeros((len(L), N * N))
            i, j = self.pos[L[:, 1]], L[:, 0]
            E[np.arange(len(L)), i * N + i] = 1.0
            arc = np.flatnonzero(j != 0)
            E[arc, i[arc] * N + self.pos[j[arc]]] = -1.0
            self._incidence[p] = E
        return self._incidence[p]

    def apply(self, k: int, X: np.ndarray, transpose: bool = False) -> np.ndarray:
        """M_k X (or M_k^T X): X - mu (diag(deg) X - A X)."""
        A, deg = self._parts(k)
        AX = (A.T if transpose else A) @ X
        d = deg if X.ndim == 1 else deg[:, None]
        return X - self.mu * (d * X - AX)


def phi_dense(real: FaultRealization, sc: Scenario, mu: float) -> np.ndarray:
    """Phi(T) = M_{T-1} ... M_0 (N, N), unscaled (it underflows on very long contracting runs)."""
    f = _Factors(real, sc, mu)
    Phi = np.eye(sc.N)
    for k in range(real.T):
        Phi = f.apply(k, Phi)
    return Phi


def _log_norm_dense(f: _Factors, steps: range) -> float:
    """ln ||prod_{k in steps} M_k||_2, rescaling the running product."""
    P, log = np.eye(f.N), 0.0
    for k in steps:
        P = f.apply(k, P)
        m = float(np.abs(P).max())
        if m == 0.0:
            return -math.inf
        if not 1.0 / RESCALE_AT <= m <= RESCALE_AT:
            P, log = P / m, log + math.log(m)
    return math.log(float(np.linalg.norm(P, 2))) + log


def _log_norm_lanczos(f: _Factors, steps: range) -> float:
    """ln ||prod_{k in steps} M_k||_2 by eigsh on Phi^T Phi.

    A first sweep pushes a unit vector through the factors, normalizing after each one; dividing
    factor k by that step's growth c_k keeps the iterates near unit size, and ln ||Phi|| =
    ln sqrt(lambda_max) + sum_k ln c_k."""
    from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, LinearOperator, eigsh

    v0 = np.random.default_rng(0).standard_normal(f.N)  # fixed start: the same run, the same number
    u, logs = v0 / np.linalg.norm(v0), []
    for k in steps:
        u = f.apply(k, u)
        c = float(np.linalg.norm(u))
        if c == 0.0:  # a random vector annihilated: the product is 0 (with probability 1)
            return -math.inf
        logs.append(math.log(c))
        u = u / c
    scale = np.exp(-np.array(logs))
    order = list(zip(steps, scale))

    def gram(v: np.ndarray) -> np.ndarray:
        for k, s in order:
            v = f.apply(k, v) * s
        for k, s in reversed(order):
            v = f.apply(k, v, transpose=True) * s
        return v

    op = LinearOperator((f.N, f.N), matvec=gram, dtype=float)
    try:
        lam = float(eigsh(op, k=1, which="LA", tol=LANCZOS_TOL, v0=v0, return_eigenvectors=False)[0])
    except (ArpackNoConvergence, ArpackError) as e:
        raise SolverError(f"||Phi(T)||_2: eigsh did not converge ({e})") from None
    return (0.5 * math.log(lam) if lam > 0 else -math.inf) + float(np.sum(logs))


def _block_factors(f: _Factors, start: int, stop: int) -> np.ndarray:
    """(stop - start, N, N) the dense factors M_k = I - mu H(k), k in [start, stop), at once:
    H(k) = sum of the kept links' incidence matrices (+1 at (i, i), -1 at (i, j) for j -> i)."""
    real, N = f.real, f.N
    sig = real.sigma[start:stop]
    out = np.empty((stop - start, N, N))
    lo, hi = real.drop_offsets[start], real.drop_offsets[stop]
    dk, dpos = real.drops[lo:hi, 0] - start, real.drop_pos[lo:hi]
    for p, L in enumerate(real.links):
        local = np.flatnonzero(sig == p)
        if not len(local):
            continue
        row = np.full(stop - start, -1, dtype=np.int64)
        row[local] = np.arange(len(local))
        kept = np.ones((len(local), len(L)))
        on_p = sig[dk] == p
        kept[row[dk[on_p]], dpos[on_p]] = 0.0
        for i, a, b in real.absent.tolist():  # an absent follower: every link of it dropped
            rows = row[max(a - start, 0):max(min(b, stop) - start, 0)]
            rows = rows[rows >= 0]
            if len(rows):
                kept[np.ix_(rows, np.flatnonzero((L[:, 0] == i) | (L[:, 1] == i)))] = 0.0
        out[local] = (np.eye(N).ravel() - f.mu * (kept @ f.incidence(p))).reshape(-1, N, N)
    return out


def _tree_product(M: np.ndarray) -> tuple[np.ndarray, float]:
    """(P, ln c) with M[n-1] ... M[1] M[0] = c P, by pairwise batched products, each level rescaled
    (a zero product stays zero, c = 1)."""
    logs = np.zeros(len(M))
    while len(M) > 1:
        odd = len(M) % 2
        pairs = np.matmul(M[1:len(M) - odd:2], M[0:len(M) - odd:2])  # later @ earlier
        plog = logs[1:len(M) - odd:2] + logs[0:len(M) - odd:2]
        m = np.abs(pairs).max(axis=(1, 2))
        m = np.where(m > 0, m, 1.0)
        pairs /= m[:, None, None]
        M = np.concatenate([pairs, M[len(M) - 1:]]) if odd else pairs
        logs = np.concatenate([plog + np.log(m), logs[-1:]]) if odd else plog + np.log(m)
    return M[0], float(logs[0])


def _log_norms_batched(f: _Factors, per_step: bool) -> tuple[float, float | None]:
    """(ln ||Phi(T)||_2, sum_k ln ||M_k||_2 or None), block by block (``BATCH_MAX_N``)."""
    T, N = f.real.T, f.N
    block = max(1, int(BATCH_FLOATS // (N * N)))
    P, log, log_ps = np.eye(N), 0.0, 0.0
    for start in range(0, T, block):
        M = _block_factors(f, start, min(start + block, T))
        if per_step:
            with np.errstate(divide="ignore"):  # a zero factor: ln 0 = -inf, as the product is 0
                log_ps += float(np.sum(np.log(np.linalg.norm(M, 2, axis=(1, 2)))))
        B, c = _tree_product(M)
        P = B @ P
        m = float(np.abs(P).max())
        if m > 0.0:  # a zero product stays zero: its log is -inf below
            P, log = P / m, log + c + math.log(m)
    norm = float(np.linalg.norm(P, 2))
    return (math.log(norm) + log if norm > 0 else -math.inf), (log_ps if per_step else None)


def _log_norm(f: _Factors, steps: range, method: Literal["dense", "lanczos"]) -> float:
    return _log_norm_dense(f, steps) if method == "dense" else _log_norm_lanczos(f, steps)


def _exp(log: float) -> float:
    """e**log, inf above the float range."""
    return math.exp(log) if log < 709.0 else math.inf


def certify(real: FaultRealization, sc: Scenario, mu: float, P0: np.ndarray, x0: np.ndarray, *,
            method: Method = "auto", per_step: bool = True) -> ErrorBound | NotCertified:
    """The certified bound on ||w~(T)||_P0 for this realization (module docstring).

    P0 (n0,): the diagonal of P0 > 0 (``lyapunov.assumption1``); x0 (n0,): x0(0). ``per_step``:
    also the product of the per-step norms (one norm per step: costly for large N and T)."""
    reasons = (("delays",) if real.has_delays else ()) + (
        ("absent followers",) if real.has_absence and not np.array_equal(sc.leader.A, np.eye(sc.leader.n)) else ())
    if reasons:
        return NotCertified(reasons=reasons, detail=_not_certified_detail(reasons))
    s = np.sqrt(np.asarray(P0, dtype=float))
    A0T = np.linalg.matrix_power(np.asarray(sc.leader.A, dtype=float), real.T)
    leader_factor = float(np.linalg.norm(s[:, None] * A0T / s[None, :], 2))
    initial = math.sqrt(sc.N) * float(np.linalg.norm(s * np.asarray(x0, dtype=float)))
    use: Literal["dense", "lanczos"] = ("dense" if sc.N <= DENSE_MAX_N else "lanczos") if method == "auto" else method
    if sc.N < 3:  # eigsh needs a Krylov space of dimension >= 3; a 1x1 or 2x2 product is dense anyway
        use = "dense"
    f = _Factors(real, sc, mu)
    if use == "dense" and sc.N <= BATCH_MAX_N:
        log_phi, log_ps = _log_norms_batched(f, per_step)
    else:
        log_phi = _log_norm(f, range(real.T), use)
        log_ps = sum(_log_norm(f, range(k, k + 1), use) for k in range(real.T)) if per_step else None
    phi = _exp(log_phi) if log_phi > -math.inf else 0.0
    return ErrorBound(
        steps=real.T, method=use, log10_phi_norm=log_phi / math.log(10), phi_norm=phi,
        leader_factor=leader_factor, initial_error=initial, bound=phi * leader_factor * initial,
        contraction_bound=phi * initial,
        log10_per_step=None if log_ps is None else log_ps / math.log(10),
        per_step_bound=None if log_ps is None else _exp(log_ps) * initial,
        overstatement=None if log_ps is None else _exp(log_ps - log_phi) if log_phi > -math.inf else math.inf)


def _not_certified_detail(reasons: tuple[str, ...]) -> str:
    parts = []
    if "delays" in reasons:
        parts.append("delays: w~(k+1) depends on w~(k - d), so no product of the effective graphs' factors "
                     "bounds it (a bound needs the augmented state (w~(k), ..., w~(k - MAX_DELAY)))")
    if "absent followers" in reasons:
        parts.append("absent followers: a held w_i(k+1) = w_i(k) is not A0 (...), so the error recursion is "
                     "not ((I - mu H(k)) (x) A0) w~(k) (it is when A0 = I)")
    return ("not certified: " + "; ".join(parts) + ". Still certified: positivity (w >= 0) when mu is within "
            "the nonnegativity bound of the original graphs")


def observer_error_norm(w_tilde: np.ndarray, P0: np.ndarray) -> float:
    """||w~||_P0 = sqrt(sum_i w~_i^T P0 w~_i) for w~ (N, n0) (rows x0 - w_i), P0 (n0,) diagonal."""
    return float(math.sqrt(np.sum(np.asarray(w_tilde, dtype=float) ** 2 * np.asarray(P0, dtype=float))))


def within_bound(measured: float, b: ErrorBound) -> bool:
    """measured <= the bound, up to BOUND_RTOL and the rounding of a simulated error (ROUNDING_ULPS)."""
    slack = ROUNDING_ULPS * np.finfo(float).eps * (b.steps + 1) * b.initial_error
    return bool(measured <= b.bound * (1.0 + BOUND_RTOL) + slack)
