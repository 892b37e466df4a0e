"""Loading a scenario: TOML text or a built-in name -> a validated ``Scenario``.

Validation errors are ``ScenarioError`` with ``where`` = ``<file>: <section> [<agent>]: <field>``.

Schema (see README "Scenario format" for the long version)::

    name, steps, controller ("state" | "output"), mu (number | "auto"), seed, description
    [initial]   range = [lo, hi]
    [leader]    A (n0 x n0), C (q x n0), x (n0)            -- x optional
    [[follower]] id, A (n x n), B (n x m), C (q x n),       -- K1 (m x n), K3 (n x q), x (n) optional
    [[graph]]   name, edges = [[i, j], ..] (bidirected), arcs = [[from, to], ..] (directed), leader = [..]
    [switching] kind = "periodic" (dwell, order) | "sequence" (sequence, dwell) | "random" (dwell, order)
    [[fault]]   kind, ... -- optional: a fault plan (``model.faults``), checked against the rest

System matrices may have negative entries: that is for ``poscon check`` to report (Lemma 1), not a
parse error. Initial states and the initial range must be nonnegative (the problem asks for it).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from poscon.shared.errors import ScenarioError
from poscon.shared.model import fields
from poscon.shared.model.faults import parse_faults
from poscon.shared.model.scenario import Follower, Graph, Leader, Scenario, Switching

BUILTIN_PACKAGE = "poscon.shared.model.builtin"

_TOP = {"name", "steps", "controller", "mu", "seed", "description", "initial", "leader", "follower",
        "graph", "switching", "fault"}
_FOLLOWER = {"id", "A", "B", "C", "K1", "K3", "x"}


@dataclass(frozen=True)
class _At:
    """Error locations in one file: ``at("follower 3: B")`` is ``<file>: follower 3: B``."""

    source: str

    def __call__(self, where: str) -> str:
        return f"{self.source}: {where}" if where else self.source

    def err(self, where: str, problem: str) -> ScenarioError:
        return ScenarioError(self(where), problem)


def _check_keys(at: _At, where: str, table: dict, allowed: set[str], required: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise at.err(where, f"unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")
    missing = sorted(required - set(table))
    if missing:
        raise at.err(where, f"missing required key {missing[0]!r}")


def _tables(at: _At, where: str, value: Any, shown: str) -> list[dict]:
    """A non-empty array of tables (``[[follower]]``, ``[[graph]]``)."""
    if not isinstance(value, list) or not value or not all(isinstance(t, dict) for t in value):
        raise at.err(where, f"expected one or more {shown} tables")
    return value


def _top(at: _At, data: dict[str, Any]) -> dict[str, Any]:
    """The top-level scalars, as ``Scenario`` keyword arguments."""
    _check_keys(at, "", data, _TOP, {"name", "leader", "follower", "graph"})
    name = fields.name(at("name"), data["name"])
    steps = fields.integer(at("steps"), data.get("steps", 200), 1)
    controller = data.get("controller", "output")
    if controller not in ("state", "output"):
        raise at.err("controller", f"must be \"state\" or \"output\", found {controller!r}")
    mu = data.get("mu", "auto")
    if mu != "auto":
        mu = fields.positive(at("mu"), mu, '"auto"')
    seed = fields.integer(at("seed"), data.get("seed", 0), 0)
    description = data.get("description", "")
    if not isinstance(description, str):
        raise at.err("description", "expected a string")
    return dict(name=name, steps=steps, controller=controller, mu=mu, seed=seed, description=description)


def _initial(at: _At, initial: Any) -> tuple[float, float]:
    """``[initial] range``: where unset initial states are drawn from."""
    if not isinstance(initial, dict):
        raise at.err("initial", "expected a table")
    _check_keys(at, "initial", initial, {"range"}, set())
    rng = initial.get("range", [0.0, 1.0])
    if not isinstance(rng, list) or len(rng) != 2 or not all(fields.is_number(v) and math.isfinite(v) for v in rng):
        raise at.err("initial: range", f"expected [lo, hi] with finite numbers, found {rng!r}")
    lo, hi = float(rng[0]), float(rng[1])
    if lo < 0 or hi < lo:
        raise at.err("initial: range", f"need 0 <= lo <= hi, found [{lo}, {hi}]")
    return lo, hi


def _leader(at: _At, ld: Any) -> Leader:
    if not isinstance(ld, dict):
        raise at.err("leader", "expected a table [leader]")
    _check_keys(at, "leader", ld, {"A", "C", "x"}, {"A", "C"})
    A0 = fields.square(at("leader: A"), ld["A"])
    n0 = A0.shape[0]
    C0 = fields.matrix(at("leader: C"), ld["C"], (None, n0))
    x0 = fields.vector(at("leader: x"), ld["x"], n0, nonnegative=True) if "x" in ld else None
    return Leader(A=A0, C=C0, x=x0)


def _follower(at: _At, n: int, f: dict, q: int, seen: set[int]) -> Follower:
    """The ``n``-th ``[[follower]]`` table (0-based), named by its id once that is known;
    ``seen``: the ids of the followers before it."""
    label = f"follower #{n + 1}"
    if "id" in f:
        fid = fields.integer(at(f"{label}: id"), f["id"], 1)
        label = f"follower {fid}"
    _check_keys(at, label, f, _FOLLOWER, {"id", "A", "B", "C"})
    if fid in seen:
        raise at.err(f"{label}: id", f"duplicate follower id {fid}")
    A = fields.square(at(f"{label}: A"), f["A"])
    ni = A.shape[0]
    B = fields.matrix(at(f"{label}: B"), f["B"], (ni, "m"))
    C = fields.matrix(at(f"{label}: C"), f["C"], (q, ni))
    m = B.shape[1]
    K1 = fields.matrix(at(f"{label}: K1"), f["K1"], (m, ni)) if "K1" in f else None
    K3 = fields.matrix(at(f"{label}: K3"), f["K3"], (ni, q)) if "K3" in f else None
    x = fields.vector(at(f"{label}: x"), f["x"], ni, nonnegative=True) if "x" in f else None
    return Follower(id=fid, A=A, B=B, C=C, K1=K1, K3=K3, x=x)


def _followers(at: _At, fl: Any, q: int) -> tuple[Follower, ...]:
    """Every ``[[follower]]``, sorted by id; ids unique."""
    followers: list[Follower] = []
    seen: set[int] = set()
    for n, f in enumerate(_tables(at, "follower", fl, "[[follower]]")):
        followers.append(_follower(at, n, f, q, seen))
        seen.add(followers[-1].id)
    return tuple(sorted(followers, key=lambda f: f.id))


def _pairs(at: _At, where: str, value: Any, ids: set[int]) -> list[tuple[int, int]]:
    if not isinstance(value, list):
        raise at.err(where, "expected a list of [i, j] pairs")
    out = []
    for n, pair in enumerate(value):
        if not isinstance(pair, list) or len(pair) != 2 or not all(fields.is_int(v) for v in pair):
            raise at.err(where, f"entry {n} is {pair!r}, expected a pair of follower ids [i, j]")
        i, j = pair
        for v in (i, j):
            if v == 0:
                raise at.err(where, f"entry {n} {pair}: the leader (0) is linked with `leader = [...]`")
            if v not in ids:
                raise at.err(where, f"entry {n} {pair}: unknown agent {v} (followers: {sorted(ids)})")
        if i == j:
            raise at.err(where, f"entry {n} {pair}: self-loop")
        out.append((i, j))
    return out


def _graph(at: _At, n: int, g: dict, ids: set[int], taken: set[str]) -> Graph:
    """The ``n``-th ``[[graph]]`` table (0-based); ``taken``: the names of the graphs before it."""
    label = f"graph #{n + 1}"
    if "name" in g:
        label = f"graph {fields.name(at(f'{label}: name'), g['name'])!r}"
    _check_keys(at, label, g, {"name", "edges", "arcs", "leader"}, {"name", "leader"})
    gname = g["name"]
    if gname in taken:
        raise at.err(f"{label}: name", f"duplicate graph name {gname!r}")
    arcs: set[tuple[int, int]] = set()
    for i, j in _pairs(at, f"{label}: edges", g.get("edges", []), ids):
        if (j, i) in arcs or (i, j) in arcs:
            raise at.err(f"{label}: edges", f"edge [{i}, {j}] given twice")
        arcs.update({(i, j), (j, i)})
    for i, j in _pairs(at, f"{label}: arcs", g.get("arcs", []), ids):
        if (i, j) in arcs:
            raise at.err(f"{label}: arcs", f"arc [{i}, {j}] already given (as an edge or arc)")
        arcs.add((i, j))
    lead = g["leader"]
    if not isinstance(lead, list) or not all(fields.is_int(v) for v in lead):
        raise at.err(f"{label}: leader", f"expected a list of follower ids, found {lead!r}")
    for v in lead:
        if v not in ids:
            raise at.err(f"{label}: leader", f"unknown agent {v} (followers: {sorted(ids)})")
    if len(set(lead)) != len(lead):
        raise at.err(f"{label}: leader", "an id is listed twice")
    return Graph(name=gname, arcs=tuple(sorted(arcs)), leader=tuple(sorted(lead)))


def _graphs(at: _At, gl: Any, ids: set[int]) -> tuple[Graph, ...]:
    graphs: list[Graph] = []
    for n, g in enumerate(_tables(at, "graph", gl, "[[graph]]")):
        graphs.append(_graph(at, n, g, ids, {x.name for x in graphs}))
    return tuple(graphs)


def _switching(at: _At, sw: Any, names: list[str]) -> Switching:
    if not isinstance(sw, dict):
        raise at.err("switching", "expected a table [switching]")
    kind = sw.get("kind", "periodic")
    if kind == "sequence":
        _check_keys(at, "switching", sw, {"kind", "sequence", "dwell"}, {"sequence"})
        order, okey = sw["sequence"], "sequence"
    elif kind in ("periodic", "random"):
        _check_keys(at, "switching", sw, {"kind", "order", "dwell"}, set())
        order, okey = sw.get("order", names), "order"
    else:
        raise at.err("switching: kind", f"must be \"periodic\", \"sequence\" or \"random\", found {kind!r}")
    dwell = fields.integer(at("switching: dwell"), sw.get("dwell", 1), 1)
    if not isinstance(order, list) or not order or not all(isinstance(o, str) for o in order):
        raise at.err(f"switching: {okey}", f"expected a non-empty list of graph names, found {order!r}")
    for o in order:
        if o not in names:
            raise at.err(f"switching: {okey}", f"graph {o!r} is not defined (graphs: {', '.join(names)})")
    return Switching(kind=kind, dwell=dwell, order=tuple(order))


def parse_scenario(data: dict[str, Any], source: str = "<memory>") -> Scenario:
    """Validate a TOML-shaped dict into a ``Scenario``. Raises ``ScenarioError`` naming the field."""
    at = _At(source)
    top = _top(at, data)
    initial_range = _initial(at, data.get("initial", {}))
    leader = _leader(at, data["leader"])
    followers = _followers(at, data["follower"], leader.q)
    graphs = _graphs(at, data["graph"], {f.id for f in followers})
    names = [g.name for g in graphs]
    # without [switching]: every graph in file order, one step each
    switching = _switching(at, data.get("switching", {"kind": "periodic", "dwell": 1, "order": names}), names)
    sc = Scenario(**top, initial_range=initial_range, leader=leader, followers=followers, graphs=graphs,
                  switching=switching, source=source)
    # last: a plan names links and agents, checked against the scenario they belong to
    return sc if "fault" not in data else sc.with_changes(faults=parse_faults(data["fault"], source, sc))


def builtin_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(BUILTIN_PACKAGE).iterdir() if p.name.endswith(".toml"))


def load_scenario(spec: str | Path) -> Scenario:
    """Load a scenario from a file path, or a built-in one by name (``paper``, ...)."""
    path = Path(spec)
    if path.is_file() or (path.exists() and not path.is_dir()):  # also pipes such as /dev/stdin
        text = path.read_text(encoding="utf-8")
        source = str(path)
    elif isinstance(spec, str) and "/" not in spec and not spec.endswith(".toml") and spec in builtin_names():
        text = resources.files(BUILTIN_PACKAGE).joinpath(f"{spec}.toml").read_text(encoding="utf-8")
        source = f"{spec}.toml"
    else:
        raise ScenarioError(str(spec), "no such scenario file, and no built-in scenario of that name "
                            f"(built-ins: {', '.join(builtin_names())})")
    return loads_scenario(text, source)


def loads_scenario(text: str, source: str = "<memory>") -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(source, f"not valid TOML: {e}") from None
    return parse_scenario(data, source)
