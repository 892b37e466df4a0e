"""Fault plans: what a user breaks on purpose in a run, as frozen records, read and validated once.

A plan is a list of ``[[fault]]`` tables, in a plan file (``load_faults``) or inside a scenario
(``parse_faults``). A link ``[j, i]`` is "i hears j" (a_ij = 1); j = 0 is the leader::

    kind = "drop"       links, both?, from?, to?         the links are absent for steps [from, to)
    kind = "bernoulli"  links, both?, from?, to?, p      each link lost with probability p, every step
    kind = "gilbert"    links, both?, from?, to?, p_enter, p_exit, loss? = 1, loss_good? = 0
                        a good/bad Markov chain per link (good -> bad with p_enter, bad -> good with
                        p_exit, per step), the link lost with probability loss (bad) / loss_good (good)
    kind = "delay"      links, both?, from?, to?, d      i uses w_j(k - d), 1 <= d <= MAX_DELAY
    kind = "crash"      agent, step, restart_after?      follower killed at step k, back at k + r
    kind = "freeze"     agent, step, seconds             follower stopped (SIGSTOP) for s seconds

``links`` is a list of pairs or ``"all"`` (every link of every graph); ``both = true`` adds the
reverse [i, j] of every follower link listed, and a link and its reverse then fail together (one
draw per pair: bidirected drops keep H(k) symmetric). The leader hears no one: a leader link has
no reverse.
``from`` defaults to 0 and ``to`` to the end of the run; a window beyond the run does nothing.
The leader can be neither crashed nor frozen: its state is every follower's reference, and the
clock cannot go on without it.

What a plan does at each step (which links drop, which are delayed, who is absent) is its
realization, drawn from the scenario's seed in ``model.fault_realization``.

Errors are ``ScenarioError`` with ``where`` = ``<file>: fault #<n> (<kind>): <field>``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from poscon.shared.errors import ScenarioError
from poscon.shared.model.fields import integer, is_int, is_number
from poscon.shared.model.scenario import Scenario

MAX_DELAY = 16
"""The largest delay d a plan may ask for: each receiver keeps the last MAX_DELAY states of each
neighbour, so its memory is bounded whatever the plan."""

Link = tuple[int, int]
"""(j, i): follower i hears agent j (j = 0: the leader)."""


@dataclass(frozen=True)
class LinkFault:
    """What every link fault has: which links, and the steps [start, stop) it acts on."""

    number: int
    """1-based position in the plan: names the fault in messages and keys its random stream."""
    links: tuple[Link, ...] | None
    """The selected links, sorted (reverses included for ``both``); None = every link of every graph."""
    both: bool
    """A follower link and its reverse fail together (one random draw per pair)."""
    start: int
    """First step the fault acts on (``from``)."""
    stop: int | None
    """First step it no longer acts on (``to``); None = until the end of the run."""


@dataclass(frozen=True)
class Drop(LinkFault):
    """The links are absent at every step of the window."""

    kind: ClassVar[str] = "drop"


@dataclass(frozen=True)
class Bernoulli(LinkFault):
    """Each link is lost independently with probability ``p`` at each step of the window."""

    kind: ClassVar[str] = "bernoulli"
    p: float = 0.0
    """Loss probability per link and step, in [0, 1]."""


@dataclass(frozen=True)
class Gilbert(LinkFault):
    """Bursty loss (Gilbert-Elliott): per link a two-state chain, good at the window's start."""

    kind: ClassVar[str] = "gilbert"
    p_enter: float = 0.0
    """P(bad at k+1 | good at k), in [0, 1]."""
    p_exit: float = 1.0
    """P(good at k+1 | bad at k), in [0, 1]; bursts last 1/p_exit steps on average."""
    loss: float = 1.0
    """Loss probability in the bad state, in [0, 1]."""
    loss_good: float = 0.0
    """Loss probability in the good state, in [0, 1]."""


@dataclass(frozen=True)
class Delay(LinkFault):
    """i uses w_j(k - d) instead of w_j(k) at each step of the window (w_j(0) when k < d)."""

    kind: ClassVar[str] = "delay"
    d: int = 1
    """Steps of staleness, 1..MAX_DELAY."""


@dataclass(frozen=True)
class Crash:
    """Follower ``agent`` is killed at ``step``: absent (state held, every link into and out of it
    dropped) for steps [step, step + restart_after), or to the end without restart."""

    kind: ClassVar[str] = "crash"
    number: int
    """1-based position in the plan."""
    agent: int
    """The follower's id (never the leader)."""
    step: int
    """The first step it misses."""
    restart_after: int | None
    """Steps until it is restarted (>= 1), or None: it stays dead."""


