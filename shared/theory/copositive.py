"""Common linear copositive Lyapunov functions for x(k+1) = M_sigma(k) x(k), M_p >= 0.

V(x) = v^T x with v >> 0 decreases along every mode iff (M_p^T - I) v << 0 for all p. The strict
system is homogeneous, so it is feasible iff the LP

    v >= 1,   (M_p^T - I) v <= -1   (all p)                                        (CCLF)

is (scale any strict solution up). When it is not, Gordan's alternative gives a certificate:
x_p >= 0, not all zero (normalised sum = 1), with sum_p (M_p - I) x_p >= 0 (Fornasini & Valcher
2012, Theorem 1 / the Farkas form in FIELD-NOTES). Equivalently a CCLF exists iff every
column-selected matrix [M_{p_1} e_1 | ... | M_{p_n} e_n] is Schur (:func:`column_selection_test`,
exponential in n: small cases only).

For the observer error system M_p = (I_N - mu H_p) (x) A0 (:func:`observer_modes`, sparse).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from poscon.shared.errors import SolverError
from poscon.shared.theory.lp import linprog
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.graphs import h_sparse
from poscon.shared.theory.tolerances import COPOSITIVE_TOL, LP_FEAS_TOL, spectral_radius

if TYPE_CHECKING:
    import scipy.sparse as sp

_HIGHS = {"primal_feasibility_tolerance": LP_FEAS_TOL, "dual_feasibility_tolerance": LP_FEAS_TOL}


@dataclass(frozen=True, eq=False)
class CopositiveResult:
    exists: bool
    v: np.ndarray | None
    """(n,) the CCLF weights (v >= 1) when one exists."""
    factor: float
    """max_{p,j} (M_p^T v)_j / v_j: V(x+) <= factor V(x) for x >= 0 (< 1 when it exists; nan if not)."""
    certificate: tuple[np.ndarray, ...] | None
    """When none exists: x_p (n,) for each mode, >= 0, summing to 1, with sum_p (M_p - I) x_p >= 0."""
    certificate_residual: float
    """min entry of sum_p (M_p - I) x_p (>= -COPOSITIVE_TOL for a valid certificate)."""


def common_linear_copositive(mats: list) -> CopositiveResult:
    """Solve (CCLF) for square nonnegative matrices (dense or scipy.sparse), else the certificate."""
    import scipy.sparse as sp

    Ms = [sp.csr_matrix(M) for M in mats]
    n = Ms[0].shape[0]
    P = len(Ms)
    I = sp.identity(n, format="csr")
    A_ub = sp.vstack([(M.T - I) for M in Ms], format="csr")
    res = linprog(np.ones(n), A_ub=A_ub, b_ub=-np.ones(n * P), bounds=[(1.0, None)] * n, method="highs",
                  options=_HIGHS)
    if res.status == 0:
        v = res.x
        factor = max(float(np.max((M.T @ v) / v)) for M in Ms)
        if not (np.all(v > 0) and factor < 1.0):
            raise SolverError(f"copositive LP answer does not re-verify (factor {factor:.6g})")
        return CopositiveResult(exists=True, v=v, factor=factor, certificate=None, certificate_residual=np.nan)
    if res.status != 2:
        raise SolverError(f"copositive LP: HiGHS status {res.status}: {res.message}")
    # certificate: x = (x_1..x_P) >= 0, 1^T x = 1, -sum_p (M_p - I) x_p <= 0
    G = sp.hstack([(M - I) for M in Ms], format="csr")
    cert = linprog(np.zeros(n * P), A_ub=-G, b_ub=np.zeros(n), A_eq=np.ones((1, n * P)), b_eq=[1.0],
                   bounds=[(0.0, None)] * (n * P), method="highs", options=_HIGHS)
    if cert.status != 0:
        raise SolverError("copositive LP infeasible but no Farkas certificate found "
                          f"(HiGHS status {cert.status}: {cert.message})")
    x = np.maximum(cert.x, 0.0)
    x = x / x.sum()
    xs = tuple(x[p * n:(p + 1) * n] for p in range(P))
    resid = float(np.min(G @ x))
    if resid < -COPOSITIVE_TOL:
        raise SolverError(f"Farkas certificate does not re-verify (min entry {resid:.3g})")
    return CopositiveResult(exists=False, v=None, factor=np.nan, certificate=xs, certificate_residual=resid)


def column_selection_test(mats: list[np.ndarray]) -> tuple[bool, float, tuple[int, ...]]:
    """Every column-selected matrix [M_{p_1} e_1 | ... | M_{p_n} e_n] Schur? (all P^n of them).

    Returns (all Schur, the largest spectral radius met, the selection (p_1..p_n) attaining it).
    """
    Ms = [np.asarray(M, float) for M in mats]
    n = Ms[0].shape[0]
    worst, arg = -1.0, ()
    for sel in itertools.product(range(len(Ms)), repeat=n):
        S = np.column_stack([Ms[p][:, j] for j, p in enumerate(sel)])
        r = spectral_radius(S)
        if r > worst:
            worst, arg = r, sel
    return worst < 1.0, worst, arg


def observer_modes(sc: Scenario, mu: float) -> "list[sp.csr_matrix]":
    """M_p = (I_N - mu H_p) (x) A0 for every graph, sparse (N n0, N n0)."""
    import scipy.sparse as sp

    N = sc.N
    A0 = sp.csr_matrix(np.asarray(sc.leader.A, float))
    return [sp.kron(sp.identity(N) - mu * h_sparse(g, sc.ids), A0, format="csr") for g in sc.graphs]


def describe_certificate(sc: Scenario, res: CopositiveResult, limit: int = 6) -> str:
    """The certificate's nonzero entries as 'x_G1[follower 2, comp 1] = 0.5', for a check's detail."""
    if res.certificate is None:
        return ""
    n0 = sc.leader.n
    parts = []
    for p, x in enumerate(res.certificate):
        for k in np.flatnonzero(x > 1e-12):
            fid = sc.ids[k // n0]
            parts.append((x[k], f"x_{sc.graphs[p].name}[follower {fid}, comp {k % n0 + 1}] = {x[k]:.4g}"))
    parts.sort(key=lambda t: -t[0])
    shown = "; ".join(s for _, s in parts[:limit]) + (f"; ... ({len(parts) - limit} more)" if len(parts) > limit else "")
    return (f"no common linear copositive Lyapunov function: Farkas certificate x_p >= 0, sum 1, with "
            f"sum_p (M_p - I) x_p >= 0 (min entry {res.certificate_residual:.3g}): {shown}")
