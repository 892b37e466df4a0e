"""A block of steps -> what one output sends to Rerun (Rerun's public API only).

A ``Block`` holds consecutive steps as the record has them: sigma, x0 and every follower's rows in
the ``record.rows`` layout (``Shapes`` cuts them). An ``Encoder`` (one per output: it carries the
graph and event state from block to block) turns a block into chunks, ``rerun.chunk.Chunk.from_columns``
per entity, all of a block sent with one ``rr.send_chunks``:

- per step: x0, y0 = C0 x0, and per follower x, w, y, e = y - y0, ||x0 - w||, min_j x_j
  (``record.derived``: the numbers the run summary and the figures show), u and eta;
- at steps with an entry of x, w or eta below -POSITIVITY_TOL: a marker and an event line;
- the graph (the arcs of ``scenario.graphs[sigma]`` plus the leader arcs 0 -> i, and the nodes)
  at step 0 and at every step where sigma, the set of unused links or the absent followers change
  (one row per step, however many links changed): arcs not used left out and marked by a ✕ node
  beside them, absent followers' nodes grey (``faults.py``: the block's fault record,
  ``mark_link``); fault events in ``events``, and no rows of an absent follower.

Importing this module imports numpy only; rerun is imported when a block is sent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from poscon.coordinator.viz.blueprint import (ABSENT_COLOR, DROPPED_COLOR, LEADER, LEADER_COLOR, NEGATIVE_COLOR,
                                              TIMELINE, EntityPaths, dropped_id, follower_color, marker_position,
                                              node_positions)
from poscon.coordinator.viz.columns import edge_column, node_columns, scalar_column
from poscon.coordinator.viz.faults import NO_GRAPH, BlockFaults, FaultSteps, FaultTracker
from poscon.coordinator.viz.report import info_markdown
from poscon.shared.record import derived
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.rows import Shapes

if TYPE_CHECKING:
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario

__all__ = ["NO_GRAPH", "LINK_STATES", "Block", "RunView", "Encoder", "scalar_column", "negative_text"]

LINK_STATES = ("ok", "dropped")
NODE_RADIUS, MARK_RADIUS = 10.0, 4.0
"""Of an agent's node, and of the ✕ beside an unused arc."""
MAX_EVENT_LINES = 1000
"""Negative-entry text lines per output; beyond this only the markers continue."""
MAX_NEGATIVE_SHOWN = 4
"""Entries named in one negative-entry event line; the rest are counted."""

Warn = Callable[[str, str], None]
"""warn(key, message): logs a message once per key."""


