"""Which neighbour states one step of a follower reads under a fault plan: ``StepLinks``.

The clock resolves the run's fault plan (``model.fault_realization``) and sends, with each grant,
the drops and delays of the steps it opens (``messages.Grant``). A follower keeps the rows of its
own in-links and turns each step's into a ``StepLinks``: the in-neighbours of graph sigma(k) in
``graphs.neighbours`` order without the dropped ones (so the consensus sum runs in the
simulator's order over the same terms, bit for bit), and for each the step whose state it uses,
k or k - d. Steps without a fault on its in-links have no entry: the graph's lists hold. A step
with drops only depends on its graph and its cut, so such ``StepLinks`` are shared (``links_for``).
"""

from __future__ import annotations

from typing import Iterable, Mapping, NamedTuple

from poscon.shared.errors import ProtocolError
from poscon.shared.wire.keys import LEADER_ID
from poscon.shared.wire.messages import Grant

LINKS_CACHE = 4096
"""Most shared ``StepLinks`` a follower keeps (``links_for``)."""


class StepLinks(NamedTuple):
    """The in-links one step of a follower uses (graph p)."""

    nb: tuple[int, ...]
    """Kept in-neighbours of graph p, in summation order (the leader 0 first if kept)."""
    need: tuple[tuple[int, int], ...]
    """The inbox keys (j, p) of the kept follower neighbours (what a step without delays waits for)."""
    hears_leader: bool
    """Whether the leader's link is kept."""
    cut: frozenset[int]
    """The in-neighbours whose link the plan drops at that step."""
    reads: tuple[tuple[int, int], ...] | None
    """With delays at step k: (j, s) for each entry of ``nb``, the state of j used being that of
    step s (k, or k - d); None without (then the links depend on the graph and the cut only)."""


def own_rows(g: Grant, fid: int) -> tuple[dict[int, list[int]], dict[int, dict[int, int]]]:
    """(cut, late) of follower ``fid`` in grant ``g``: step -> dropped senders j, and step ->
    {delayed sender j: d}, for its in-links only."""
    cut: dict[int, list[int]] = {}
    late: dict[int, dict[int, int]] = {}
    for k, j, i in g.drops:
        if i == fid:
            cut.setdefault(k, []).append(j)
    for k, j, i, d in g.delays:
        if i == fid:
            late.setdefault(k, {})[j] = d
    return cut, late


def step_links(nbrs: tuple[int, ...], p: int, k: int, cut: Iterable[int], late: Mapping[int, int]) -> StepLinks:
    """The ``StepLinks`` of step k on graph p, whose in-neighbours are ``nbrs`` (summation order).

    Raises ``ProtocolError("malformed")`` when a dropped or delayed sender is no in-neighbour of
    that graph, or a link is both dropped and delayed: the grant does not fit the scenario."""
    cut = frozenset(cut)
    nb = tuple(j for j in nbrs if j not in cut)
    if len(nb) + len(cut) != len(nbrs) or (late and not (late.keys() <= set(nb))):
        bad = sorted((cut | set(late)) - set(nbrs)) or sorted(cut & set(late))
        raise ProtocolError("malformed", f"step {k}: a fault on link {bad[0]} -> this follower: not a link of the "
                                         "step's graph, or both dropped and delayed")
    reads = tuple((j, k - late[j]) if j in late else (j, k) for j in nb) if late else None
    return StepLinks(nb=nb, need=tuple((j, p) for j in nb if j != LEADER_ID), hears_leader=LEADER_ID in nb,
                     cut=cut, reads=reads)


def links_for(cache: dict, nbrs: tuple[int, ...], p: int, k: int, cut: list[int], late: Mapping[int, int]) -> StepLinks:
    """``step_links``, one record per (graph, cut) for steps without delays (a follower has few
    in-links, so few cuts recur: no record per step)."""
    if late:
        return step_links(nbrs, p, k, cut, late)
    key = (p, tuple(cut))
    sl = cache.get(key)
    if sl is None:
        if len(cache) >= LINKS_CACHE:  # a follower of many in-links under random loss: start afresh
            cache.clear()
        sl = cache[key] = step_links(nbrs, p, k, cut, late)
    return sl
