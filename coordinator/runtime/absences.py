"""Who is away at which steps, and what they are held at: the clock's book of absences.

A follower is absent from a run for a span of steps [a, b): a planned crash (it files its row of
step a, its held state, and is *excused* -- not waited for -- from a + 1), or a loss under
``--on-agent-loss continue`` (the clock computes its held state, ``held.held_row``, and excuses it
from a; b = T until it rejoins). While absent its record rows are its held row with u = NaN, the
simulator's model; no step >= b is granted before it has rejoined. The clock (``clock.Clock``)
owns one ``Absences`` and calls it under its lock; this module opens nothing and sends nothing.
"""

from __future__ import annotations

import numpy as np

from poscon.shared.record.rows import Shapes
from poscon.shared.wire.keys import LEADER_ID


class Absences:
    """The spans of every absence of a run, the held rows, and who waits to rejoin."""

    def __init__(self, shapes: Shapes, T: int, ring: int, planned: np.ndarray | None, agents: tuple[int, ...],
                 keep_recent: bool) -> None:
        """``planned``: the realization's absence rows [i, start, stop] (crashes), or None.
        ``keep_recent``: keep each agent's last ``ring`` rows (x0 for the leader), what a lost
        follower's held state is computed from (``--on-agent-loss continue``)."""
        self.shapes, self.T, self.ring = shapes, T, ring
        self.spans: list[list[int]] = [] if planned is None else [[i, a, b, 0, a + 1] for i, a, b in planned.tolist()]
        """[i, a, b, rejoined, excused from] per absence of follower i, from a to b (b = T: for good)."""
        self.held: dict[int, np.ndarray] = {}
        """follower -> its record row at its absence's first step, as sent (what it resumes from)."""
        self.held_nan: dict[int, np.ndarray] = {}
        """The same with u = NaN: its record row at every step it is absent."""
        self.rejoin_ready: set[int] = set()
        """Followers whose rejoin Ready is in and who have not been told where to resume yet."""
        self.gone: set[int] = set()
        """Followers declared lost and not back (``Grant.gone``)."""
        self.declared: set[int] = set()
        """Followers ever declared lost: their absences go into the record as they pass."""
        self.lost_seen: dict[tuple[int, int], set[int]] = {}
        """(k, follower) -> the in-neighbours it reported lost at step k (recent steps only)."""
        self.recent: dict[int, np.ndarray] | None = None
        if keep_recent:
            self.recent = {a: np.zeros((ring, shapes.n0 if a == LEADER_ID else shapes.row_width(a))) for a in agents}

    def __bool__(self) -> bool:
        return bool(self.spans)

    # -- who is away ---------------------------------------------------------------------------

    def excused_ids(self, k: int) -> list[int]:
        """The followers not waited for at step k (b = T: to the end, step T included)."""
        T = self.T
        return [i for i, _, b, _, ex in self.spans if ex <= k < (b if b < T else T + 1)]

    def excused(self, k: int) -> int:
        return len(self.excused_ids(k)) if self.spans else 0

    def away(self, a: int, last_complete: int) -> bool:
        """Whether follower a is in an absence that has not ended: its token may go."""
        return any(i == a and last_complete < b and not back for i, _, b, back, _ in self.spans)

    def cap(self, upto: int) -> int:
        """upto, or less: no step at which a crashed follower resumes before it has rejoined."""
        for _, _, b, back, _ in self.spans:
            if not back and b < self.T:
                upto = min(upto, b - 1)
        return upto

    def overdue(self, step: int) -> list[int]:
        """The followers due back at ``step`` and not back."""
        return [i for i, _, b, back, _ in self.spans if not back and b == step]

    # -- rows ----------------------------------------------------------------------------------

    def hold(self, fid: int, first: int, rows: np.ndarray) -> tuple[np.ndarray, bool]:
        """Follower fid's rows of steps first.., with u = NaN in the row of an absence's first step
        (kept as its held row); and whether a held row was taken."""
        took = False
        for i, a, _, _, ex in self.spans:
            if i == fid and ex > a and first <= a < first + len(rows):
                row = rows[a - first]
                self._held(fid, row.copy())
                rows = rows.copy()
                rows[a - first] = self.held_nan[fid]
                took = True
        return rows, took

    def _held(self, fid: int, row: np.ndarray) -> None:
        self.held[fid] = row
        nan = row.copy()
        nan[self.shapes.row_slices(fid).u] = np.nan
        self.held_nan[fid] = nan

    def remember(self, a: int, first: int, rows: np.ndarray, kept: list[int]) -> None:
        """Rows ``kept`` (positions in ``rows``) of agent a, for a held state later."""
        if self.recent is not None:
            for n in kept:
                self.recent[a][(first + n) % self.ring] = rows[n]

    def remember_losses(self, fid: int, rows: list[tuple[int, int, int]]) -> None:
        if self.recent is not None:
            for k, j, _ in rows:
                self.lost_seen.setdefault((k, fid), set()).add(j)

    def forget_losses(self, k: int) -> None:
        """Let go of the losses of steps long complete (called as steps complete)."""
        if self.lost_seen and k % self.ring == 0:
            for key in [key for key in self.lost_seen if key[0] < k - self.ring]:
                del self.lost_seen[key]

    # -- losses and rejoins --------------------------------------------------------------------

    def inputs_of_step(self, i: int, k: int, used: list[int]) -> tuple[np.ndarray, list[np.ndarray]]:
        """Follower i's row of step k and the w(k) (x0(k)) of the in-neighbours ``used``."""
        r = k % self.ring
        w = {j: self.shapes.row_slices(j).w for j in used if j != LEADER_ID}
        return self.recent[i][r], [self.recent[j][r] if j == LEADER_ID else self.recent[j][r][w[j]] for j in used]

    def declare_lost(self, i: int, s: int, row: np.ndarray) -> None:
        """Follower i is absent from step s on, held at ``row`` (its row of step s)."""
        self._held(i, row)
        self.spans.append([i, s, self.T, 0, s])
        self.gone.add(i)
        self.declared.add(i)

    def rejoin(self, a: int, last_complete: int, upto: int) -> tuple[int, bool] | None:
        """Where follower a, rejoining, resumes: (step, whether it had been declared lost); None
        while it cannot yet (its held row not in). A lost follower comes back after what was
        granted without it. Marks the span done."""
        for span in self.spans:
            i, start, b, back, ex = span
            if i != a or back:
                continue
            lost = ex == start and b == self.T
            if lost:
                b = upto + 1
            # nothing changes until it can rejoin: a call that returns None leaves the span as it
            # was (it used to move the span's end, and ``cap`` then held every later grant back)
            if b < self.T and last_complete >= start and a in self.held:
                span[2], span[3] = b, 1
                if lost:
                    self.gone.discard(a)
                self.rejoin_ready.discard(a)
                return b, lost
        return None