class Block:
    """Steps first .. first+n-1 (at most ``cap``): written by the sink, then read-only."""

    __slots__ = ("first", "n", "sigma", "x0", "rows", "links", "faults", "notes")

    def __init__(self, cap: int, shapes: Shapes) -> None:
        self.first = 0
        self.n = 0
        self.sigma = np.empty(cap, dtype=np.int64)
        """Graph index of each step, ``NO_GRAPH`` for the final step T."""
        self.x0 = np.empty((cap, shapes.n0), dtype=np.float64)
        self.rows = {fid: np.empty((cap, shapes.row_width(fid)), dtype=np.float64) for fid in shapes.followers}
        self.links: list[tuple[int, int, int, str]] = []
        """(k, src, dst, state) from ``mark_link``, in call order."""
        self.faults: list[BlockFaults] = []
        """The fault record of the block's steps, as the ``log_block`` calls gave it."""
        self.notes: list[tuple[int, str, str]] = []
        """(k, kind, text) from ``fault_event``, in call order."""

    def fault_record(self) -> BlockFaults | None:
        """The block's fault rows in one ``BlockFaults`` (None: there are none)."""
        if not self.faults:
            return None
        if len(self.faults) == 1:
            return self.faults[0]
        return BlockFaults(*(np.concatenate(parts) for parts in zip(*self.faults)))

    @property
    def k(self) -> np.ndarray:
        return np.arange(self.first, self.first + self.n, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class RunView:
    """What every output shows of a run, computed from the scenario once."""

    sc: "Scenario"
    shapes: Shapes
    paths: EntityPaths
    C0: np.ndarray
    arcs: tuple[tuple[tuple[int, int], ...], ...]
    """Per graph index: every arc in use, (sender, receiver), leader arcs (0, i) included."""
    graph_names: tuple[str, ...]
    info_markdown: str

    @staticmethod
    def of(sc: "Scenario", design: "Design | None", meta: dict[str, Any]) -> "RunView":
        return RunView(
            sc=sc, shapes=Shapes.of(sc), paths=EntityPaths.for_ids(sc.ids),
            C0=np.asarray(sc.leader.C, dtype=float),
            arcs=tuple(g.links for g in sc.graphs),
            graph_names=tuple(g.name for g in sc.graphs), info_markdown=info_markdown(sc, design, meta))


def negative_text(k: int, fid: int, parts: Sequence[tuple[str, np.ndarray]], r: int) -> str:
    """The event line of row r: which entries of x, w, eta are negative, the first few by value."""
    bad = []
    for name, a in parts:
        for j in np.flatnonzero(a[r] < -POSITIVITY_TOL):
            bad.append(f"{name}{fid}[{j + 1}] = {a[r, j]:.3e}")
    more = f" (+{len(bad) - MAX_NEGATIVE_SHOWN} more)" if len(bad) > MAX_NEGATIVE_SHOWN else ""
    return f"step {k}: follower {fid}: negative entries " + ", ".join(bad[:MAX_NEGATIVE_SHOWN]) + more


def _idx(name: str, j: int, q: int) -> str:
    return name if q == 1 else f"{name}[{j + 1}]"


class Encoder:
    """What one output sends: the static entities once, then every block in step order."""

    def __init__(self, view: RunView, warn: Warn) -> None:
        self.view = view
        self._warn = warn
        self._faults = FaultTracker(view.arcs, view.sc.ids)
        ix = self._faults.index
        pos = node_positions(view.sc.ids)
        self._mark_ids = np.array([dropped_id(j, i) for j, i in ix.links], dtype=object)
        self._mark_xy = np.array([marker_position(pos, str(j), str(i)) for j, i in ix.links]).reshape(-1, 2)
        ids = [LEADER] + [str(i) for i in ix.ids]
        self._nodes = (np.array(ids, dtype=object), np.array(["leader"] + ids[1:], dtype=object),
                       np.array([pos[n] for n in ids]).reshape(-1, 2),
                       np.array([LEADER_COLOR] + [follower_color(j) for j in range(len(ix.ids))]).reshape(-1, 3))
        """(ids, labels, positions, colors) of the leader's and the followers' nodes (followers in
        ``ix.ids`` order, after the leader)."""
        self._sigma_last: int | None = None
        """sigma of the last step received (for change detection across blocks)."""
        self._shown: tuple[int, np.ndarray, np.ndarray] | None = None
        """(sigma, unused arcs, absent followers) of the graph row last drawn."""
        self._negative_lines = 0

    def restart(self) -> None:
        """The output attached late: draw the current graph at the first step it receives."""
        self._sigma_last = None
        self._shown = None

    def skip(self, b: Block) -> None:
        """A block the output does not receive: keep its fault state for the blocks that follow."""
        self._faults.block(b.first, b.sigma[:b.n], b.fault_record(), b.links)

    def send_static(self, rec: Any) -> None:
        """run/info, the series' names and colours, the graph's nodes."""
        import rerun as rr

        v, p, sc = self.view, self.view.paths, self.view.sc
        rec.log(p.info, rr.TextDocument(v.info_markdown, media_type="text/markdown"), static=True)
        n0, q = sc.leader.n, sc.leader.q
        rec.log(p.x0, rr.SeriesLines(names=[f"x0[{j + 1}]" for j in range(n0)]), static=True)
        rec.log(p.y0, rr.SeriesLines(names=[_idx("y0", j, q) for j in range(q)],
                                     colors=[LEADER_COLOR] * q, widths=[1.5] * q), static=True)
        for j, f in enumerate(sc.followers):
            fp, c, i = p.followers[f.id], follower_color(j), f.id
            rec.log(fp.x, rr.SeriesLines(names=[f"x{i}[{a + 1}]" for a in range(f.n)]), static=True)
            rec.log(fp.w, rr.SeriesLines(names=[f"w{i}[{a + 1}]" for a in range(n0)]), static=True)
            rec.log(fp.y, rr.SeriesLines(names=[_idx(f"y{i}", a, q) for a in range(q)], colors=[c] * q),
                    static=True)
            rec.log(fp.e, rr.SeriesLines(names=[_idx(f"e{i}", a, q) for a in range(q)], colors=[c] * q),
                    static=True)
            rec.log(fp.observer_error, rr.SeriesLines(names=[f"‖w̃{i}‖"], colors=[c]), static=True)
            rec.log(fp.min_x, rr.SeriesLines(names=[f"min x{i}"], colors=[c]), static=True)
            rec.log(fp.negative, rr.SeriesPoints(names=[f"negative entry, follower {i}"],
                                                 colors=[NEGATIVE_COLOR], markers=["cross"],
                                                 marker_sizes=[6.0]), static=True)
            rec.log(fp.u, rr.SeriesLines(names=[f"u{i}[{a + 1}]" for a in range(f.m)]), static=True)
            if sc.controller == "output":
                rec.log(fp.eta, rr.SeriesLines(names=[f"η{i}[{a + 1}]" for a in range(f.n)]), static=True)
        # the nodes go with every graph row (``_graph_rows``), marks included: one entity, since
        # the graph view draws each entity as a graph of its own, in a box of its own
        rec.log(p.graph, rr.GraphNodes.from_fields(show_labels=True), static=True)
        rec.log(p.graph, rr.GraphEdges.from_fields(graph_type="directed"), static=True)

    def send_block(self, rec: Any, b: Block) -> None:
        """Every entity of one block, in one ``rr.send_chunks`` call."""
        import rerun as rr

        chunks: list[Any] = []
        events: list[tuple[int, str, str, bool]] = []  # (k, level, text, is a negative-entry line)
        fs = self._faults.block(b.first, b.sigma[:b.n], b.fault_record(), b.links)
        if b.n:
            self._scalars(b, fs, chunks, events)
        self._graph_changes(b, fs, chunks, events)
        events += [(k, level, text, False) for k, level, text in fs.events]
        for k, kind, text in b.notes:
            line = self._faults.line(k, kind, f"step {k}: {text}")
            if line is not None:
                events.append((*line, False))
        if events:
            self._events(events, chunks)
        if chunks:
            rr.send_chunks(chunks, recording=rec)

    def _scalars(self, b: Block, fs: FaultSteps, chunks: list[Any],
                 events: list[tuple[int, str, str, bool]]) -> None:
        import rerun as rr
        from rerun.chunk import Chunk

        n, v, p = b.n, self.view, self.view.paths
        k = b.k
        every_step = [rr.TimeColumn(TIMELINE, sequence=k)]

        def add(path: str, values: np.ndarray, rows: np.ndarray | None = None) -> None:
            if rows is None:
                chunks.append(Chunk.from_columns(path, every_step, [scalar_column(values)]))
            elif rows.size:
                chunks.append(Chunk.from_columns(path, [rr.TimeColumn(TIMELINE, sequence=k[rows])],
                                                 [scalar_column(values[rows])]))

        x0 = b.x0[:n]
        y0 = derived.leader_output(v.C0, x0)
        add(p.x0, x0)
        add(p.y0, y0)
        for fid in v.sc.ids:
            fp = p.followers[fid]
            hidden = fs.hidden.get(fid)
            # an absent follower's held rows are not logged: its lines break there (a Clear below)
            shown = None if hidden is None else np.flatnonzero(~hidden)
            w, x, eta, y, u = v.shapes.split(fid, b.rows[fid][:n])
            for path, values in ((fp.x, x), (fp.w, w), (fp.y, y), (fp.e, derived.tracking_error(y, y0)),
                                 (fp.observer_error, derived.observer_error(x0, w)[:, None]),
                                 (fp.min_x, derived.min_entry(x)[:, None])):
                add(path, values, shown)
            add(fp.u, u, _finite_rows(u, hidden))  # u has no value at step T (NaN in the record)
            parts = [("x", x), ("w", w)]
            if eta is not None:
                add(fp.eta, eta, _finite_rows(eta, hidden))
                parts.append(("η", np.where(np.isfinite(eta), eta, 0.0)))
            lows = derived.min_entry(np.concatenate([a for _, a in parts], axis=1))
            neg = np.flatnonzero((lows < -POSITIVITY_TOL) if hidden is None else (lows < -POSITIVITY_TOL) & ~hidden)
            if neg.size:
                add(fp.negative, lows[:, None], neg)
                for r in neg:
                    events.append((int(k[r]), "WARN", negative_text(int(k[r]), fid, parts, r), True))
        for fid, steps in fs.clears.items():
            chunks.append(Chunk.from_columns(p.followers[fid].root, [rr.TimeColumn(TIMELINE, sequence=steps)],
                                             rr.Clear.columns(is_recursive=[True] * len(steps))))

    def _graph_changes(self, b: Block, fs: FaultSteps, chunks: list[Any],
                       events: list[tuple[int, str, str, bool]]) -> None:
        """A graph row at every step where sigma, the unused arcs or the absent followers change
        (one per step, however many links changed), and an event line at every switch."""
        v, ix = self.view, self._faults.index
        sg, ks = b.sigma[:b.n], b.k
        valid = sg != NO_GRAPH
        bad = valid & ((sg < 0) | (sg >= len(v.arcs)))
        if bad.any():
            self._warn("sigma", f"graph index {int(sg[bad][0])} at step {int(ks[bad][0])} is not one "
                                f"of the scenario's {len(v.arcs)} graphs; such steps are not drawn")
            valid &= ~bad
        at = np.flatnonzero(valid)
        if not at.size:
            return
        p = sg[at]
        prev = np.empty_like(p)
        prev[0] = -2 if self._sigma_last is None else self._sigma_last
        prev[1:] = p[:-1]
        switch = p != prev
        for r in np.flatnonzero(switch).tolist():
            kk, cur = int(ks[at[r]]), int(p[r])
            events.append((kk, "INFO", f"step {kk}: graph {v.graph_names[cur]} (σ = {cur})", False))
        self._sigma_last = int(p[-1])
        unused = (np.zeros((len(at), len(ix.links)), dtype=bool) if fs.unused is None else fs.unused[at])
        absent = (np.zeros((len(at), len(ix.ids)), dtype=bool) if fs.absent is None else fs.absent[at])
        _, last_unused, last_absent = self._shown or (None, unused[0], absent[0])
        change = switch | (unused != np.concatenate([last_unused[None], unused[:-1]])).any(1)
        change |= (absent != np.concatenate([last_absent[None], absent[:-1]])).any(1)
        change[0] |= self._shown is None
        self._shown = (int(p[-1]), unused[-1].copy(), absent[-1].copy())
        rows = np.flatnonzero(change)
        if rows.size:
            self._graph_rows(ks[at[rows]], p[rows], unused[rows], absent[rows], chunks)

    def _graph_rows(self, steps: np.ndarray, p: np.ndarray, unused: np.ndarray, absent: np.ndarray,
                    chunks: list[Any]) -> None:
        import rerun as rr
        from rerun.chunk import Chunk

        ix, paths = self._faults.index, self.view.paths
        live = ix.in_use[p] & ~unused
        _, u = np.nonzero(live)
        marked = unused & ~ix.touching(absent)
        chunks.append(Chunk.from_columns(paths.graph, [rr.TimeColumn(TIMELINE, sequence=steps)],
                                         [edge_column(ix.first[u], ix.second[u], live.sum(1)),
                                          *node_columns(*self._node_rows(marked, absent))]))

    def _node_rows(self, marked: np.ndarray, absent: np.ndarray) -> tuple[np.ndarray, ...]:
        """The node rows of graph rows with ``marked`` (R, U) arcs unused and ``absent`` (R, N)
        followers: the leader and every follower (an absent one grey, "i absent"), then a red ✕
        beside each unused arc (node id "j→i"), as ``node_columns`` takes them."""
        ids, labels, xy, colors = self._nodes
        R, B = len(marked), len(ids)
        row_labels, row_colors = np.tile(labels, (R, 1)), np.tile(colors[None], (R, 1, 1))
        ar, ai = np.nonzero(absent)
        row_labels[ar, ai + 1] = [f"{ids[i + 1]} absent" for i in ai.tolist()]
        row_colors[ar, ai + 1] = ABSENT_COLOR
        mr, mu = np.nonzero(marked)  # sorted by row
        n_marks = marked.sum(1)
        before = np.cumsum(n_marks) - n_marks  # marks in the rows before row r
        at = np.arange(R) * B + before  # where row r starts: its B nodes, then its marks
        where_nodes = (at[:, None] + np.arange(B)[None]).reshape(-1)
        where_marks = at[mr] + B + (np.arange(len(mr)) - before[mr])
        M = R * B + len(mr)
        out_ids, out_labels = np.empty(M, dtype=object), np.empty(M, dtype=object)
        out_xy, out_colors, out_radii = np.empty((M, 2)), np.empty((M, 3), dtype=np.int64), np.empty(M)
        out_ids[where_nodes], out_labels[where_nodes] = np.tile(ids, R), row_labels.reshape(-1)
        out_xy[where_nodes], out_colors[where_nodes], out_radii[where_nodes] = np.tile(xy, (R, 1)), \
            row_colors.reshape(-1, 3), NODE_RADIUS
        out_ids[where_marks], out_labels[where_marks] = self._mark_ids[mu], "✕"
        out_xy[where_marks], out_colors[where_marks], out_radii[where_marks] = self._mark_xy[mu], DROPPED_COLOR, \
            MARK_RADIUS
        return out_ids, out_labels, out_xy, out_colors, out_radii, B + n_marks

    def _events(self, events: list[tuple[int, str, str, bool]], chunks: list[Any]) -> None:
        import rerun as rr
        from rerun.chunk import Chunk

        events.sort(key=lambda e: e[0])
        keep: list[tuple[int, str, str]] = []
        for k, level, text, negative in events:
            if negative:
                self._negative_lines += 1
                if self._negative_lines > MAX_EVENT_LINES:
                    if self._negative_lines == MAX_EVENT_LINES + 1:
                        keep.append((k, "WARN", f"step {k}: more than {MAX_EVENT_LINES} negative-entry "
                                                "events; further ones are only marked in the positivity plot"))
                    continue
            keep.append((k, level, text))
        if keep:
            chunks.append(Chunk.from_columns(
                self.view.paths.events, [rr.TimeColumn(TIMELINE, sequence=[e[0] for e in keep])],
                rr.TextLog.columns(text=[e[2] for e in keep], level=[e[1] for e in keep])))


def _finite_rows(values: np.ndarray, hidden: np.ndarray | None) -> np.ndarray | None:
    """Rows with values (u and eta have none at step T) and not hidden; None: every row."""
    ok = np.isfinite(values).all(axis=1)
    if hidden is not None:
        ok &= ~hidden
    return None if ok.all() else np.flatnonzero(ok)
