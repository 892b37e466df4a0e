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

Each group of sums of products is one product with a block matrix (``FollowerBatch.YU_SF``,
``YU_OF``, ``AB``, ``STEP_OF``): the same laws, one kernel call instead of two or three, which is
what a step of 3-vectors costs (zero blocks add exact zeros; once a value has overflowed to inf,
they turn it into nan instead).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np


def matvec(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """M x per batch element: M (G, r, c) or (r, c), x (G, c) -> (G, r).

    ``np.matvec`` (numpy >= 2.2) computes every slice with the same kernel whatever G is.
    """
    return np.matvec(M, x)


def plant_step(fb: "FollowerBatch", output_feedback: bool, x: np.ndarray, eta: np.ndarray,
               u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x(k+1), eta(k+1)): the plant and, under output feedback, the local observer.

        x(k+1)   = A x + B u                      = [A B] [x; u]
        eta(k+1) = (A - K3 C) eta + B u + K3 y    = [F B K3] [eta; u; y]

    Under output feedback both in one product, [[A 0 B 0], [0 F B K3]] [x; eta; u; y] (the zero
    blocks add exact zeros; on 3-vectors a product is mostly per-call cost). Under state feedback
    eta stays as it is. -> (G, n), (G, n)."""
    if output_feedback:
        xe = matvec(fb.STEP_OF, np.concatenate((x, eta, u, y), axis=-1))
        n = x.shape[-1]
        return xe[:, :n], xe[:, n:]
    return matvec(fb.AB, np.concatenate((x, u), axis=-1)), eta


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


def distributed_observer_step(A0: np.ndarray, mu: float, w: np.ndarray, wv: np.ndarray) -> np.ndarray:
    """w(k+1) = A0 w + mu A0 w_v = A0 (w + mu w_v). A0 (n0, n0), w and wv (G, n0)."""
    return matvec(A0, w + mu * wv)


def leader_step(A0: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """x0(k+1) = A0 x0: x0 (G, n0) (G = 1 for the leader)."""
    return matvec(A0, x0)


@dataclass(frozen=True, eq=False)
class FollowerBatch:
    """Model and gains of G followers with equal (n, m, q), stacked on axis 0: the block matrices
    the laws multiply by (F = A - K3 C, K3 = 0 under state feedback) and A, B, C themselves."""

    A: np.ndarray   # (G, n, n)
    B: np.ndarray   # (G, n, m)
    C: np.ndarray   # (G, q, n)
    YU_SF: np.ndarray  # (G, q + m, n + n0) = [[C 0], [K1 K2]]: [y; u] from [x; w]
    YU_OF: np.ndarray  # (G, q + m, 2n + n0) = [[C 0 0], [0 K1 K2]]: [y; u] from [x; eta; w]
    AB: np.ndarray    # (G, n, n + m) = [A B]: x(k+1) from [x; u]
    STEP_OF: np.ndarray  # (G, 2n, 2n + m + q) = [[A 0 B 0], [0 F B K3]]: [x; eta](k+1) from [x; eta; u; y]

    @staticmethod
    def stack(models: list[tuple[np.ndarray, ...]]) -> "FollowerBatch":
        """From [(A, B, C, K1, K2, K3), ...] of equal shapes. The laws use the block matrices: one
        product per law, since on large batches each product costs per slice, not per flop."""
        A, B, C, K1, K2, K3 = (np.ascontiguousarray(np.stack(a)) for a in zip(*models))
        F = np.ascontiguousarray(A - np.matmul(K3, C))
        cat = lambda *ms: np.ascontiguousarray(np.concatenate(ms, axis=-1))  # noqa: E731
        G, q, n = C.shape
        zC, zK = np.zeros((G, q, K2.shape[2])), np.zeros((G, K1.shape[1], n))
        return FollowerBatch(A=A, B=B, C=C,
                             YU_SF=np.concatenate((cat(C, zC), cat(K1, K2)), axis=1),
                             YU_OF=np.concatenate((cat(C, np.zeros((G, q, n)), zC), cat(zK, K1, K2)), axis=1),
                             AB=cat(A, B),
                             STEP_OF=np.concatenate((cat(A, np.zeros_like(A), B, np.zeros_like(K3)),
                                                     cat(np.zeros_like(A), F, B, K3)), axis=1))


class StepOut(NamedTuple):
    """What one step emits at time k (before advancing). A NamedTuple: built once per step by
    every agent, and cheaper to build than a frozen dataclass."""

    y: np.ndarray  # (G, q)
    u: np.ndarray  # (G, m)


def follower_emit(fb: FollowerBatch, output_feedback: bool, x: np.ndarray, eta: np.ndarray,
                  w: np.ndarray) -> StepOut:
    """y(k) = C x(k) and u(k) = K1 z(k) + K2 w(k) from the state at step k (no neighbour data
    needed), z = x (state feedback) or eta (output feedback), in one product:
    [y; u] = [[C 0], [K1 K2]] [x; w] or [[C 0 0], [0 K1 K2]] [x; eta; w]. The zero blocks add
    exact zeros (an agent's step is mostly per-call overhead: one product instead of two)."""
    if output_feedback:
        yu = matvec(fb.YU_OF, np.concatenate((x, eta, w), axis=-1))
    else:
        yu = matvec(fb.YU_SF, np.concatenate((x, w), axis=-1))
    q = fb.C.shape[1]
    return StepOut(yu[:, :q], yu[:, q:])


def follower_advance(fb: FollowerBatch, output_feedback: bool, A0: np.ndarray, mu: float,
                     x: np.ndarray, eta: np.ndarray, w: np.ndarray, out: StepOut, wv: np.ndarray,
                     on_w: Callable[[np.ndarray], None] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step k -> k+1 of G followers: (x, eta, w) at k+1 from the state at k, what it emitted
    (``follower_emit``) and the consensus term w_v(k) (``consensus_term``). An agent process calls
    it with G = 1; the simulator calls its two laws itself, the observer for all N followers at
    once and the plant per group of equal shapes: each row is computed alike, so the same bits.

    w(k+1) is computed first and handed to ``on_w`` (an agent sends it to its neighbours before it
    updates its plant: the two computations are independent, so the order changes no bit)."""
    w_next = distributed_observer_step(A0, mu, w, wv)
    if on_w is not None:
        on_w(w_next)
    x_next, eta_next = plant_step(fb, output_feedback, x, eta, out.u, out.y)
    return x_next, eta_next, w_next
