"""Scenario model: a frozen description of one leader-following experiment, and its TOML loader.

A scenario is loaded and validated once, at start-up, into the frozen records below; everything
downstream (checks, design, simulator, agents) receives it explicitly. Validation errors are
``ScenarioError`` with ``where`` = ``<file>: <section> [<agent>]: <field>``.

Schema (see README "Scenario format" for the long version)::

    name, steps, controller ("state" | "output"), mu (number | "auto"), seed, description
    [initial]   range = [lo, hi]
    [leader]    A (n0 x n0), C (q x n0), x (n0)            -- x optional
    [[follower]] id, A (n x n), B (n x m), C (q x n),       -- K1 (m x n), K3 (n x q), x (n) optional
    [[graph]]   name, edges = [[i, j], ..] (bidirected), arcs = [[from, to], ..] (directed), leader = [..]
    [switching] kind = "periodic" (dwell, order) | "sequence" (sequence, dwell) | "random" (dwell, order)

System matrices may have negative entries: that is for ``poscon check`` to report (Lemma 1), not a
parse error. Initial states and the initial range must be nonnegative (the problem asks for it).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np

from poscon.shared.errors import ScenarioError

Controller = Literal["state", "output"]
SwitchingKind = Literal["periodic", "sequence", "random"]

BUILTIN_PACKAGE = "poscon.shared.model.builtin"


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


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
    extra: dict[str, Any] = field(default_factory=dict)
    """Reserved for later sections (faults); unused keys are rejected at load time."""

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
        return replace(self, **kw)


# ----------------------------------------------------------------------------------------------
# Loading and validation


class _Ctx:
    """Builds error locations: ``file: section: field``."""

    def __init__(self, source: str) -> None:
        self.source = source

    def err(self, where: str, problem: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {where}" if where else self.source, problem)


def _check_keys(ctx: _Ctx, where: str, table: dict, allowed: set[str], required: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ctx.err(where, f"unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")
    missing = sorted(required - set(table))
    if missing:
        raise ctx.err(where, f"missing required key {missing[0]!r}")


def _matrix(ctx: _Ctx, where: str, value: Any, shape: tuple[int | str | None, int | str | None]) -> np.ndarray:
    """A 2-D finite float matrix from nested lists (a bare number is a 1x1 matrix).

    ``shape`` entries: a required size, or a name (or None) for a free one, shown as such in the
    message ("expected shape (2, m) but found (1, 2)")."""
    if isinstance(value, bool):
        raise ctx.err(where, "expected a matrix (list of rows), found a boolean")
    if isinstance(value, (int, float)):
        value = [[value]]
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise ctx.err(where, "expected a matrix written as a list of rows, e.g. [[1, 0], [0, 1]]")
    lengths = {len(r) for r in value}
    if len(lengths) != 1 or 0 in lengths:
        raise ctx.err(where, f"rows have different or zero lengths {sorted(lengths)}")
    for r, row in enumerate(value):
        for c, v in enumerate(row):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ctx.err(where, f"entry [{r}][{c}] is {v!r}, not a number")
            if not math.isfinite(v):
                raise ctx.err(where, f"entry [{r}][{c}] is {v}, not finite")
    a = np.array(value, dtype=float)
    if any(isinstance(s, int) and s != a.shape[i] for i, s in enumerate(shape)):
        shown = ", ".join(str(s) if s is not None else "_" for s in shape)
        raise ctx.err(where, f"expected shape ({shown}) but found {a.shape}")
    return _frozen(a)


def _vector(ctx: _Ctx, where: str, value: Any, length: int, nonnegative: bool) -> np.ndarray:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, list):
        raise ctx.err(where, "expected a list of numbers")
    for c, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ctx.err(where, f"entry [{c}] is {v!r}, not a number")
        if not math.isfinite(v):
            raise ctx.err(where, f"entry [{c}] is {v}, not finite")
        if nonnegative and v < 0:
            raise ctx.err(where, f"entry [{c}] is {v}: initial states must be nonnegative")
    if len(value) != length:
        raise ctx.err(where, f"expected length {length} but found {len(value)}")
    return _frozen(np.array(value, dtype=float))


def _int(ctx: _Ctx, where: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ctx.err(where, f"expected an integer, found {value!r}")
    if value < minimum:
        raise ctx.err(where, f"must be >= {minimum}, found {value}")
    return value


def _str(ctx: _Ctx, where: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ctx.err(where, f"expected a non-empty string, found {value!r}")
    return value


def _pairs(ctx: _Ctx, where: str, value: Any, ids: set[int]) -> list[tuple[int, int]]:
    if not isinstance(value, list):
        raise ctx.err(where, "expected a list of [i, j] pairs")
    out = []
    for n, pair in enumerate(value):
        if (
            not isinstance(pair, list)
            or len(pair) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in pair)
        ):
            raise ctx.err(where, f"entry {n} is {pair!r}, expected a pair of follower ids [i, j]")
        i, j = pair
        for v in (i, j):
            if v == 0:
                raise ctx.err(where, f"entry {n} {pair}: the leader (0) is linked with `leader = [...]`")
            if v not in ids:
                raise ctx.err(where, f"entry {n} {pair}: unknown agent {v} (followers: {sorted(ids)})")
        if i == j:
            raise ctx.err(where, f"entry {n} {pair}: self-loop")
        out.append((i, j))
    return out


_TOP = {"name", "steps", "controller", "mu", "seed", "description", "initial", "leader", "follower",
        "graph", "switching"}
_FOLLOWER = {"id", "A", "B", "C", "K1", "K3", "x"}


def parse_scenario(data: dict[str, Any], source: str = "<memory>") -> Scenario:
    """Validate a TOML-shaped dict into a ``Scenario``. Raises ``ScenarioError`` naming the field."""
    ctx = _Ctx(source)
    _check_keys(ctx, "", data, _TOP, {"name", "leader", "follower", "graph"})
    name = _str(ctx, "name", data["name"])
    steps = _int(ctx, "steps", data.get("steps", 200), 1)
    controller = data.get("controller", "output")
    if controller not in ("state", "output"):
        raise ctx.err("controller", f"must be \"state\" or \"output\", found {controller!r}")
    mu = data.get("mu", "auto")
    if mu != "auto":
        if isinstance(mu, bool) or not isinstance(mu, (int, float)) or not math.isfinite(mu) or mu <= 0:
            raise ctx.err("mu", f"must be a positive number or \"auto\", found {mu!r}")
        mu = float(mu)
    seed = _int(ctx, "seed", data.get("seed", 0), 0)
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ctx.err("description", "expected a string")

    initial = data.get("initial", {})
    if not isinstance(initial, dict):
        raise ctx.err("initial", "expected a table")
    _check_keys(ctx, "initial", initial, {"range"}, set())
    rng = initial.get("range", [0.0, 1.0])
    if (
        not isinstance(rng, list)
        or len(rng) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in rng)
    ):
        raise ctx.err("initial: range", f"expected [lo, hi] with finite numbers, found {rng!r}")
    lo, hi = float(rng[0]), float(rng[1])
    if lo < 0 or hi < lo:
        raise ctx.err("initial: range", f"need 0 <= lo <= hi, found [{lo}, {hi}]")

    ld = data["leader"]
    if not isinstance(ld, dict):
        raise ctx.err("leader", "expected a table [leader]")
    _check_keys(ctx, "leader", ld, {"A", "C", "x"}, {"A", "C"})
    A0 = _matrix(ctx, "leader: A", ld["A"], (None, None))
    if A0.shape[0] != A0.shape[1]:
        raise ctx.err("leader: A", f"must be square, found shape {A0.shape}")
    n0 = A0.shape[0]
    C0 = _matrix(ctx, "leader: C", ld["C"], (None, n0))
    q = C0.shape[0]
    x0 = _vector(ctx, "leader: x", ld["x"], n0, True) if "x" in ld else None
    leader = Leader(A=A0, C=C0, x=x0)

    fl = data["follower"]
    if not isinstance(fl, list) or not fl or not all(isinstance(f, dict) for f in fl):
        raise ctx.err("follower", "expected one or more [[follower]] tables")
    followers: list[Follower] = []
    seen: set[int] = set()
    for n, f in enumerate(fl):
        label = f"follower #{n + 1}"
        if "id" in f:
            fid = _int(ctx, f"{label}: id", f["id"], 1)
            label = f"follower {fid}"
        _check_keys(ctx, label, f, _FOLLOWER, {"id", "A", "B", "C"})
        if fid in seen:
            raise ctx.err(f"{label}: id", f"duplicate follower id {fid}")
        seen.add(fid)
        A = _matrix(ctx, f"{label}: A", f["A"], (None, None))
        if A.shape[0] != A.shape[1]:
            raise ctx.err(f"{label}: A", f"must be square, found shape {A.shape}")
        ni = A.shape[0]
        B = _matrix(ctx, f"{label}: B", f["B"], (ni, "m"))
        C = _matrix(ctx, f"{label}: C", f["C"], (q, ni))
        m = B.shape[1]
        K1 = _matrix(ctx, f"{label}: K1", f["K1"], (m, ni)) if "K1" in f else None
        K3 = _matrix(ctx, f"{label}: K3", f["K3"], (ni, q)) if "K3" in f else None
        x = _vector(ctx, f"{label}: x", f["x"], ni, True) if "x" in f else None
        followers.append(Follower(id=fid, A=A, B=B, C=C, K1=K1, K3=K3, x=x))
    followers.sort(key=lambda f: f.id)
    ids = {f.id for f in followers}

    gl = data["graph"]
    if not isinstance(gl, list) or not gl or not all(isinstance(g, dict) for g in gl):
        raise ctx.err("graph", "expected one or more [[graph]] tables")
    graphs: list[Graph] = []
    for n, g in enumerate(gl):
        label = f"graph #{n + 1}"
        if "name" in g:
            label = f"graph {_str(ctx, f'{label}: name', g['name'])!r}"
        _check_keys(ctx, label, g, {"name", "edges", "arcs", "leader"}, {"name", "leader"})
        gname = g["name"]
        if any(x.name == gname for x in graphs):
            raise ctx.err(f"{label}: name", f"duplicate graph name {gname!r}")
        arcs: set[tuple[int, int]] = set()
        for i, j in _pairs(ctx, f"{label}: edges", g.get("edges", []), ids):
            if (j, i) in arcs or (i, j) in arcs:
                raise ctx.err(f"{label}: edges", f"edge [{i}, {j}] given twice")
            arcs.update({(i, j), (j, i)})
        for i, j in _pairs(ctx, f"{label}: arcs", g.get("arcs", []), ids):
            if (i, j) in arcs:
                raise ctx.err(f"{label}: arcs", f"arc [{i}, {j}] already given (as an edge or arc)")
            arcs.add((i, j))
        lead = g["leader"]
        if not isinstance(lead, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in lead):
            raise ctx.err(f"{label}: leader", f"expected a list of follower ids, found {lead!r}")
        for v in lead:
            if v not in ids:
                raise ctx.err(f"{label}: leader", f"unknown agent {v} (followers: {sorted(ids)})")
        if len(set(lead)) != len(lead):
            raise ctx.err(f"{label}: leader", "an id is listed twice")
        graphs.append(Graph(name=gname, arcs=tuple(sorted(arcs)), leader=tuple(sorted(lead))))
    names = [g.name for g in graphs]

    sw = data.get("switching", {"kind": "periodic", "dwell": 1, "order": names})
    if not isinstance(sw, dict):
        raise ctx.err("switching", "expected a table [switching]")
    kind = sw.get("kind", "periodic")
    if kind == "sequence":
        _check_keys(ctx, "switching", sw, {"kind", "sequence", "dwell"}, {"sequence"})
        order = sw["sequence"]
        okey = "sequence"
    elif kind in ("periodic", "random"):
        _check_keys(ctx, "switching", sw, {"kind", "order", "dwell"}, set())
        order = sw.get("order", names)
        okey = "order"
    else:
        raise ctx.err("switching: kind", f"must be \"periodic\", \"sequence\" or \"random\", found {kind!r}")
    dwell = _int(ctx, "switching: dwell", sw.get("dwell", 1), 1)
    if not isinstance(order, list) or not order or not all(isinstance(o, str) for o in order):
        raise ctx.err(f"switching: {okey}", f"expected a non-empty list of graph names, found {order!r}")
    for o in order:
        if o not in names:
            raise ctx.err(f"switching: {okey}", f"graph {o!r} is not defined (graphs: {', '.join(names)})")
    switching = Switching(kind=kind, dwell=dwell, order=tuple(order))

    return Scenario(
        name=name, steps=steps, controller=controller, mu=mu, seed=seed, initial_range=(lo, hi),
        leader=leader, followers=tuple(followers), graphs=tuple(graphs), switching=switching,
        description=description, source=source,
    )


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


# ----------------------------------------------------------------------------------------------
# Seeded random choices, in one place so that every consumer draws the same numbers.


def initial_states(sc: Scenario, seed: int | None = None) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """x0(0) and every x_i(0): the given ones, the others uniform in ``initial_range``.

    Drawn from ``default_rng([seed, 0])`` in the order leader, then followers by id; a given state
    draws nothing, so adding one explicit state does not change the others.
    """
    rng = np.random.default_rng([sc.seed if seed is None else seed, 0])
    lo, hi = sc.initial_range
    x0 = sc.leader.x if sc.leader.x is not None else rng.uniform(lo, hi, sc.leader.n)
    xs = {f.id: (f.x if f.x is not None else rng.uniform(lo, hi, f.n)) for f in sc.followers}
    return np.array(x0, dtype=float), {k: np.array(v, dtype=float) for k, v in xs.items()}


def switching_signal(sc: Scenario, steps: int | None = None, seed: int | None = None) -> np.ndarray:
    """sigma(k) for k = 0..T-1 as indices into ``sc.graphs`` (int64 array of length T).

    periodic: order[(k // dwell) % len(order)]; sequence: the same over the explicit list;
    random: each dwell block draws uniformly from ``order`` with ``default_rng([seed, 1])``.
    """
    T = sc.steps if steps is None else steps
    sw = sc.switching
    idx = np.array([sc.graph_index(n) for n in sw.order], dtype=np.int64)
    blocks = np.arange(T, dtype=np.int64) // sw.dwell
    if sw.kind == "random":
        rng = np.random.default_rng([sc.seed if seed is None else seed, 1])
        nblocks = int(blocks[-1]) + 1 if T else 0
        choice = idx[rng.integers(0, len(idx), nblocks)]
        return choice[blocks]
    return idx[blocks % len(idx)]


# ----------------------------------------------------------------------------------------------
# Writing (the run record keeps a copy with every seeded random choice written out)


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, np.ndarray):
        return _fmt(v.tolist())
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v)} to TOML")


def dumps_scenario(sc: Scenario, resolve_random: bool = False, steps: int | None = None,
                   seed: int | None = None) -> str:
    """The scenario as TOML. With ``resolve_random``, initial states and sigma are written out."""
    lines = [f"name = {_fmt(sc.name)}"]
    if sc.description:
        lines.append(f"description = {_fmt(sc.description)}")
    lines += [
        f"steps = {steps if steps is not None else sc.steps}",
        f"controller = {_fmt(sc.controller)}",
        f"mu = {_fmt(sc.mu)}",
        f"seed = {seed if seed is not None else sc.seed}",
        "",
        "[initial]",
        f"range = {_fmt(list(sc.initial_range))}",
        "",
    ]
    x0, xs = initial_states(sc, seed) if resolve_random else (sc.leader.x, {f.id: f.x for f in sc.followers})
    lines += ["[leader]", f"A = {_fmt(sc.leader.A)}", f"C = {_fmt(sc.leader.C)}"]
    if x0 is not None:
        lines.append(f"x = {_fmt(x0)}")
    for f in sc.followers:
        lines += ["", "[[follower]]", f"id = {f.id}", f"A = {_fmt(f.A)}", f"B = {_fmt(f.B)}", f"C = {_fmt(f.C)}"]
        if f.K1 is not None:
            lines.append(f"K1 = {_fmt(f.K1)}")
        if f.K3 is not None:
            lines.append(f"K3 = {_fmt(f.K3)}")
        if xs[f.id] is not None:
            lines.append(f"x = {_fmt(xs[f.id])}")
    for g in sc.graphs:
        arcs = set(g.arcs)
        edges = sorted((i, j) for i, j in arcs if i < j and (j, i) in arcs)
        single = sorted((i, j) for i, j in arcs if (j, i) not in arcs)
        lines += ["", "[[graph]]", f"name = {_fmt(g.name)}", f"edges = {_fmt([list(e) for e in edges])}"]
        if single:
            lines.append(f"arcs = {_fmt([list(a) for a in single])}")
        lines.append(f"leader = {_fmt(list(g.leader))}")
    sw = sc.switching
    lines += ["", "[switching]"]
    if resolve_random and sw.kind == "random":
        sig = switching_signal(sc, steps, seed)
        lines += ['kind = "sequence"', "dwell = 1", f"sequence = {_fmt([sc.graphs[p].name for p in sig])}"]
    elif sw.kind == "sequence":
        lines += ['kind = "sequence"', f"dwell = {sw.dwell}", f"sequence = {_fmt(list(sw.order))}"]
    else:
        lines += [f"kind = {_fmt(sw.kind)}", f"dwell = {sw.dwell}", f"order = {_fmt(list(sw.order))}"]
    return "\n".join(lines) + "\n"
