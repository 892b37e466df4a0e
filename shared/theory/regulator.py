"""The regulator equations of Assumption 3, with nonnegative solutions.

    A X + B U - X A0 = 0,   C X = C0,   X >= 0 (n, n0),   U >= 0 (m, n0)

In Kronecker form (column-major vec): [[I (x) A - A0^T (x) I, I (x) B], [I (x) C, 0]] [vec X; vec U]
= [0; vec C0]. If the coefficient matrix has full column rank the solution is unique and
Assumption 3 holds iff it is nonnegative; otherwise an LP looks for a nonnegative one in the affine
solution set (minimising sum(X) + sum(U), which keeps it bounded and deterministic).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from poscon.shared.errors import SolverError
from poscon.shared.theory.lp import linprog
from poscon.shared.theory.tolerances import LP_FEAS_TOL, NONNEG_TOL, RANK_TOL, REGULATOR_TOL, scaled


@dataclass(frozen=True, eq=False)
class RegulatorSolution:
    X: np.ndarray
    """(n, n0): the solution; when there is none, the least-squares point (``solvable`` False)."""
    U: np.ndarray
    """(m, n0)."""
    residual: float
    """||A X + B U - X A0||_F + ||C X - C0||_F of the returned (X, U) (inf if none)."""
    unique: bool
    solvable: bool
    nonnegative: bool
    detail: str

    @property
    def holds(self) -> bool:
        return self.solvable and self.nonnegative


def _system(A: np.ndarray, B: np.ndarray, C: np.ndarray, A0: np.ndarray, C0: np.ndarray):
    n, m = B.shape
    n0 = A0.shape[0]
    q = C.shape[0]
    In0 = np.eye(n0)
    top = np.hstack([np.kron(In0, A) - np.kron(A0.T, np.eye(n)), np.kron(In0, B)])
    bot = np.hstack([np.kron(In0, C), np.zeros((q * n0, m * n0))])
    M = np.vstack([top, bot])
    rhs = np.concatenate([np.zeros(n * n0), C0.reshape(-1, order="F")])
    return M, rhs, n, m, n0


def residual(A, B, C, A0, C0, X, U) -> float:
    """||A X + B U - X A0||_F + ||C X - C0||_F."""
    return float(np.linalg.norm(A @ X + B @ U - X @ A0) + np.linalg.norm(C @ X - C0))


def solve_regulator(A: np.ndarray, B: np.ndarray, C: np.ndarray, A0: np.ndarray,
                    C0: np.ndarray) -> RegulatorSolution:
    """Solve Assumption 3's equations for one follower; see the module docstring."""
    A, B, C, A0, C0 = (np.asarray(v, float) for v in (A, B, C, A0, C0))
    M, rhs, n, m, n0 = _system(A, B, C, A0, C0)
    scale = max(1.0, float(np.max(np.abs(M))), float(np.max(np.abs(C0))))
    tol = REGULATOR_TOL * scale
    sv = np.linalg.svd(M, compute_uv=False)
    rank = int(np.sum(sv > RANK_TOL * max(1.0, sv[0] if sv.size else 1.0)))
    unique = rank == M.shape[1]
    z, *_ = np.linalg.lstsq(M, rhs, rcond=None)

    def split(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return z[: n * n0].reshape(n, n0, order="F"), z[n * n0:].reshape(m, n0, order="F")

    X, U = split(z)
    res = residual(A, B, C, A0, C0, X, U)
    if res > tol:
        return RegulatorSolution(X=X, U=U, residual=res, unique=unique, solvable=False,
                                 nonnegative=False, detail=f"no solution: least-squares residual {res:.3g}")
    XU = np.concatenate([X.ravel(), U.ravel()])
    if float(XU.min()) >= scaled(XU, NONNEG_TOL):
        X, U = np.maximum(X, 0.0), np.maximum(U, 0.0)
        how = "unique solution" if unique else "least-norm solution"
        return RegulatorSolution(X=X, U=U, residual=residual(A, B, C, A0, C0, X, U), unique=unique,
                                 solvable=True, nonnegative=True, detail=f"{how}, nonnegative")
    if unique:
        return RegulatorSolution(X=X, U=U, residual=res, unique=True, solvable=True, nonnegative=False,
                                 detail=f"unique solution has a negative entry (min {XU.min():.4g})")
    lp = linprog(np.ones(M.shape[1]), A_eq=M, b_eq=rhs, bounds=[(0.0, None)] * M.shape[1], method="highs",
                 options={"primal_feasibility_tolerance": LP_FEAS_TOL, "dual_feasibility_tolerance": LP_FEAS_TOL})
    if lp.status == 2:
        return RegulatorSolution(X=X, U=U, residual=res, unique=False, solvable=True, nonnegative=False,
                                 detail=f"solutions exist ({M.shape[1] - rank}-dimensional family) but "
                                        "none is nonnegative (LP infeasible)")
    if lp.status != 0:
        raise SolverError(f"regulator LP: HiGHS status {lp.status}: {lp.message}")
    X, U = split(lp.x)
    X, U = np.maximum(X, 0.0), np.maximum(U, 0.0)
    res = residual(A, B, C, A0, C0, X, U)
    if res > tol:
        raise SolverError(f"regulator LP answer does not re-verify: residual {res:.3g}")
    return RegulatorSolution(X=X, U=U, residual=res, unique=False, solvable=True, nonnegative=True,
                             detail=f"non-unique ({M.shape[1] - rank}-dimensional family); nonnegative "
                                    "solution by LP")
