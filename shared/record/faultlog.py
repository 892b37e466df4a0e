"""Merging fault record rows that arrive in pieces: a run's faults found as it goes, and the
per-chunk pieces of a streamed record (``record.stream``) put back together.

Rows are the record form of ``model.fault_realization`` (int64)::

    drops   (D, 3) [k, j, i]         sorted by (k, j, i), unique
    absent  (A, 3) [i, start, stop]  sorted by (i, start), disjoint and not touching

Merging is a union: a drop given twice is one drop; absences of one follower that overlap or
touch are one absence. An absence is extended by adding a row that touches it; it is never
shortened. ``stop`` may exceed the run's T (an absence still open): ``clip_absent`` cuts it.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

EMPTY3 = np.zeros((0, 3), dtype=np.int64)


def rows3(a: Iterable | np.ndarray | None) -> np.ndarray:
    """``a`` as (R, 3) int64 rows (None: none). Raises ValueError for another shape."""
    if a is None:
        return EMPTY3
    out = np.asarray(a)
    if out.size == 0:
        return EMPTY3
    if out.ndim != 2 or out.shape[1] != 3 or out.dtype.kind not in "iu":
        raise ValueError(f"expected integer rows of 3 columns, found {out.dtype} {out.shape}")
    return out.astype(np.int64)


def merge_drops(*parts: np.ndarray) -> np.ndarray:
    """The union of drop rows [k, j, i], sorted by (k, j, i), unique."""
    rows = np.concatenate([rows3(p) for p in parts] + [EMPTY3])
    if len(rows) < 2:
        return rows.copy()
    rows = rows[np.lexsort((rows[:, 2], rows[:, 1], rows[:, 0]))]
    keep = np.append(True, (rows[1:] != rows[:-1]).any(axis=1))
    return rows[keep]


def merge_absent(*parts: np.ndarray) -> np.ndarray:
    """The union of absence rows [i, start, stop]: sorted by (i, start), one row per follower and
    stretch of steps (rows that overlap or touch are merged)."""
    rows = np.concatenate([rows3(p) for p in parts] + [EMPTY3])
    rows = rows[rows[:, 1] < rows[:, 2]]
    if len(rows) < 2:
        return rows.copy()
    rows = rows[np.lexsort((rows[:, 1], rows[:, 0]))]
    merged: list[list[int]] = []
    for i, start, stop in rows.tolist():
        if merged and merged[-1][0] == i and start <= merged[-1][2]:
            merged[-1][2] = max(merged[-1][2], stop)
        else:
            merged.append([i, start, stop])
    return np.array(merged, dtype=np.int64).reshape(-1, 3)


def clip_absent(absent: np.ndarray, first: int, stop: int) -> np.ndarray:
    """The parts of absences inside steps [first, stop) (empty parts left out)."""
    a = rows3(absent)
    out = np.column_stack([a[:, 0], np.maximum(a[:, 1], first), np.minimum(a[:, 2], stop)]) if len(a) else EMPTY3
    return out[out[:, 1] < out[:, 2]].astype(np.int64)


def steps_in(rows: np.ndarray, first: int, stop: int) -> np.ndarray:
    """Rows [k, ...] sorted by k with first <= k < stop."""
    k = rows[:, 0]
    return rows[np.searchsorted(k, first):np.searchsorted(k, stop)]
