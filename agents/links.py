"""Which neighbour states one step of a follower reads under a fault plan: ``StepLinks``.

The clock resolves the run's fault plan (``model.fault_realization``) and sends, with each grant,
the drops and delays of the steps it opens as link masks over each graph's links
(``messages.Grant``; links numbered as ``Graph.links`` sorts them). A follower keeps the bits
of its own in-links (``OwnLinks``: one AND per step) and turns each step's into a ``StepLinks``:
the in-neighbours of graph sigma(k) in ``graphs.neighbours`` order without the dropped ones (so
the consensus sum runs in the simulator's order over the same terms, bit for bit), and for each
the step whose state it uses, k or k - d. Steps without a fault on its in-links have no entry: the
graph's lists hold. A step with drops only depends on its graph and its cut, so such
``StepLinks`` are shared (``links_for``).
"""

from __future__ import annotations

from typing import Iterator, Mapping, NamedTuple, Sequence

from poscon.shared.model.scenario import Graph
from poscon.shared.wire.keys import LEADER_ID
from poscon.shared.wire.messages import Grant

LINKS_CACHE = 4096
"""Most shared ``StepLinks`` a follower keeps (``links_for``)."""


class OwnLinks(NamedTuple):
    """A follower's in-links in one graph, as bits of the graph's link masks."""

    mask: int
    """The bits of the links j -> this follower."""
    sender: dict[int, int]
    """bit -> j, for those bits."""


def own_links(graphs: Sequence[Graph], fid: int) -> tuple[OwnLinks, ...]:
    """``OwnLinks`` of follower ``fid`` in each graph."""
    out = []
    for g in graphs:
        sender = {b: int(j) for b, (j, i) in enumerate(g.links) if i == fid}
        out.append(OwnLinks(mask=sum(1 << b for b in sender), sender=sender))
    return tuple(out)


def link_counts(graphs: Sequence[Graph]) -> tuple[int, ...]:
    """The number of links of each graph: the width of its masks (``codec.decode_grant``)."""
    return tuple(len(g.links) for g in graphs)


def bits(m: int) -> Iterator[int]:
    """The set bits of m, ascending."""
    while m:
        low = m & -m
        yield low.bit_length() - 1
        m ^= low


def own_faults(g: Grant, own: Sequence[OwnLinks], floor: int) -> dict[int, tuple[list[int], dict[int, int]]]:
    """step -> (cut, late) for the steps >= floor of grant ``g`` with a fault on our in-links:
    the dropped senders j (ascending: bits follow the (j, i) order) and {delayed sender j: d}."""
    out: dict[int, tuple[list[int], dict[int, int]]] = {}
    for s, p in enumerate(g.sigma):
        k = g.first + s
        o = own[p]
        cut = g.drops[s] & o.mask if g.drops else 0
        dmask, ds = g.delays[s] if g.delays else (0, ())
        if k < floor or not (cut or dmask & o.mask):
            continue
        late = {o.sender[b]: d for b, d in zip(bits(dmask), ds) if b in o.sender} if dmask & o.mask else {}
        out[k] = ([o.sender[b] for b in bits(cut)], late)
    return out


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


def step_links(nbrs: tuple[int, ...], p: int, k: int, cut: Sequence[int], late: Mapping[int, int]) -> StepLinks:
    """The ``StepLinks`` of step k on graph p, whose in-neighbours are ``nbrs`` (summation order);
    ``cut`` and ``late`` name in-neighbours of that graph (``own_faults`` gives them so)."""
    cut = frozenset(cut)
    nb = tuple(j for j in nbrs if j not in cut)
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
