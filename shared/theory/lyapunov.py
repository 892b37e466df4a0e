"""Assumption 1 (a diagonal P0) and the paper's common quadratic Lyapunov function.

* :func:`assumption1`: a diagonal P0 > 0 with A0^T P0 A0 - P0 <= 0. P0 = I is tried first (it is
  what the paper uses); otherwise a diagonal SDP with Clarabel: minimise t subject to
  A0^T diag(p) A0 - diag(p) <= t I, 1 <= p <= LMI_QMAX (normalised: min diag = 1). The answer is
  re-verified by eigenvalues: it holds iff lambda_max(A0^T P0 A0 - P0) <= LYAP_TOL max(P0).
* :func:`common_quadratic`: V(w~) = w~^T (I_N (x) P0) w~ along w~+ = M_p w~, M_p = (I - mu H_p) (x) A0.
  Its exact guaranteed one-step decrease factor is
      max_p || (I (x) S) M_p (I (x) S^-1) ||_2^2 = max_p ||I - mu H_p||_2^2 ||S A0 S^-1||_2^2,
  S = P0^{1/2} (the Kronecker product of two matrices has the product of their norms). For
  symmetric H_p, ||I - mu H_p||_2 = max_i |1 - mu lambda_i(H_p)|, and Assumption 1 says
  ||S A0 S^-1||_2 <= 1, so the factor is at most the paper's bound max_{p,i} |1 - mu lambda_i|^2.
  (The paper writes 1 - mu lambda_i <= rho_bar; what the argument needs is |1 - mu lambda_i|.)

cvxpy is imported inside the function that needs it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from poscon.shared.theory import cvx
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.graphs import h_sparse
from poscon.shared.theory.stepsize import MuBounds, contraction_factor
from poscon.shared.theory.tolerances import LMI_QMAX, LYAP_TOL


@dataclass(frozen=True, eq=False)
class Assumption1Result:
    holds: bool
    P0: np.ndarray | None
    """(n0,) the diagonal of P0 (min = 1), or the best found when it fails."""
    value: float
    """lambda_max(A0^T P0 A0 - P0) / max(P0): <= LYAP_TOL iff Assumption 1 holds with this P0."""
    method: str
    """"identity" or "sdp"."""


def _lyap_value(A0: np.ndarray, p: np.ndarray) -> float:
    P = np.diag(p)
    W = A0.T @ P @ A0 - P
    return float(np.linalg.eigvalsh((W + W.T) / 2).max() / max(1.0, float(p.max())))


def assumption1(A0: np.ndarray) -> Assumption1Result:
    """A diagonal P0 > 0 with A0^T P0 A0 - P0 <= 0; see the module docstring."""
    A0 = np.asarray(A0, float)
    n0 = A0.shape[0]
    one = np.ones(n0)
    v = _lyap_value(A0, one)
    if v <= LYAP_TOL:
        return Assumption1Result(holds=True, P0=one, value=v, method="identity")
    import cvxpy as cp

    p = cp.Variable(n0)
    t = cp.Variable()
    W = A0.T @ cp.diag(p) @ A0 - cp.diag(p)
    cons = [(W + W.T) / 2 << t * np.eye(n0), p >= 1, p <= LMI_QMAX]
    prob = cp.Problem(cp.Minimize(t), cons)
    if not cvx.solve(prob, "Assumption 1 SDP"):
        return Assumption1Result(holds=False, P0=None, value=v, method="sdp")
    pv = np.maximum(np.asarray(p.value, float), 1e-12)
    pv = pv / pv.min()
    val = _lyap_value(A0, pv)
    if val > LYAP_TOL and val < v:
        return Assumption1Result(holds=False, P0=pv, value=val, method="sdp")
    if val > LYAP_TOL:
        return Assumption1Result(holds=False, P0=one, value=v, method="identity")
    return Assumption1Result(holds=True, P0=pv, value=val, method="sdp")


@dataclass(frozen=True, eq=False)
class QuadraticResult:
    factor: float
    """max_p ||(I (x) S) M_p (I (x) S^-1)||_2^2: V(w~+) <= factor V(w~); < 1 means a common
    quadratic Lyapunov function with a guaranteed decrease."""
    paper_bound: float
    """max_{p,i} |1 - mu lambda_i(H_p)|^2 (the paper's rho_bar^2), nan for a non-symmetric H_p."""
    per_graph: tuple[float, ...]
    """||I - mu H_p||_2 per graph."""
    leader_gain: float
    """||S A0 S^-1||_2 (<= 1 under Assumption 1)."""


def _norm2(Hmu) -> float:
    """Spectral norm of a (possibly sparse) square matrix."""
    import scipy.sparse as sp

    if sp.issparse(Hmu):
        if Hmu.shape[0] <= 2000:
            Hmu = Hmu.toarray()
        else:
            from scipy.sparse.linalg import svds

            return float(svds(Hmu, k=1, return_singular_vectors=False)[0])
    return float(np.linalg.norm(Hmu, 2))


def common_quadratic(sc: Scenario, mu: float, P0: np.ndarray, bounds: MuBounds) -> QuadraticResult:
    """The decrease factor of V = w~^T (I (x) P0) w~; see the module docstring. P0: (n0,) diagonal."""
    import scipy.sparse as sp

    s = np.sqrt(np.asarray(P0, float))
    A0 = np.asarray(sc.leader.A, float)
    lg = float(np.linalg.norm((s[:, None] * A0) / s[None, :], 2))
    norms = []
    paper = 0.0
    for g, spec in zip(sc.graphs, bounds.spectra):
        if spec.symmetric:
            nm = contraction_factor(mu, spec.lambda_min, spec.lambda_max)
            paper = max(paper, nm ** 2)
        else:
            nm = _norm2(sp.identity(sc.N) - mu * h_sparse(g, sc.ids))
            paper = np.nan
        norms.append(nm)
    factor = max(norms) ** 2 * lg ** 2
    return QuadraticResult(factor=float(factor), paper_bound=float(paper), per_graph=tuple(norms), leader_gain=lg)
