"""Scenario model: a frozen description of one leader-following experiment.

A scenario is loaded and validated once, at start-up (``model.load``), into the frozen records
below; everything downstream (checks, design, simulator, agents) receives it explicitly. Arrays in
them are float and read-only (``model.fields.frozen``). ``Scenario.replace`` makes what-if
variants, validated exactly as a loaded file is.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from poscon.shared.errors import ScenarioError

if TYPE_CHECKING:
    from poscon.shared.model.faults import FaultPlan

Controller = Literal["state", "output"]
SwitchingKind = Literal["periodic", "sequence", "random"]


def agent_name(a: int) -> str:
    """How messages and process lists name agent ``a``: ``leader`` (0) or ``follower a``."""
    return "leader" if a == 0 else f"follower {a}"


@dataclass(frozen=True, eq=False)
class Leader:
    """The leader (agent 0): x0(k+1) = A x0(k), y0(k) = C x0(k)."""

    A: np.ndarray
    """(n0, n0) state matrix."""
    C: np.ndarray
    """(q, n0) output matrix."""
    x: np.ndarray | None = None
    """(n0,) initial state x0(0), or None to draw it from ``[initial] range``."""

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def q(self) -> int:
        return self.C.shape[0]


@dataclass(frozen=True, eq=False)
class Follower:
    """Follower i: x_i(k+1) = A x_i + B u_i, y_i = C x_i, with optional given gains."""

    id: int
    """Agent id, >= 1 (0 is the leader)."""
    A: np.ndarray
    """(n, n)."""
    B: np.ndarray
    """(n, m)."""
    C: np.ndarray
    """(q, n), q equal to the leader's."""
    K1: np.ndarray | None = None
    """(m, n) given state-feedback gain, audited by the checks, never trusted."""
    K3: np.ndarray | None = None
    """(n, q) given local-observer gain."""
    x: np.ndarray | None = None
    """(n,) initial state, or None to draw it."""

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def q(self) -> int:
        return self.C.shape[0]


@dataclass(frozen=True)
class Graph:
    """One communication graph G_p. Follower edges are stored as directed arcs (j -> i: i hears j)."""

    name: str
    arcs: tuple[tuple[int, int], ...]
    """Directed follower arcs (sender, receiver), sorted; an undirected edge gives both arcs."""
    leader: tuple[int, ...]
    """Followers that receive the leader's state (a_i0 = 1), sorted."""

    @property
    def links(self) -> tuple[tuple[int, int], ...]:
        """Every link (j, i) of the graph, sorted: the leader links (0, i) first, then the arcs. The
        one numbering of links that fault masks, grants and the viewer share."""
        return tuple(sorted([(0, i) for i in self.leader] + list(self.arcs)))


@dataclass(frozen=True)
class Switching:
    """The switching signal sigma(k). ``order`` holds graph names."""

    kind: SwitchingKind
    dwell: int
    """Steps each graph is held (for "sequence": steps per entry)."""
    order: tuple[str, ...]
    """periodic: the cycle; sequence: the explicit list (cycled); random: the candidates."""


@dataclass(frozen=True, eq=False)
class Scenario:
    name: str
    steps: int
    controller: Controller
    mu: float | Literal["auto"]
    seed: int
    initial_range: tuple[float, float]
    leader: Leader
    followers: tuple[Follower, ...]
    """Sorted by id."""
    graphs: tuple[Graph, ...]
    switching: Switching
    description: str = ""
    source: str = "<memory>"
    """Where it was loaded from, for messages."""
    faults: FaultPlan | None = None
    """The ``[[fault]]`` tables (``model.faults``), or None: no fault planned."""

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(f.id for f in self.followers)

    @property
    def N(self) -> int:
        return len(self.followers)

    @cached_property
    def _by_id(self) -> dict[int, Follower]:
        return {f.id: f for f in self.followers}

    def follower(self, fid: int) -> Follower:
        """The follower with this id (O(1): 10,000-follower scenarios look followers up often)."""
        try:
            return self._by_id[fid]
        except KeyError:
            raise ScenarioError(self.source, f"no follower with id {fid} (ids: {list(self.ids)[:20]})") from None

    def graph_index(self, name: str) -> int:
        for p, g in enumerate(self.graphs):
            if g.name == name:
                return p
        raise ScenarioError(self.source, f"no graph named {name!r}")

    def with_changes(self, **kw: Any) -> "Scenario":
        """The fields replaced as given, unchecked (internal use: ``replace`` validates)."""
        return replace(self, **kw)

    def replace(self, **changes: Any) -> "Scenario":
        """A what-if variant, validated as a loaded file is (written as TOML and parsed again, so a
        bad variant raises the ``ScenarioError`` the same file would, naming this scenario's source).

        Any field by name (``mu=0.1``, ``steps=500, seed=3``, ``faults=plan``, ``graphs=(...)``), and:
        ``follower=Follower(...)`` replaces the follower of that id, or adds it; ``graph=Graph(...)``
        replaces the graph of that name, or adds it (a new graph is used once ``switching`` names it)."""
        # model.load, model.dump and model.faults import this module: imported here
        from poscon.shared.model.dump import dumps_scenario, fault_tables
        from poscon.shared.model.faults import FaultPlan, parse_faults
        from poscon.shared.model.load import loads_scenario

        names = [f.name for f in dataclasses.fields(self)]
        kw: dict[str, Any] = {}
        for key, value in changes.items():
            if key == "follower":
                kw["followers"] = _put(self.source, kw.get("followers", self.followers), value, Follower, "id")
            elif key == "graph":
                kw["graphs"] = _put(self.source, kw.get("graphs", self.graphs), value, Graph, "name")
            elif key in names:
                kw[key] = value
            else:
                raise ScenarioError(f"{self.source}: replace", f"unknown field {key!r} (fields: "
                                                               f"{', '.join(names + ['follower', 'graph'])})")
        draft = dataclasses.replace(self, **kw)
        plan = draft.faults
        if plan is not None and not isinstance(plan, FaultPlan):
            raise ScenarioError(f"{self.source}: replace", f"faults= expects a FaultPlan or None, found "
                                                           f"{type(plan).__name__}")
        try:
            text = dumps_scenario(dataclasses.replace(draft, faults=None))
        except TypeError as e:  # a value TOML cannot hold (dump names its type)
            raise ScenarioError(f"{self.source}: replace", str(e)) from None
        out = loads_scenario(text, draft.source)
        # the plan checked against the variant, errors naming the plan's own file
        if plan is None:
            return out
        return dataclasses.replace(out, faults=parse_faults(fault_tables(plan), plan.source, out))


def _put(source: str, items: tuple, new: Any, kind: type, key: str) -> tuple:
    """``items`` with the one whose ``key`` equals new's replaced by ``new``, or ``new`` added."""
    if not isinstance(new, kind):
        raise ScenarioError(f"{source}: replace", f"{kind.__name__.lower()}= expects a {kind.__name__}, "
                                                  f"found {type(new).__name__}")
    k = getattr(new, key)
    if any(getattr(x, key) == k for x in items):
        return tuple(new if getattr(x, key) == k else x for x in items)
    return (*items, new)
