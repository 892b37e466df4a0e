"""The paper's Algorithm 1 (step a), as it can actually be solved: diagonal Q, cvxpy + Clarabel.

As printed, step (a) asks for a diagonal Q > 0 with

    (a)  (B^T Q^-1 B) I - B B^T Q^-1 >= 0    (entry-wise)
    (b)  A Q A^T - B B^T - Q < 0             (negative definite)

and sets K1 = -(B^T Q^-1 B)^-1 B^T Q^-1 A. Read literally, (a) cannot hold when B has two or more
nonzero entries (an off-diagonal entry -b_i b_k s_k is negative). The evident intent is that the
same matrix multiplied by A on the right be nonnegative:

    (a') (B^T S B) A - B B^T S A >= 0,   S = Q^-1,   i.e.  (B^T S B)(A + B K1) >= 0,

so A + B K1 >= 0, and K1 <= 0 automatically when A, B, S >= 0. With (a') and (b),
(A + BK1) Q (A + BK1)^T < Q, so A + BK1 is Schur. Proof: with g = (B^T S B)^-1 and
Pi = I - B g B^T S (so Pi B = 0), F = A + BK1 = Pi A and Pi Q Pi^T = Q - B g B^T; hence
F Q F^T - Q = Pi (A Q A^T - B B^T - Q) Pi^T - B g B^T. For x != 0 the first term is < 0 unless
Pi^T x = 0, i.e. x = S B y with y != 0, and then x^T B g B^T x = y^T (B^T S B) y > 0.

(a') is linear in s = diag(S), (b) is an LMI in q = diag(Q) = 1/s: jointly nonconvex. We solve it
by convex-concave iterations. Entry (i, j) of (a') is sum_k c_k / q_k >= 0 with
c_k = b_k^2 A_ij - b_i b_k A_kj; the terms with c_k > 0 are convex in q and are replaced by their
tangent at the previous iterate q^t (a lower bound: every iterate satisfies (a') exactly); the
c_k < 0 terms stay as inv_pos. Each step minimises t subject to A Q A^T - B B^T - Q <= t I,
I / LMI_QMAX <= Q <= I (B scaled to max |b| = 1; scaling Q down keeps (b), so this normalisation
loses only the condition-number cap), starting from an s satisfying (a') found by an LP; it stops
once t <= -LMI_MARGIN. Single-input only (the paper's u_i is scalar). Observer gains: the same on
(A^T, C^T), K3 = -K'^T.

cvxpy is imported inside :func:`algorithm1_gain` only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from poscon.shared.theory import cvx
from poscon.shared.errors import SolverError
from poscon.shared.theory.lp import linprog
from poscon.shared.theory.tolerances import LMI_MARGIN, LMI_MAX_ITER, LMI_QMAX, LP_FEAS_TOL, is_nonneg, spectral_radius


@dataclass(frozen=True, eq=False)
class LmiGain:
    ok: bool
    K: np.ndarray | None
    """(1, n) K = -(B^T S B)^-1 B^T S A when ok."""
    q: np.ndarray | None
    """(n,) diag(Q)."""
    rho: float
    """Spectral radius of A + BK (nan when not ok)."""
    t: float
    """lambda_max(A Q A^T - B B^T - Q) at the last iterate (< 0 when ok); when (a') fails, the
    best smallest entry of A + B K1 (< 0) instead."""
    iterations: int
    reason: str


def _coefficients(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """c[i, j, k] = b_k^2 A_ij - b_i b_k A_kj: entry (i, j) of (a') is sum_k c[i, j, k] s_k."""
    return (b[None, None, :] ** 2) * A[:, :, None] - b[:, None, None] * (b[None, :] * A.T)[None, :, :]


def gain_from_q(A: np.ndarray, b: np.ndarray, q: np.ndarray) -> np.ndarray:
    s = 1.0 / q
    return -((b * s) @ A / float(b @ (s * b)))[None, :]


def lmi_t(A: np.ndarray, b: np.ndarray, q: np.ndarray) -> float:
    W = A @ np.diag(q) @ A.T - np.outer(b, b) - np.diag(q)
    return float(np.linalg.eigvalsh((W + W.T) / 2).max())


def algorithm1_gain(A: np.ndarray, B: np.ndarray) -> LmiGain:
    """Algorithm 1 step (a) read as (a') + (b); see the module docstring. A (n, n), B (n, 1)."""
    import cvxpy as cp

    A = np.asarray(A, float)
    B = np.asarray(B, float)
    n = A.shape[0]
    if B.shape[1] != 1:
        return LmiGain(False, None, None, np.nan, np.nan, 0, f"single input only (B has {B.shape[1]} columns)")
    bscale = float(np.max(np.abs(B)))
    if bscale == 0.0:
        return LmiGain(False, None, None, np.nan, np.nan, 0, "B = 0")
    # K1 = -(b^T S A)/(b^T S b) scales as 1/|b| and B K1 not at all: work with b / max|b|
    b = B[:, 0] / bscale
    c = _coefficients(A, b).reshape(n * n, n)
    c[np.abs(c) < 1e-15 * max(1.0, np.abs(c).max())] = 0.0
    rows = [r for r in range(n * n) if np.any(c[r] < 0)]
    # a start satisfying (a'), and the number when there is none: maximise tau, the smallest entry
    # of A + B K1 = (c s) / (B^T S B), over diagonal S with B^T S B = 1 and cond(S) <= LMI_QMAX
    # (sigma <= s_k <= LMI_QMAX sigma), an LP in (s, sigma, tau)
    nr = n * n
    A_ub = np.vstack([
        np.hstack([-c, np.zeros((nr, 1)), np.ones((nr, 1))]),                    # tau - c s <= 0
        np.hstack([-np.eye(n), np.ones((n, 1)), np.zeros((n, 1))]),               # sigma - s <= 0
        np.hstack([np.eye(n), -LMI_QMAX * np.ones((n, 1)), np.zeros((n, 1))]),    # s - QMAX sigma <= 0
    ])
    A_eq = np.concatenate([b ** 2, [0.0, 0.0]])[None, :]
    obj = np.zeros(n + 2)
    obj[-1] = -1.0
    lp = linprog(obj, A_ub=A_ub, b_ub=np.zeros(A_ub.shape[0]), A_eq=A_eq, b_eq=[1.0],
                 bounds=[(0.0, None)] * (n + 1) + [(None, 1.0)], method="highs",
                 options={"primal_feasibility_tolerance": LP_FEAS_TOL})
    if lp.status != 0:
        raise SolverError(f"Algorithm 1 start LP: HiGHS status {lp.status}: {lp.message}")
    tau = float(lp.x[-1])
    if tau < -1e-12:
        return LmiGain(False, None, None, np.nan, tau, 0,
                       "condition (a') fails for every diagonal Q > 0 with cond(Q) <= "
                       f"{LMI_QMAX:g}: the best smallest entry of A + B K1 is {tau:.4g} < 0")
    # (a') is homogeneous in q, and (b) survives scaling Q down (theta (A Q A^T - Q) - B B^T <=
    # theta (A Q A^T - Q - B B^T) for theta <= 1), so normalise max q = 1, min q >= 1 / LMI_QMAX
    q = 1.0 / np.maximum(lp.x[:n], 1e-300)
    q = q / q.max()
    qlo = min(1.0 / LMI_QMAX, float(q.min()))
    t = lmi_t(A, b, q)
    it = 0
    while t > -LMI_MARGIN and it < LMI_MAX_ITER:
        it += 1
        qv = cp.Variable(n)
        tv = cp.Variable()
        W = A @ cp.diag(qv) @ A.T - np.outer(b, b) - cp.diag(qv)
        cons = [(W + W.T) / 2 << tv * np.eye(n), qv >= qlo, qv <= 1.0]
        for r in rows:
            neg = np.maximum(-c[r], 0.0)
            pos = np.maximum(c[r], 0.0)
            lhs = neg @ cp.inv_pos(qv)
            rhs = float(np.sum(2.0 * pos / q)) - (pos / q ** 2) @ qv
            cons.append(lhs <= rhs)
        prob = cp.Problem(cp.Minimize(tv), cons)
        if not cvx.solve(prob, f"Algorithm 1 iteration {it}"):
            return LmiGain(False, None, None, np.nan, t, it, f"iteration {it}: solver status {prob.status}")
        qn = np.clip(np.asarray(qv.value, float), qlo, 1.0)
        tn = lmi_t(A, b, qn)
        if tn > t - 1e-9:
            break
        q, t = qn, tn
    if t > -LMI_MARGIN:
        return LmiGain(False, None, q, np.nan, t, it,
                       f"condition (b) not reached: lambda_max(A Q A^T - B B^T - Q) = {t:.4g} >= 0 at the "
                       "best diagonal Q found with (a')")
    K = gain_from_q(A, b, q) / bscale
    F = A + B @ K
    if not is_nonneg(F):
        raise SolverError(f"Algorithm 1 gain does not re-verify: min(A + BK1) = {F.min():.3g}")
    return LmiGain(True, K, q, spectral_radius(F), t, it, "ok")
