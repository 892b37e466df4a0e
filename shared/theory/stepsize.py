"""The observer step size mu: the paper's bound, the exact bounds, and the automatic choice.

The distributed observer's error system is w~(k+1) = ((I_N - mu H_sigma(k)) (x) A0) w~(k).

* paper_bound: Lemma 2 asks 0 < mu < 1/(N+1) (sufficient for the next item, since (H_p)_ii <= N).
* nonnegativity_bound: I - mu H_p >= 0 entry-wise for every p iff mu <= 1 / max_p max_i (H_p)_ii
  (off-diagonal entries are mu a_ij >= 0 whatever mu is): exact, non-strict.
* convergence_bound: for symmetric positive definite H_p (Assumption 2), max_i |1 - mu lambda_i(H_p)|
  < 1 for every p iff 0 < mu < 2 / lambda_bar, lambda_bar = max_p lambda_max(H_p).
* auto: argmin over mu in (0, nonnegativity_bound] of max_{p,i} |1 - mu lambda_i(H_p)|. The objective
  is max(|1 - mu lambda_lo|, |1 - mu lambda_hi|) with lambda_lo = min_p lambda_min(H_p), lambda_hi =
  lambda_bar; it decreases up to 2 / (lambda_lo + lambda_hi) and increases after, so the answer is
  min(2 / (lambda_lo + lambda_hi), nonnegativity_bound).

Below EIGSH_MIN_N followers H_p is dense (``graphs.h_matrix``, numpy eigvalsh: no scipy import); from
there on it is sparse (``graphs.h_sparse``) and its extreme eigenvalues come from scipy.sparse eigsh
(which="SA" for lambda_min, shift-invert as the fallback), so a large N needs no dense N x N eigendecomposition.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from poscon.shared.model.graphs import h_matrix, h_sparse
from poscon.shared.model.scenario import Graph, Scenario
from poscon.shared.theory.tolerances import EIG_REL_TOL, EIGSH_MIN_N


@dataclass(frozen=True)
class GraphSpectrum:
    name: str
    lambda_min: float
    """Smallest eigenvalue of the symmetric part of H_p."""
    lambda_max: float
    max_diag: float
    """max_i (H_p)_ii = max in-degree (+1 with the leader)."""
    symmetric: bool


def graph_spectrum(g: Graph, ids: tuple[int, ...]) -> GraphSpectrum:
    if len(ids) < EIGSH_MIN_N:
        # dense H_p (equal to the sparse one entry by entry): no scipy import for small scenarios
        H = h_matrix(g, ids)
        sym = bool(np.array_equal(H, H.T))
        ev = np.linalg.eigvalsh(H if sym else (H + H.T) * 0.5)
        return GraphSpectrum(name=g.name, lambda_min=float(ev[0]), lambda_max=float(ev[-1]),
                             max_diag=float(H.diagonal().max()), symmetric=sym)
    import scipy.sparse as sp
    from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigsh, splu

    H = h_sparse(g, ids)
    sym = (H - H.T).count_nonzero() == 0
    Hs = H if sym else (H + H.T) * 0.5
    N = H.shape[0]
    hi = float(eigsh(Hs, k=1, which="LA", tol=EIG_REL_TOL, return_eigenvectors=False)[0])
    try:
        lo = float(eigsh(Hs, k=1, which="SA", tol=EIG_REL_TOL, return_eigenvectors=False)[0])
    except ArpackNoConvergence:
        # shift-invert just below 0: H_p is positive semidefinite (bidirected), so the eigenvalue
        # nearest the shift is lambda_min; H - sigma I is positive definite, and a symmetric
        # ordering keeps the LU fill small
        sigma = -1e-3 * max(hi, 1.0)
        lu = splu((Hs - sigma * sp.identity(N)).tocsc(), permc_spec="MMD_AT_PLUS_A")
        op = LinearOperator(Hs.shape, matvec=lu.solve, dtype=float)
        lo = float(eigsh(Hs, k=1, sigma=sigma, which="LM", OPinv=op, tol=EIG_REL_TOL,
                         return_eigenvectors=False)[0])
    return GraphSpectrum(name=g.name, lambda_min=lo, lambda_max=hi, max_diag=float(H.diagonal().max()),
                         symmetric=bool(sym))


@dataclass(frozen=True)
class MuBounds:
    paper_bound: float
    """1 / (N + 1): the Lemma's condition is 0 < mu < paper_bound (strict)."""
    nonnegativity_bound: float
    """1 / max_p max_i (H_p)_ii: I - mu H_p >= 0 for all p iff mu <= this (non-strict)."""
    convergence_bound: float
    """2 / lambda_bar: max |1 - mu lambda_i| < 1 iff mu < this (strict), when lambda_min > 0."""
    lambda_min: float
    """min_p lambda_min(H_p) (the paper's lambda underbar)."""
    lambda_max: float
    """max_p lambda_max(H_p) (the paper's lambda bar)."""
    auto: float
    """The automatic mu: min(2 / (lambda_min + lambda_max), nonnegativity_bound)."""
    spectra: tuple[GraphSpectrum, ...]


def contraction_factor(mu: float, lam_lo: float, lam_hi: float) -> float:
    """max over lambda in {lam_lo, lam_hi} of |1 - mu lambda| (= the max over all eigenvalues)."""
    return max(abs(1.0 - mu * lam_lo), abs(1.0 - mu * lam_hi))


def mu_bounds(sc: Scenario) -> MuBounds:
    """Every bound on mu for the scenario's graphs; see the module docstring."""
    spectra = tuple(graph_spectrum(g, sc.ids) for g in sc.graphs)
    lam_lo = min(s.lambda_min for s in spectra)
    lam_hi = max(s.lambda_max for s in spectra)
    nb = 1.0 / max(s.max_diag for s in spectra) if max(s.max_diag for s in spectra) > 0 else np.inf
    conv = 2.0 / lam_hi if lam_hi > 0 else np.inf
    opt = 2.0 / (lam_lo + lam_hi) if lam_lo + lam_hi > 0 else nb
    return MuBounds(paper_bound=1.0 / (sc.N + 1), nonnegativity_bound=nb, convergence_bound=conv,
                    lambda_min=lam_lo, lambda_max=lam_hi, auto=float(min(opt, nb)), spectra=spectra)


def auto_mu(sc: Scenario) -> float:
    """The mu with the smallest guaranteed contraction factor among those keeping I - mu H_p >= 0."""
    return mu_bounds(sc).auto


def scenario_mu(sc: Scenario, bounds: MuBounds | None = None) -> float:
    """The scenario's mu, or the automatic one for ``mu = "auto"``."""
    if sc.mu == "auto":
        return (bounds or mu_bounds(sc)).auto
    return float(sc.mu)
