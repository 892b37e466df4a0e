"""Positive stabilization and detection, exactly, by linear programming (Ait Rami & Tadeo, 2007).

(A, B) is *positively stabilizable* (the paper's definition) iff some K, of any sign, makes A + BK
nonnegative and Schur. For a fixed bound rho the LP in d (n,), Z (m, n)

    d >= 1,   A diag(d) + B Z >= 0,   (A diag(d) + B Z) 1 <= rho d                     (LP_rho)

is feasible iff some K = Z diag(d)^-1 gives a nonnegative A + BK with a Collatz-Wielandt vector d,
i.e. (homogeneity, d >> 0 scaled to d >= 1) iff rho >= the best spectral radius reachable, up to
the infimum not being attained (then every rho above it is feasible). Bisection on rho therefore
gives the best spectral radius any nonnegative closed loop can reach, ``rho_best``: the pair is
positively stabilizable iff rho_best < 1. Positive detectability of (A, C) is the same on
(A^T, C^T), with the observer gain K3 = -K'^T (A - K3 C = (A^T + C^T K')^T).

Sign constraints: ``sign=-1`` adds Z <= 0 (K1 <= 0, or K3 >= 0 on the dual pair), as the design
needs. With A >= 0, B >= 0 and one input this loses nothing: min(K, 0) keeps every column of
A + BK either unchanged or equal to A's (>= 0), and lowers the matrix, hence its Perron root.

The LPs go through :mod:`lp` (scipy's HiGHS); agents never import this module.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from poscon.shared.errors import SolverError
from poscon.shared.theory.lp import linprog
from poscon.shared.theory.tolerances import BISECT_TOL, LP_FEAS_TOL, SCHUR_MARGIN, is_nonneg, spectral_radius

_HIGHS = {"primal_feasibility_tolerance": LP_FEAS_TOL, "dual_feasibility_tolerance": LP_FEAS_TOL}


@dataclass(frozen=True, eq=False)
class PositiveStabilization:
    """Result of the bisection for one pair (A, B)."""

    rho: float
    """Smallest spectral radius of a nonnegative A + BK found (numpy-verified); inf if A + BK >= 0
    is impossible for every K. The true infimum lies in [lower, rho] (width <= BISECT_TOL)."""
    lower: float
    """Largest rho for which LP_rho was infeasible (0 if none was)."""
    K: np.ndarray | None
    """(m, n) a gain achieving ``rho``, or None."""
    sign: int
    """0: K of any sign; -1: K <= 0 was imposed."""
    lp_solves: int

    @property
    def stabilizable(self) -> bool:
        return self.rho < 1.0 - SCHUR_MARGIN


class _LP:
    """LP_rho for one (A, B, sign), built once; only the rho coefficients change."""

    def __init__(self, A: np.ndarray, B: np.ndarray, sign: int) -> None:
        A = np.asarray(A, float)
        B = np.asarray(B, float)
        n, m = B.shape
        self.A, self.B, self.n, self.m, self.sign = A, B, n, m, sign
        nv = n + m * n
        # entry (i, j) of A diag(d) + B Z:  A_ij d_j + sum_k B_ik Z_kj
        E = np.zeros((n * n, nv))
        for i in range(n):
            for j in range(n):
                r = i * n + j
                E[r, j] = A[i, j]
                E[r, n + np.arange(m) * n + j] = B[i, :]
        self.E = E
        R = E.reshape(n, n, nv).sum(axis=1)  # row sums (A diag(d) + B Z) 1
        self.R = R
        self.c = np.concatenate([np.ones(n), np.zeros(m * n)])
        zb = (None, 0.0) if sign < 0 else ((0.0, None) if sign > 0 else (None, None))
        self.bounds = [(1.0, None)] * n + [zb] * (m * n)
        self.solves = 0

    def solve(self, rho: float | None) -> tuple[np.ndarray, np.ndarray] | None:
        """(d, Z) feasible for LP_rho (no row-sum bound when rho is None), or None if infeasible."""
        n = self.n
        A_ub = -self.E
        b_ub = np.zeros(n * n)
        if rho is not None:
            Rr = self.R.copy()
            Rr[np.arange(n), np.arange(n)] -= rho
            A_ub = np.vstack([A_ub, Rr])
            b_ub = np.concatenate([b_ub, np.zeros(n)])
        self.solves += 1
        # HiGHS occasionally ends with status 4 ("unknown") at the tight tolerances: retry with its
        # defaults, then with the interior-point method. An LP still undecided counts as
        # infeasible: that can only make the reported rho (always a verified closed loop)
        # pessimistic, never optimistic.
        for method, opts in (("highs", _HIGHS), ("highs-ds", {}), ("highs-ipm", {})):
            res = linprog(self.c, A_ub=A_ub, b_ub=b_ub, bounds=self.bounds, method=method, options=opts)
            if res.status in (0, 2):
                break
        if res.status == 2 or res.status == 4:
            return None
        if res.status != 0:
            raise SolverError(f"positive-stabilization LP: HiGHS status {res.status}: {res.message}")
        d = res.x[:n]
        Z = res.x[n:].reshape(self.m, n)
        return d, Z

    def gain(self, d: np.ndarray, Z: np.ndarray) -> np.ndarray:
        return snap_gain(self.A, self.B, Z / d[None, :], self.sign)


def snap_gain(A: np.ndarray, B: np.ndarray, K: np.ndarray, sign: int = 0) -> np.ndarray:
    """Move a single-input gain onto its exact nonnegativity bounds (LP answers miss by ~1e-10).

    For m = 1, column j of A + BK is A[:, j] + B[:, 0] K_j >= 0, an interval [lo_j, hi_j] for K_j;
    a K_j outside it by rounding is clipped into it (and to <= 0 when sign < 0 allows). Multi-input
    gains are returned unchanged.
    """
    if B.shape[1] != 1:
        return K
    b = B[:, 0]
    K = K.copy()
    for j in range(A.shape[1]):
        pos, neg = b > 0, b < 0
        lo = float(np.max(-A[pos, j] / b[pos])) if pos.any() else -np.inf
        hi = float(np.min(-A[neg, j] / b[neg])) if neg.any() else np.inf
        if sign < 0:
            hi = min(hi, 0.0)
        elif sign > 0:
            lo = max(lo, 0.0)
        if lo <= hi:
            K[0, j] = min(max(K[0, j], lo), hi)
    return K


def _wlog_nonpositive(A: np.ndarray, B: np.ndarray) -> bool:
    return B.shape[1] == 1 and bool(np.all(A >= 0)) and bool(np.all(B >= 0))


def best_spectral_radius(A: np.ndarray, B: np.ndarray, sign: int = 0) -> PositiveStabilization:
    """Bisection on LP_rho: the best spectral radius of a nonnegative A + BK (K >= / <= 0 per sign).

    A (n, n), B (n, m). Every upper bound is the numpy spectral radius of an actual nonnegative
    closed loop, so ``rho`` is achievable, not just an LP number.
    """
    lp = _LP(A, B, sign)
    first = lp.solve(None)
    if first is None:
        return PositiveStabilization(rho=np.inf, lower=np.inf, K=None, sign=sign, lp_solves=lp.solves)
    best_K, best = None, np.inf

    def consider(d: np.ndarray, Z: np.ndarray) -> float:
        nonlocal best_K, best
        K = lp.gain(d, Z)
        M = lp.A + lp.B @ K
        r = spectral_radius(M)
        if is_nonneg(M) and r < best:
            best_K, best = K, r
        return r

    d0, Z0 = first
    consider(d0, Z0)
    M0d = (lp.A * d0[None, :] + lp.B @ Z0).sum(axis=1)
    hi = float(np.max(M0d / d0))
    hi = max(hi, best) if np.isfinite(best) else hi
    lo = 0.0
    # rho = 0 may be reachable (a nilpotent closed loop): try it first, it settles many cases at once
    z = lp.solve(0.0)
    if z is not None:
        consider(*z)
        hi = 0.0
    while hi - lo > BISECT_TOL:
        mid = 0.5 * (lo + hi)
        z = lp.solve(mid)
        if z is None:
            lo = mid
        else:
            r = consider(*z)
            hi = max(min(mid, r), lo)
    if best_K is None:
        raise SolverError("positive-stabilization LP: feasible points gave no nonnegative closed loop")
    # An "infeasible" verdict holds only up to the LP's feasibility tolerance: near the boundary a
    # gain found earlier can beat a mid the LP refused. What is
    # achieved bounds the infimum from above, so the bracket stays [min(lo, best), best].
    return PositiveStabilization(rho=best, lower=min(lo, best), K=best_K, sign=sign, lp_solves=lp.solves)


def design_target(rho_best: float, slack: float) -> float:
    """The closed-loop bound a design aims at: rho_best + slack (1 - rho_best)."""
    return rho_best + slack * (1.0 - rho_best)


def gain_with_bound(A: np.ndarray, B: np.ndarray, rho: float, sign: int = -1) -> np.ndarray | None:
    """A gain K (sign-constrained) with A + BK >= 0 and a Collatz-Wielandt bound rho, or None."""
    lp = _LP(A, B, sign)
    z = lp.solve(rho)
    if z is None:
        return None
    return lp.gain(*z)


def nonpositive_is_wlog(A: np.ndarray, B: np.ndarray) -> bool:
    """True when K <= 0 costs nothing (A >= 0, B >= 0, one input): sign=-1 best == sign=0 best."""
    return _wlog_nonpositive(np.asarray(A, float), np.asarray(B, float))
