"""The one place that runs a cvxpy solver (Clarabel), imported lazily by ``lmi`` and ``lyapunov``.

cvxpy does not raise on an infeasible problem: the status says so. ``solve`` turns the status into
a bool against cvxpy's named group ``SOLUTION_PRESENT``, so no caller reads ``.value`` after a
failed solve, and turns a solver crash into ``SolverError`` naming the problem.
"""

from __future__ import annotations

from typing import Any

from poscon.shared.errors import SolverError


def solve(prob: Any, what: str) -> bool:
    """Solve ``prob`` with Clarabel; True iff a solution is present."""
    import cvxpy as cp
    from cvxpy.settings import SOLUTION_PRESENT

    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.SolverError as e:
        raise SolverError(f"{what}: {e}") from None
    return prob.status in SOLUTION_PRESENT
