"""Which neighbour states one step of a follower reads under a fault plan: ``StepLinks``.

The clock resolves the run's fault plan (``model.fault_realization``) and sends, with each grant,
the drops and delays of the steps it opens (``messages.Grant``). A follower keeps the rows of its
own in-links and turns each step's into a ``StepLinks``: the in-neighbours of graph sigma(k) in
``graphs.neighbours`` order without the dropped ones (so the consensus sum runs in the
simulator's order over the same terms, bit for bit), and for each the step whose state it uses,
k or k - d. Steps without a fault on its in-links have no entry: the graph's lists hold.
"""

from __future__ import annotations

from typing import Iterable, Mapping, NamedTuple

from poscon.shared.errors import ProtocolError
from poscon.shared.wire.messages import Grant


class StepLinks(NamedTuple):
    """The in-links one step k of a follower uses."""

    nb: tuple[int, ...]
    """Kept in-neighbours of graph sigma(k), in summation order (the leader 0 first if kept)."""
    reads: tuple[tuple[int, int], ...]
    """(j, s) for each entry of ``nb``: the state of j used is that of step s (k, or k - d)."""
    cut: frozenset[int]
    """The in-neighbours whose link the plan drops at step k."""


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


def step_links(nbrs: tuple[int, ...], k: int, cut: Iterable[int], late: Mapping[int, int]) -> StepLinks:
    """The ``StepLinks`` of step k whose graph gives in-neighbours ``nbrs`` (summation order).

    Raises ``ProtocolError("malformed")`` when a dropped or delayed sender is no in-neighbour of
    that graph, or a link is both dropped and delayed: the grant does not fit the scenario."""
    cut = frozenset(cut)
    known = set(nbrs)
    bad = sorted((cut | set(late)) - known)
    if bad:
        raise ProtocolError("malformed", f"step {k}: a fault on link {bad[0]} -> this follower, which is not "
                                         "a link of the step's graph")
    if cut & set(late):
        raise ProtocolError("malformed", f"step {k}: a link both dropped and delayed")
    nb = tuple(j for j in nbrs if j not in cut)
    return StepLinks(nb=nb, reads=tuple((j, k - late.get(j, 0)) for j in nb), cut=cut)
