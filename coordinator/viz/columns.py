"""Rerun columns built from Arrow arrays directly: the columns the archetypes' ``columns()`` build
(tests/test_rerun_encoding.py checks that descriptor and data are equal), without their per-value
Python conversion and validation, which cost more than the data at a run's block sizes. A faulty
run draws a new graph row at almost every step, so the graph columns must cost per block, not per
edge.

Importing this module imports nothing but numpy; rerun and pyarrow are imported when a column is built.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np


def scalar_column(values: np.ndarray) -> Any:
    """(n, d) values as a ``Scalars`` column of n rows of d entries
    (``rr.Scalars.columns(scalars=values)``)."""
    import rerun as rr

    n, d = values.shape
    flat = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    return rr.ComponentColumn(rr.Scalars.descriptor_scalars(), rr.components.ScalarBatch(flat),
                              offsets=np.arange(0, n * d + 1, d, dtype=np.int32))


def edge_column(firsts: Sequence[str], seconds: Sequence[str], lengths: Sequence[int]) -> Any:
    """Edges (firsts[e], seconds[e]), ``lengths[r]`` of them in row r, as a ``GraphEdges`` column
    (``rr.GraphEdges.columns(edges=...).partition(lengths)``)."""
    import pyarrow as pa
    import rerun as rr

    struct = pa.StructArray.from_arrays(
        [pa.array(firsts, pa.utf8()), pa.array(seconds, pa.utf8())],
        fields=[pa.field("first", pa.utf8(), nullable=False), pa.field("second", pa.utf8(), nullable=False)])
    return rr.ComponentColumn(rr.GraphEdges.descriptor_edges(), rr.components.GraphEdgeBatch(struct),
                              lengths=lengths)


def node_columns(ids: Sequence[str], labels: Sequence[str], positions: np.ndarray, colors: np.ndarray,
                 radii: np.ndarray, lengths: Sequence[int]) -> list[Any]:
    """Nodes (ids, labels, positions (M, 2), colors (M, 3) RGB, radii (M,)), ``lengths[r]`` of them in
    row r, as the ``GraphNodes`` columns (``rr.GraphNodes.columns(node_ids=..., positions=...,
    colors=..., labels=..., radii=...).partition(lengths)``, in that order)."""
    import pyarrow as pa
    import rerun as rr

    xy = pa.FixedSizeListArray.from_arrays(
        pa.array(np.asarray(positions, dtype=np.float32).reshape(-1), pa.float32()),
        type=pa.list_(pa.field("item", pa.float32(), nullable=False), 2))
    rgb = np.asarray(colors, dtype=np.uint32).reshape(-1, 3)
    rgba = (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | np.uint32(0xFF)
    gn, c = rr.GraphNodes, rr.components
    return [rr.ComponentColumn(gn.descriptor_node_ids(), c.GraphNodeBatch(pa.array(ids, pa.utf8())), lengths=lengths),
            rr.ComponentColumn(gn.descriptor_positions(), c.Position2DBatch(xy), lengths=lengths),
            rr.ComponentColumn(gn.descriptor_colors(), c.ColorBatch(pa.array(rgba, pa.uint32())), lengths=lengths),
            rr.ComponentColumn(gn.descriptor_labels(), c.TextBatch(pa.array(labels, pa.utf8())), lengths=lengths),
            rr.ComponentColumn(gn.descriptor_radii(),
                               c.RadiusBatch(pa.array(np.asarray(radii, dtype=np.float32), pa.float32())),
                               lengths=lengths)]
