"""The one record row layout: where w, x, eta, y, u of a follower's step sit in a row of floats.

A follower files one row per step, ``[w (n0) | x (n_i) | eta (n_i), output feedback only | y (q) |
u (m_i)]``, and sends rows in ``RecordBlock``s; the codec checks a row's width, the recorder stores
rows as they arrive, the Rerun sink reads them, and a ``Trajectory`` is cut out of them. All of them
take the layout from here (``Shapes``), so there is one order, written once.

u is the input applied from step k to k+1, so the row of the final step T holds no input: its u
entries are NaN in a record (``NO_INPUT``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

NO_INPUT = float("nan")
"""The u entries of the row of step T, which has no input."""


class RowParts(NamedTuple):
    """Slices (or arrays cut with them) of one follower's row: eta is None under state feedback."""

    w: Any
    x: Any
    eta: Any
    y: Any
    u: Any


@dataclass(frozen=True)
class Shapes:
    """The exact vector lengths of one run, from the scenario, and the row layout they imply."""

    n0: int
    q: int
    output_feedback: bool
    followers: dict[int, tuple[int, int]]
    """id -> (n_i, m_i)."""

    def row_width(self, fid: int) -> int:
        """Entries of one row of follower ``fid``: n0 + n (+ n) + q + m."""
        n, m = self.followers[fid]
        return self.n0 + n * (2 if self.output_feedback else 1) + self.q + m

    def row_slices(self, fid: int) -> RowParts:
        """Where w, x, eta (None under state feedback), y, u sit in a row of follower ``fid``."""
        n, m = self.followers[fid]
        o = self.n0
        w, x = slice(0, o), slice(o, o + n)
        o += n
        eta = None
        if self.output_feedback:
            eta = slice(o, o + n)
            o += n
        y = slice(o, o + self.q)
        o += self.q
        return RowParts(w, x, eta, y, slice(o, o + m))

    def row_parts(self, w: np.ndarray, x: np.ndarray, eta: np.ndarray | None, y: np.ndarray,
                  u: np.ndarray) -> tuple[np.ndarray, ...]:
        """The pieces of a row in layout order, for one ``np.concatenate(..., axis=-1)``."""
        return (w, x, eta, y, u) if self.output_feedback else (w, x, y, u)

    def split(self, fid: int, rows: np.ndarray) -> RowParts:
        """Views of (S, width) rows as (S, n0) w, (S, n) x, eta or None, (S, q) y, (S, m) u."""
        s = self.row_slices(fid)
        return RowParts(rows[:, s.w], rows[:, s.x], None if s.eta is None else rows[:, s.eta],
                        rows[:, s.y], rows[:, s.u])

    @staticmethod
    def of(sc: Any) -> "Shapes":
        """From a ``model.scenario.Scenario``."""
        return Shapes(n0=sc.leader.n, q=sc.leader.q, output_feedback=sc.controller == "output",
                      followers={f.id: (f.n, f.m) for f in sc.followers})