@dataclass(frozen=True)
class Freeze:
    """Follower ``agent`` is stopped (SIGSTOP) for ``seconds`` of wall time when it reaches ``step``.

    A freeze is a wall-clock event: the planned realization has no absence or drop for it; what it
    costs (late or lost states under ``--link-timeout``) is what the run records."""

    kind: ClassVar[str] = "freeze"
    number: int
    """1-based position in the plan."""
    agent: int
    """The follower's id (never the leader)."""
    step: int
    """The step at which it is stopped."""
    seconds: float
    """How long it stays stopped (> 0)."""


Fault = Drop | Bernoulli | Gilbert | Delay | Crash | Freeze


@dataclass(frozen=True)
class FaultPlan:
    """A validated plan: the faults in file order."""

    faults: tuple[Fault, ...]
    """Every fault, ``faults[n - 1].number == n``."""
    source: str = "<memory>"
    """Where it was read from, for messages."""

    @property
    def has_delays(self) -> bool:
        return any(isinstance(f, Delay) for f in self.faults)

    @property
    def has_crashes(self) -> bool:
        return any(isinstance(f, Crash) for f in self.faults)

    @property
    def freezes(self) -> tuple[Freeze, ...]:
        return tuple(f for f in self.faults if isinstance(f, Freeze))


# ---- parsing -----------------------------------------------------------------------------------

_WINDOW = {"kind", "links", "both", "from", "to"}
_KEYS: dict[str, tuple[set[str], set[str]]] = {
    # kind: (allowed keys, required keys)
    "drop": (_WINDOW, {"links"}),
    "bernoulli": (_WINDOW | {"p"}, {"links", "p"}),
    "gilbert": (_WINDOW | {"p_enter", "p_exit", "loss", "loss_good"}, {"links", "p_enter", "p_exit"}),
    "delay": (_WINDOW | {"d"}, {"links", "d"}),
    "crash": ({"kind", "agent", "step", "restart_after"}, {"agent", "step"}),
    "freeze": ({"kind", "agent", "step", "seconds"}, {"agent", "step", "seconds"}),
}


@dataclass(frozen=True)
class _At:
    """Error locations of one fault: ``at.err("p", ...)`` is ``<file>: fault #3 (bernoulli): p``."""

    label: str

    def where(self, key: str) -> str:
        return f"{self.label}: {key}" if key else self.label

    def err(self, key: str, problem: str) -> ScenarioError:
        return ScenarioError(self.where(key), problem)


def _int(at: _At, t: dict, key: str, minimum: int, default: int | None = None) -> int | None:
    """An integer >= minimum (``fields.integer``), or None where it may be left out."""
    v = t.get(key, default)
    return None if v is None else integer(at.where(key), v, minimum)


def _real(at: _At, t: dict, key: str, default: float, lo: float, hi: float) -> float:
    """A finite number in [lo, hi] (a probability: [0, 1])."""
    v = t.get(key, default)
    if not is_number(v) or not math.isfinite(v):
        raise at.err(key, f"expected a finite number, found {v!r}")
    if not lo <= v <= hi:
        raise at.err(key, f"must be in [{lo:g}, {hi:g}], found {v}")
    return float(v)


def graph_links(sc: Scenario) -> frozenset[Link]:
    """Every link (j, i) of every graph of ``sc``: follower arcs and leader links (0, i)."""
    return frozenset(a for g in sc.graphs for a in g.links)


def _link(at: _At, n: int, pair: Any, ids: frozenset[int], known: frozenset[Link]) -> Link:
    if not isinstance(pair, list) or len(pair) != 2 or not all(is_int(v) for v in pair):
        raise at.err("links", f"entry {n} is {pair!r}, expected a pair of agent ids [j, i] (i hears j)")
    j, i = pair
    if i == 0:
        raise at.err("links", f"entry {n} {pair}: the leader (0) hears no one, so no link ends at 0")
    for v in (j, i):
        if v != 0 and v not in ids:
            raise at.err("links", f"entry {n} {pair}: unknown agent {v} (followers: {sorted(ids)[:20]})")
    if j == i:
        raise at.err("links", f"entry {n} {pair}: self-loop")
    if (j, i) not in known:
        raise at.err("links", f"entry {n} {pair}: the link {j} -> {i} exists in no graph")
    return (j, i)


def _links(at: _At, t: dict, sc: Scenario, both: bool) -> tuple[Link, ...] | None:
    value = t["links"]
    if value == "all":
        return None
    if not isinstance(value, list) or not value:
        raise at.err("links", f'expected "all" or a non-empty list of [j, i] pairs, found {value!r}')
    known, ids = graph_links(sc), frozenset(sc.ids)
    out: set[Link] = set()
    for n, pair in enumerate(value):
        j, i = _link(at, n, pair, ids, known)
        out.add((j, i))
        if both and j != 0:
            if (i, j) not in known:
                raise at.err("both", f"entry {n} {pair}: the reverse link {i} -> {j} exists in no graph")
            out.add((i, j))
    return tuple(sorted(out))


