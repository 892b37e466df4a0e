"""Every numerical tolerance and margin poscon uses, in one place, each with the reason for its value.

Checks compare a computed number against a threshold; the thresholds live here so that a check, the
design that must pass it, and the tests that assert it all use the same number. Entry-wise tests are
*scaled*: ``x >= -NONNEG_TOL * max(1, max|M|)`` (see :func:`scaled`).
"""

from __future__ import annotations

import numpy as np

NONNEG_TOL = 1e-9
"""Entry-wise nonnegativity of a computed matrix (A+BK1, A-K3C, K2, X, U), relative to its largest
entry. LP answers satisfy their constraints to LP_FEAS_TOL (1e-10); single-input gains are also
snapped onto their exact bounds, so designed closed loops are nonnegative to rounding (~1e-16).
Published gains miss by ~1e-2, so the verdicts are not sensitive to this choice."""

SCHUR_MARGIN = 1e-6
"""A matrix counts as Schur iff its spectral radius is < 1 - SCHUR_MARGIN. An LP solver accepts
constraints violated by ~1e-9, so a bisection could report 1 - 1e-9 for a pair whose true best
spectral radius is exactly 1 (the paper's followers 3, 4); the margin keeps that from passing."""

BISECT_TOL = 1e-7
"""Absolute width at which the bisection on the spectral-radius bound rho stops."""

LP_FEAS_TOL = 1e-10
"""HiGHS primal/dual feasibility tolerance (default 1e-7): tight, because the LP solutions become
gains whose closed loops are tested entry-wise."""

DESIGN_RHO_SLACK = 0.1
"""Designed closed loops aim at rho_target = rho_best + DESIGN_RHO_SLACK * (1 - rho_best): strictly
inside the feasible set (so the gain is not on the LP's degenerate boundary, where the scaling
vector d can blow up), and never slower than 10 % of the way from the best to 1."""

REGULATOR_TOL = 1e-9
"""Residual ||A X + B U - X A0||_F + ||C X - C0||_F, relative to max(1, ||data||), that counts as
solving the regulator equations."""

RANK_TOL = 1e-10
"""Relative singular-value threshold deciding whether the regulator equations have a unique solution."""

LYAP_TOL = 1e-9
"""Assumption 1: lambda_max(A0^T P0 A0 - P0) <= LYAP_TOL * max(1, ||P0||) counts as <= 0 (the leader
is marginally stable, so the maximum is exactly 0 for P0 = I in the paper's example)."""

COPOSITIVE_TOL = 1e-9
"""Farkas certificates (x_p >= 0, sum = 1, sum_p (M_p - I) x_p >= 0) are accepted with this slack."""

LMI_MARGIN = 1e-6
"""Algorithm 1 (paper-lmi): condition (b) counts as holding when lambda_max(A Q A^T - B B^T - Q) <=
-LMI_MARGIN, with max|B| = 1 and max diag(Q) = 1 (normalised), because cvxpy rejects strict
inequalities."""

LMI_QMAX = 1e4
"""Bound on the condition number of the diagonal Q in Algorithm 1 (I / LMI_QMAX <= Q <= I)."""

LMI_MAX_ITER = 60
"""Convex-concave iterations of Algorithm 1 before giving up."""

COPOSITIVE_MAX_DIM = 1500
"""The common-linear-copositive LP is attempted only up to this state dimension N n0 (it is
informational, and HiGHS loses accuracy on the badly scaled large instances: with mu ~ 1/N the
decrease per step is ~1e-4, so v spans several orders of magnitude)."""

EIGSH_MIN_N = 400
"""From this many followers on, lambda_min/max(H_p) come from scipy.sparse eigsh, not dense eigvalsh."""

EIG_REL_TOL = 1e-8
"""Relative accuracy of eigsh eigenvalues (tol argument)."""


def scaled(M: np.ndarray, tol: float = NONNEG_TOL) -> float:
    """The threshold ``-tol * max(1, max|M|)`` an entry of M must reach to count as nonnegative."""
    m = float(np.max(np.abs(M))) if np.size(M) else 0.0
    return -tol * max(1.0, m)


def is_nonneg(M: np.ndarray, tol: float = NONNEG_TOL) -> bool:
    """Entry-wise M >= 0 up to the scaled tolerance."""
    return bool(np.size(M) == 0 or float(np.min(M)) >= scaled(M, tol))


def spectral_radius(M: np.ndarray) -> float:
    """max |lambda_i(M)| of a square matrix (0 for an empty one)."""
    if M.size == 0:
        return 0.0
    return float(np.max(np.abs(np.linalg.eigvals(M))))
