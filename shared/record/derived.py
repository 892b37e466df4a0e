"""Quantities derived from a run's recorded signals, computed in one place.

Every consumer (run records and their summary, figures, the Rerun view) takes them from here, so a
figure, a summary and a viewer always show the same numbers. Shapes: a leading step axis T (or none).

    y0(k)   = C0 x0(k)                      leader output
    e_i(k)  = y_i(k) - y0(k)                tracking error
    ||w~_i(k)|| = ||x0(k) - w_i(k)||_2      observer error
    min_j x_ij(k)                           smallest state entry (positivity at a glance)
"""

from __future__ import annotations

import numpy as np

POSITIVITY_TOL = 1e-10
"""An entry counts as negative below -POSITIVITY_TOL (absolute): rounding of exact zeros is not a sign change."""


def leader_output(C0: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """y0 = C0 x0: C0 (q, n0), x0 (..., n0) -> (..., q). ``np.matvec``, as the agents' laws: no BLAS
    call, so no BLAS worker threads woken next to a running run."""
    return np.matvec(C0, x0)


def tracking_error(y: np.ndarray, y0: np.ndarray) -> np.ndarray:
    """e = y - y0 (same shapes)."""
    return y - y0


def observer_error(x0: np.ndarray, w: np.ndarray) -> np.ndarray:
    """||x0 - w||_2 over the last axis: (..., n0) -> (...)."""
    return np.linalg.norm(x0 - w, axis=-1)


def min_entry(x: np.ndarray) -> np.ndarray:
    """min over the last axis: (..., n) -> (...)."""
    return x.min(axis=-1)