def _window(at: _At, t: dict, sc: Scenario) -> dict[str, Any]:
    """The fields every link fault has, as keyword arguments."""
    start = _int(at, t, "from", 0, 0)
    stop = _int(at, t, "to", 1)
    if stop is not None and stop <= start:
        what = "empty" if stop == start else "reversed"
        raise at.err("to", f"{what} step range [from, to) = [{start}, {stop}): need to > from")
    both = t.get("both", False)
    if not isinstance(both, bool):
        raise at.err("both", f"expected true or false, found {both!r}")
    return dict(links=_links(at, t, sc, both), both=both, start=start, stop=stop)


def _agent(at: _At, t: dict, kind: str, sc: Scenario) -> int:
    v = t["agent"]
    if not is_int(v):
        raise at.err("agent", f"expected a follower id, found {v!r}")
    if v == 0:
        raise at.err("agent", f"a {kind} of the leader (0) is not supported: its state is every "
                              "follower's reference (crash or freeze followers only)")
    if v not in sc.ids:
        raise at.err("agent", f"unknown agent {v} (followers: {list(sc.ids)[:20]})")
    return v


def _fault(at: _At, kind: str, number: int, t: dict, sc: Scenario) -> Fault:
    if kind == "crash":
        return Crash(number=number, agent=_agent(at, t, kind, sc), step=_int(at, t, "step", 0),
                     restart_after=_int(at, t, "restart_after", 1))
    if kind == "freeze":
        agent, step = _agent(at, t, kind, sc), _int(at, t, "step", 0)
        seconds = _real(at, t, "seconds", math.nan, 0.0, math.inf)
        if seconds == 0:
            raise at.err("seconds", "must be > 0, found 0")
        return Freeze(number=number, agent=agent, step=step, seconds=seconds)
    w = _window(at, t, sc)
    if kind == "drop":
        return Drop(number=number, **w)
    if kind == "bernoulli":
        return Bernoulli(number=number, **w, p=_real(at, t, "p", math.nan, 0.0, 1.0))
    if kind == "gilbert":
        return Gilbert(number=number, **w, p_enter=_real(at, t, "p_enter", math.nan, 0.0, 1.0),
                       p_exit=_real(at, t, "p_exit", math.nan, 0.0, 1.0),
                       loss=_real(at, t, "loss", 1.0, 0.0, 1.0),
                       loss_good=_real(at, t, "loss_good", 0.0, 0.0, 1.0))
    d = _int(at, t, "d", 1)
    if d > MAX_DELAY:
        raise at.err("d", f"delay {d} is beyond the maximum MAX_DELAY = {MAX_DELAY}")
    return Delay(number=number, **w, d=d)


def parse_faults(tables: list[dict], source: str, sc: Scenario) -> FaultPlan:
    """Validate ``[[fault]]`` tables (as TOML reads them) against ``sc`` into a ``FaultPlan``.

    Raises ``ScenarioError`` naming the file, the fault (``fault #3 (bernoulli)``) and the field."""
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise ScenarioError(f"{source}: fault", "expected [[fault]] tables")
    faults: list[Fault] = []
    for number, t in enumerate(tables, start=1):
        at = _At(f"{source}: fault #{number}")
        kind = t.get("kind")
        if kind is None:
            raise at.err("", "missing required key 'kind'")
        if kind not in _KEYS:
            raise at.err("kind", f"unknown kind {kind!r} (kinds: {', '.join(sorted(_KEYS))})")
        at = _At(f"{source}: fault #{number} ({kind})")
        allowed, required = _KEYS[kind]
        unknown = sorted(set(t) - allowed)
        if unknown:
            raise at.err(unknown[0], f"unknown key (allowed: {', '.join(sorted(allowed))})")
        missing = sorted(required - set(t))
        if missing:
            raise at.err(missing[0], "missing required key")
        faults.append(_fault(at, kind, number, t, sc))
    return FaultPlan(faults=tuple(faults), source=source)


def loads_faults(text: str, source: str, sc: Scenario) -> FaultPlan:
    """A plan from TOML text: ``[[fault]]`` tables (at least one) and an optional ``description``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(source, f"not valid TOML: {e}") from None
    unknown = sorted(set(data) - {"fault", "description"})
    if unknown:
        raise ScenarioError(f"{source}: {unknown[0]}", "unknown key (a plan holds [[fault]] tables and a description)")
    if not data.get("fault"):
        raise ScenarioError(source, "no [[fault]] tables: a plan needs at least one fault")
    return parse_faults(data["fault"], source, sc)


def load_faults(path: str | Path, sc: Scenario) -> FaultPlan:
    """A plan from a TOML file (see ``loads_faults``)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (FileNotFoundError, IsADirectoryError):
        raise ScenarioError(str(p), "no such fault plan file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(str(p), f"cannot read the fault plan: {e}") from None
    return loads_faults(text, str(p), sc)
