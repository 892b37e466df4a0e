"""Rerun columns built from Arrow arrays directly: the columns the archetypes' ``columns()`` build
(tests/test_rerun_encoding.py checks that descriptor and data are equal), without their per-value
Python conversion, which costs ~5 us per graph edge or node and, for Scalars, more than the data
at a run's block sizes. A faulty run draws a new graph row at almost every step, so the graph
columns must cost per block, not per edge.

Importing this module imports nothing but numpy; rerun and pyarrow are imported when a column is built.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

Edge = tuple[str, str]
"""(first, second) node ids of a graph edge."""
Rgb = tuple[int, int, int]


def scalar_column(values: np.ndarray) -> Any:
    """(n, d) values as a ``Scalars`` column of n rows of d entries
    (``rr.Scalars.columns(scalars=values)``)."""
    import rerun as rr

    n, d = values.shape
    flat = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    return rr.ComponentColumn(rr.Scalars.descriptor_scalars(), rr.components.ScalarBatch(flat),
                              offsets=np.arange(0, n * d + 1, d, dtype=np.int32))


def edge_column(rows: Sequence[Sequence[Edge]]) -> Any:
    """One row of edges per entry, as a ``GraphEdges`` column
    (``rr.GraphEdges.columns(edges=...).partition(...)``)."""
    import pyarrow as pa
    import rerun as rr

    firsts = [a for row in rows for a, _ in row]
    seconds = [b for row in rows for _, b in row]
    struct = pa.StructArray.from_arrays(
        [pa.array(firsts, pa.utf8()), pa.array(seconds, pa.utf8())],
        fields=[pa.field("first", pa.utf8(), nullable=False), pa.field("second", pa.utf8(), nullable=False)])
    return rr.ComponentColumn(rr.GraphEdges.descriptor_edges(), rr.components.GraphEdgeBatch(struct),
                              lengths=[len(r) for r in rows])


def node_columns(rows: Sequence[Sequence[tuple[str, str, tuple[float, float], Rgb, float]]]) -> list[Any]:
    """One row of nodes per entry, each node (id, label, position, colour, radius), as the
    ``GraphNodes`` columns node_ids, positions, colors, labels, radii (``rr.GraphNodes.columns(
    node_ids=..., labels=..., positions=..., colors=..., radii=...).partition(...)``)."""
    import pyarrow as pa
    import rerun as rr

    nodes = [nd for row in rows for nd in row]
    lengths = [len(r) for r in rows]
    ids = pa.array([nd[0] for nd in nodes], pa.utf8())
    labels = pa.array([nd[1] for nd in nodes], pa.utf8())
    xy = pa.FixedSizeListArray.from_arrays(
        pa.array(np.array([nd[2] for nd in nodes], dtype=np.float32).reshape(-1), pa.float32()),
        type=pa.list_(pa.field("item", pa.float32(), nullable=False), 2))
    rgba = pa.array([(r << 24) | (g << 16) | (b << 8) | 0xFF for *_, (r, g, b), _ in nodes], pa.uint32())
    radii = pa.array([nd[4] for nd in nodes], pa.float32())
    gn, c = rr.GraphNodes, rr.components
    return [rr.ComponentColumn(gn.descriptor_node_ids(), c.GraphNodeBatch(ids), lengths=lengths),
            rr.ComponentColumn(gn.descriptor_positions(), c.Position2DBatch(xy), lengths=lengths),
            rr.ComponentColumn(gn.descriptor_colors(), c.ColorBatch(rgba), lengths=lengths),
            rr.ComponentColumn(gn.descriptor_labels(), c.TextBatch(labels), lengths=lengths),
            rr.ComponentColumn(gn.descriptor_radii(), c.RadiusBatch(radii), lengths=lengths)]
