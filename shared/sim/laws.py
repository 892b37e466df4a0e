"""The update laws of the paper, once. The reference simulator and the agent processes call these.

Every function works on a *batch* of G followers of equal sizes (leading axis G); an agent process
calls them with G = 1. ``np.matvec`` on stacked arrays computes each slice with the same kernel
whatever G is, so a distributed run reproduces the simulator to the last bit (tested in
``tests/test_laws.py``; the exactness tests compare with exact equality).

Shapes: n_i = n, leader n0, inputs m, outputs q. Step k -> k+1 for follower i:

    y_i(k)    = C_i x_i(k)
    u_i(k)    = K1_i x_i(k) + K2_i w_i(k)                  (state feedback, con-obs-1)
              = K1_i eta_i(k) + K2_i w_i(k)                (output feedback, con-obs-2)
    x_i(k+1)  = A_i x_i(k) + B_i u_i(k)
    eta_i(k+1)= (A_i - K3_i C_i) eta_i(k) + B_i u_i(k) + K3_i y_i(k)
    w_vi(k)   = sum_j a_ij(k) (w_j(k) - w_i(k)),  w_0 = x_0,  summed in ``graphs.neighbours`` order
    w_i(k+1)  = A_0 w_i(k) + mu A_0 w_vi(k)  computed as  A_0 (w_i(k) + mu w_vi(k))
    x_0(k+1)  = A_0 x_0(k)

Each group of sums of products is one product with a block matrix (``FollowerBatch.EMIT``,
``PLANT``): the same laws, one kernel call instead of two or three, which is what a step of
3-vectors costs (zero blocks add exact zeros; once a value has overflowed to inf, they turn it
into nan instead). The block matrices act on the follower's record row as it is laid out
(``record.rows``: ``[w | x | eta | y | u]``, eta under output feedback only): [y | u] from the row's
head [w | x | eta], [x | eta](k+1) from its tail [x | eta | y | u]. So an agent keeps its state *in*
the row and steps it with ``out=`` views, no array assembled per step, and the simulator hands the
laws the same entries, assembled: the same products of the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


def matvec(M: np.ndarray, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """M x per batch element: M (G, r, c) or (r, c), x (G, c) -> (G, r).

    ``np.matvec`` (numpy >= 2.2) computes every slice with the same kernel whatever G is.
    """
    return np.matvec(M, x, out=out)


def consensus_term(w_self: np.ndarray, slots: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """w_v = sum_s (w_nbr[s] - w_self), summed slot by slot in slot order (``graphs.neighbours``).

    w_self (G, n0), rows sorted by non-increasing neighbour count; ``slots[s]`` (c_s, n0) holds the
    s-th neighbour of the first c_s rows (c_0 >= c_1 >= ...). An agent calls this with G = 1 and
    one (1, n0) array per neighbour (or one (1, D, n0) array); the simulator with all followers,
    O(edges) work per step. The first slot's differences start the sum (assigned, not added to
    zeros, so a row gets the same bits, signs of zeros included, in either layout): an agent's
    step costs one subtraction per neighbour and one addition per neighbour after the first.
    """
    if isinstance(slots, np.ndarray):  # (G, D, n0): every row has D neighbours
        slots = [slots[:, s, :] for s in range(slots.shape[1])]
    G = len(w_self)
    acc: np.ndarray | None = None
    for nb in slots:
        c = len(nb)
        if c == G:
            if acc is None:
                acc = nb - w_self
            else:
                acc += nb - w_self
        elif acc is None:
            acc = np.zeros_like(w_self)
            acc[:c] = nb - w_self[:c]
        else:
            acc[:c] += nb - w_self[:c]
    return np.zeros_like(w_self) if acc is None else acc


def distributed_observer_step(A0: np.ndarray, mu: float, w: np.ndarray, wv: np.ndarray,
                              out: np.ndarray | None = None) -> np.ndarray:
    """w(k+1) = A0 w + mu A0 w_v = A0 (w + mu w_v). A0 (n0, n0), w and wv (G, n0) -> (G, n0), into
    ``out`` when given."""
    return matvec(A0, w + mu * wv, out)


def plant_step(fb: "FollowerBatch", tail: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """[x | eta](k+1) (eta under output feedback only) from the tail [x | eta | y | u] of the row of
    step k, in one product with ``fb.PLANT``:

        x(k+1)   = A x + B u                      [A 0 B] [x; y; u]           (state feedback)
        eta(k+1) = (A - K3 C) eta + B u + K3 y    [[A 0 0 B], [0 F K3 B]] [x; eta; y; u]

    (the zero blocks add exact zeros). tail (G, n (+ n) + q + m) -> (G, n (+ n)), into ``out``
    when given (an agent's view of its next row)."""
    return matvec(fb.PLANT, tail, out)


def leader_step(A0: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """x0(k+1) = A0 x0: x0 (G, n0) (G = 1 for the leader)."""
    return matvec(A0, x0)


@dataclass(frozen=True, eq=False)
class FollowerBatch:
    """Model and gains of G followers with equal (n, m, q), stacked on axis 0: the block matrices
    the laws multiply by, in the columns of the record row (module docstring), and A, B, C
    themselves. F = A - K3 C; the eta blocks exist under output feedback only."""

    A: np.ndarray   # (G, n, n)
    B: np.ndarray   # (G, n, m)
    C: np.ndarray   # (G, q, n)
    EMIT: np.ndarray  # (G, q + m, n0 + n (+ n)) = [[0 C (0)], [K2 K1]] or [[0 C 0], [K2 0 K1]]: [y | u] from [w | x | eta]
    PLANT: np.ndarray  # (G, n (+ n), n (+ n) + q + m) = [A 0 B] or [[A 0 0 B], [0 F K3 B]]: [x | eta](k+1) from [x | eta | y | u]
    n0: int
    """Entries of w: where a row's x starts."""
    head: int
    """Entries of the row's head [w | x | eta]: where y starts."""

    @staticmethod
    def stack(models: list[tuple[np.ndarray, ...]], output_feedback: bool) -> "FollowerBatch":
        """From [(A, B, C, K1, K2, K3), ...] of equal shapes (K3 unused under state feedback). The
        laws use the block matrices: one product per law, since on large batches each product
        costs per slice, not per flop."""
        A, B, C, K1, K2, K3 = (np.ascontiguousarray(np.stack(a)) for a in zip(*models))
        G, q, n = C.shape
        m, n0 = K2.shape[1], K2.shape[2]
        z = lambda r, c: np.zeros((G, r, c))  # noqa: E731
        row = lambda *ms: np.concatenate(ms, axis=-1)  # noqa: E731
        if output_feedback:
            F = A - np.matmul(K3, C)
            emit = np.concatenate((row(z(q, n0), C, z(q, n)), row(K2, z(m, n), K1)), axis=1)
            plant = np.concatenate((row(A, z(n, n), z(n, q), B), row(z(n, n), F, K3, B)), axis=1)
        else:
            emit = np.concatenate((row(z(q, n0), C), row(K2, K1)), axis=1)
            plant = row(A, z(n, q), B)
        return FollowerBatch(A=A, B=B, C=C, EMIT=np.ascontiguousarray(emit), PLANT=np.ascontiguousarray(plant),
                             n0=n0, head=emit.shape[2])


def follower_emit(fb: FollowerBatch, head: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """[y | u](k): y(k) = C x(k) and u(k) = K1 z(k) + K2 w(k), z = x (state feedback) or eta (output
    feedback), from the head [w | x | eta] of the row of step k (no neighbour data needed), in one
    product with ``fb.EMIT``. head (G, fb.head) -> (G, q + m), into ``out`` when given (an agent's
    view of the same row: the row is then complete)."""
    return matvec(fb.EMIT, head, out)


def follower_step(fb: FollowerBatch, A0: np.ndarray, mu: float, row: np.ndarray, wv: np.ndarray,
                  on_w: Callable[[np.ndarray], None] | None = None) -> np.ndarray:
    """One step k -> k+1 of G followers: the row of step k+1, from the row of step k (G, width)
    and the consensus term w_v(k) (``consensus_term``), y and u of step k+1 included. w(k+1) is
    computed first and handed to ``on_w`` (an agent sends it to its neighbours before it updates
    its plant: the computations are independent, so the order changes no bit). An agent process
    calls the three laws itself, into views of the rows it keeps; the simulator calls them on
    every follower at once; this is the three in one, for whoever wants a whole step (the clock's
    held state of a lost follower)."""
    nxt = np.empty_like(row)
    n0, head = fb.n0, fb.head
    distributed_observer_step(A0, mu, row[:, :n0], wv, out=nxt[:, :n0])
    if on_w is not None:
        on_w(nxt[:, :n0])
    plant_step(fb, row[:, n0:], out=nxt[:, n0:head])
    follower_emit(fb, nxt[:, :head], out=nxt[:, head:])
    return nxt
