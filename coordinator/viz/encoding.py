"""A block of steps -> what one output sends to Rerun (Rerun's public API only).

A ``Block`` holds consecutive steps as the record has them: sigma, x0 and every follower's rows in
the ``record.rows`` layout (``Shapes`` cuts them). An ``Encoder`` (one per output: it carries the
graph and event state from block to block) turns a block into chunks, ``rerun.chunk.Chunk.from_columns``
per entity, all of a block sent with one ``rr.send_chunks``:

- per step: x0, y0 = C0 x0, and per follower x, w, y, e = y - y0, ||x0 - w||, min_j x_j
  (``record.derived``: the numbers the run summary and the figures show), u and eta;
- at steps with an entry of x, w or eta below -POSITIVITY_TOL: a marker and an event line;
- the graph (the arcs of ``scenario.graphs[sigma]`` plus the leader arcs 0 -> i) at step 0 and
  whenever sigma or a link's state (``mark_link``) changes, the dropped arcs in ``graph/dropped``.

Importing this module imports numpy only; rerun is imported when a block is sent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from poscon.coordinator.viz.blueprint import (DROPPED_COLOR, LEADER, LEADER_COLOR, NEGATIVE_COLOR, TIMELINE,
                                              EntityPaths, follower_color, node_positions)
from poscon.coordinator.viz.report import info_markdown
from poscon.shared.record import derived
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.rows import Shapes

if TYPE_CHECKING:
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario

NO_GRAPH = -1
"""sigma of the final step T in ``log_block``: no graph is used there (nor drawn)."""
LINK_STATES = ("ok", "dropped")
MAX_EVENT_LINES = 1000
"""Negative-entry text lines per output; beyond this only the markers continue."""
MAX_NEGATIVE_SHOWN = 4
"""Entries named in one negative-entry event line; the rest are counted."""

Warn = Callable[[str, str], None]
"""warn(key, message): logs a message once per key."""


class Block:
    """Steps first .. first+n-1 (at most ``cap``): written by the sink, then read-only."""

    __slots__ = ("first", "n", "sigma", "x0", "rows", "links")

    def __init__(self, cap: int, shapes: Shapes) -> None:
        self.first = 0
        self.n = 0
        self.sigma = np.empty(cap, dtype=np.int64)
        """Graph index of each step, ``NO_GRAPH`` for the final step T."""
        self.x0 = np.empty((cap, shapes.n0), dtype=np.float64)
        self.rows = {fid: np.empty((cap, shapes.row_width(fid)), dtype=np.float64) for fid in shapes.followers}
        self.links: list[tuple[int, int, int, str]] = []
        """(k, src, dst, state) from ``mark_link``, in call order."""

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
            arcs=tuple(tuple(sorted(set(g.arcs) | {(0, i) for i in g.leader})) for g in sc.graphs),
            graph_names=tuple(g.name for g in sc.graphs), info_markdown=info_markdown(sc, design, meta))


def scalar_column(values: np.ndarray) -> Any:
    """(n, d) values as a ``Scalars`` column of n rows of d entries: the column
    ``rr.Scalars.columns(scalars=values)`` builds (a test checks they are equal), without the
    archetype's per-call validation, which costs more than the data at a run's block sizes."""
    import rerun as rr

    n, d = values.shape
    flat = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    return rr.ComponentColumn(rr.Scalars.descriptor_scalars(), rr.components.ScalarBatch(flat),
                              offsets=np.arange(0, n * d + 1, d, dtype=np.int32))


class EdgeColumns:
    """Graph rows as a ``GraphEdges`` column: the column ``rr.GraphEdges.columns(edges=...)
    .partition(...)`` builds (a test checks they are equal), with each distinct row converted
    once: a run shows the same few graphs over and over."""

    MAX_CACHED = 64
    """Distinct rows kept: a run shows a few graphs, but every new set of dropped links makes a new
    row, and the cache must not grow with a long run's faults."""

    def __init__(self) -> None:
        self._arrays: dict[tuple[tuple[str, str], ...], Any] = {}

    def column(self, rows: Sequence[tuple[tuple[str, str], ...]]) -> Any:
        import pyarrow as pa
        import rerun as rr

        arrays = []
        for row in rows:
            a = self._arrays.get(row)
            if a is None:
                if len(self._arrays) >= self.MAX_CACHED:
                    self._arrays.clear()
                a = self._arrays[row] = rr.components.GraphEdgeBatch(list(row)).as_arrow_array()
            arrays.append(a)
        batch = rr.components.GraphEdgeBatch(pa.concat_arrays(arrays))
        return rr.ComponentColumn(rr.GraphEdges.descriptor_edges(), batch, lengths=[len(r) for r in rows])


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
        self._edges = EdgeColumns()
        self._sigma_last: int | None = None
        """sigma of the last step received (for change detection across blocks)."""
        self._sigma_shown: int | None = None
        """sigma of the graph last drawn (link events redraw it)."""
        self._dropped: set[tuple[int, int]] = set()
        self._had_dropped = False
        self._negative_lines = 0

    def restart(self) -> None:
        """The output attached late: draw the current graph at the first step it receives."""
        self._sigma_last = None

    def skip(self, b: Block) -> None:
        """A block the output does not receive: keep its link states for the blocks that follow."""
        for (_, src, dst, state) in b.links:
            (self._dropped.add if state == "dropped" else self._dropped.discard)((src, dst))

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
        ids = [LEADER] + [str(i) for i in sc.ids]
        pos = node_positions(sc.ids)
        rec.log(p.graph, rr.GraphNodes(
            node_ids=ids, labels=["leader"] + [str(i) for i in sc.ids],
            colors=[LEADER_COLOR] + [follower_color(j) for j in range(sc.N)],
            positions=[pos[n] for n in ids], radii=[10.0] * len(ids)), static=True)
        rec.log(p.graph, rr.GraphEdges.from_fields(graph_type="directed"), static=True)
        rec.log(p.dropped, rr.GraphEdges.from_fields(graph_type="directed"), static=True)
        rec.log(p.dropped, rr.GraphNodes.from_fields(show_labels=False), static=True)

    def send_block(self, rec: Any, b: Block) -> None:
        """Every entity of one block, in one ``rr.send_chunks`` call."""
        import rerun as rr

        chunks: list[Any] = []
        events: list[tuple[int, str, str, bool]] = []  # (k, level, text, is a negative-entry line)
        if b.n:
            self._scalars(b, chunks, events)
        self._graph_changes(b, chunks, events)
        if events:
            self._events(events, chunks)
        if chunks:
            rr.send_chunks(chunks, recording=rec)

    def _scalars(self, b: Block, chunks: list[Any], events: list[tuple[int, str, str, bool]]) -> None:
        import rerun as rr
        from rerun.chunk import Chunk

        n, v, p = b.n, self.view, self.view.paths
        k = b.k
        every_step = [rr.TimeColumn(TIMELINE, sequence=k)]

        def add(path: str, values: np.ndarray, rows: np.ndarray | None = None) -> None:
            if rows is None:
                chunks.append(Chunk.from_columns(path, every_step, [scalar_column(values)]))
            else:
                chunks.append(Chunk.from_columns(path, [rr.TimeColumn(TIMELINE, sequence=k[rows])],
                                                 [scalar_column(values[rows])]))

        def add_finite(path: str, values: np.ndarray) -> None:
            """u has no value at step T (NaN in the record): only the steps with values."""
            ok = np.isfinite(values).all(axis=1)
            if ok.all():
                add(path, values)
            elif ok.any():
                add(path, values, np.flatnonzero(ok))

        x0 = b.x0[:n]
        y0 = derived.leader_output(v.C0, x0)
        add(p.x0, x0)
        add(p.y0, y0)
        for fid in v.sc.ids:
            fp = p.followers[fid]
            w, x, eta, y, u = v.shapes.split(fid, b.rows[fid][:n])
            add(fp.x, x)
            add(fp.w, w)
            add(fp.y, y)
            add(fp.e, derived.tracking_error(y, y0))
            add(fp.observer_error, derived.observer_error(x0, w)[:, None])
            add(fp.min_x, derived.min_entry(x)[:, None])
            add_finite(fp.u, u)
            parts = [("x", x), ("w", w)]
            if eta is not None:
                add_finite(fp.eta, eta)
                parts.append(("η", np.where(np.isfinite(eta), eta, 0.0)))
            lows = derived.min_entry(np.concatenate([a for _, a in parts], axis=1))
            neg = np.flatnonzero(lows < -POSITIVITY_TOL)
            if neg.size:
                add(fp.negative, lows[:, None], neg)
                for r in neg:
                    events.append((int(k[r]), "WARN", negative_text(int(k[r]), fid, parts, r), True))

    def _graph_changes(self, b: Block, chunks: list[Any], events: list[tuple[int, str, str, bool]]) -> None:
        """The edges at every step where sigma or a link state changes (in step order)."""
        v = self.view
        changes: list[tuple[int, int, Any]] = []  # (k, order, payload); order 0 = sigma, 1 = link
        sg, ks = b.sigma[:b.n], b.k
        valid = sg != NO_GRAPH
        bad = valid & ((sg < 0) | (sg >= len(v.arcs)))
        if bad.any():
            self._warn("sigma", f"graph index {int(sg[bad][0])} at step {int(ks[bad][0])} is not one "
                                f"of the scenario's {len(v.arcs)} graphs; such steps are not drawn")
            valid &= ~bad
        vs, vk = sg[valid], ks[valid]
        if vs.size:
            prev = np.empty_like(vs)
            prev[0] = -2 if self._sigma_last is None else self._sigma_last
            prev[1:] = vs[:-1]
            for r in np.flatnonzero(vs != prev):
                changes.append((int(vk[r]), 0, int(vs[r])))
            self._sigma_last = int(vs[-1])
        for (kk, src, dst, state) in b.links:
            changes.append((kk, 1, (src, dst, state)))
        if not changes:
            return
        changes.sort(key=lambda c: (c[0], c[1]))
        steps: list[int] = []
        live: list[tuple[tuple[str, str], ...]] = []
        gone: list[tuple[tuple[str, str], ...]] = []
        cur = self._sigma_shown
        for kk, kind, payload in changes:
            if kind == 0:
                cur = payload
                events.append((kk, "INFO", f"step {kk}: graph {v.graph_names[cur]} (σ = {cur})", False))
            else:
                src, dst, state = payload
                (self._dropped.add if state == "dropped" else self._dropped.discard)((src, dst))
                events.append((kk, "WARN" if state == "dropped" else "INFO",
                               f"step {kk}: link {src} → {dst} {state}", False))
            if cur is None:
                continue
            arcs = v.arcs[cur]
            row_live = tuple((str(a), str(c)) for a, c in arcs if (a, c) not in self._dropped)
            row_gone = tuple((str(a), str(c)) for a, c in arcs if (a, c) in self._dropped)
            if steps and steps[-1] == kk:  # several changes at one step: the last state counts
                live[-1], gone[-1] = row_live, row_gone
            else:
                steps.append(kk)
                live.append(row_live)
                gone.append(row_gone)
        self._sigma_shown = cur
        if steps:
            self._graph_rows(steps, live, gone, chunks)

    def _graph_rows(self, steps: list[int], live: list[tuple[tuple[str, str], ...]],
                    gone: list[tuple[tuple[str, str], ...]], chunks: list[Any]) -> None:
        import rerun as rr
        from rerun.chunk import Chunk

        p = self.view.paths
        idx = [rr.TimeColumn(TIMELINE, sequence=steps)]
        chunks.append(Chunk.from_columns(p.graph, idx, [self._edges.column(live)]))
        # graph/dropped: the dropped arcs and, drawn over the graph's nodes, their red endpoints;
        # once a link has dropped, every later graph row gets its dropped row (empty or not)
        if not (self._dropped or any(gone) or self._had_dropped):
            return
        self._had_dropped = True
        pos = node_positions(self.view.sc.ids)
        nodes = [sorted({nd for e in es for nd in e}) for es in gone]
        flat_nodes = [nd for ns in nodes for nd in ns]
        chunks.append(Chunk.from_columns(p.dropped, idx, [
            *rr.GraphEdges.columns(edges=[e for es in gone for e in es]).partition([len(es) for es in gone]),
            *rr.GraphNodes.columns(node_ids=flat_nodes, positions=[pos[nd] for nd in flat_nodes],
                                   colors=[DROPPED_COLOR] * len(flat_nodes), radii=[5.0] * len(flat_nodes),
                                   ).partition([len(ns) for ns in nodes]),
        ]))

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
