"""A placement file: which host runs which process of a distributed run, and how to reach it.

Parsed and validated here, purely (no process started, no socket opened): ``parse_placement``
turns the TOML text into a frozen ``Placement``, ``assign`` places every process of a scenario
on a host. Every problem is a ``ScenarioError`` naming the file, the host and the field. What
only the hosts themselves can answer (does the command prefix work, is the address this host's)
is checked by ``hosts.probe`` before anything starts. The format: deploy/README.md.
"""

from __future__ import annotations

import ipaddress
import re
import shlex
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from poscon.shared.errors import ScenarioError
from poscon.shared.model.scenario import agent_name

MODES = ("mesh", "router")
ROUTERS = ("clock", "process")
DEFAULT_PORT = 7447
HOSTNAME_RE = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")
HOST_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

TOP_KEYS = {"scenario", "design", "faults", "steps", "seed", "out", "run_id", "run", "topology", "hosts", "agents"}
HOST_KEYS = {"run", "address", "python", "workdir", "remote"}
TOPOLOGY_KEYS = {"mode", "router", "router_host", "port", "peer_port"}
AGENT_KEYS = {"clock", "leader", "followers", "spread"}
RUN_KEYS = {"deadline", "window", "rate", "startup_timeout", "sched", "pin_threads", "zenoh_set", "link_timeout",
            "on_agent_loss"}


@dataclass(frozen=True)
class Host:
    """One host: how to run a program there and where its processes listen."""

    name: str
    run: tuple[str, ...]
    """The command prefix (``ssh user@host``, ``ip netns exec NS``; empty: this machine)."""
    address: str
    """The address its processes listen on (and, for the clock's host, the others connect to)."""
    python: str | None
    """The interpreter with poscon installed there; None: the launcher's own."""
    workdir: str | None
    """Where the run's files go there; None: the launcher's run directory (shared files) or a
    fresh directory under /tmp (a remote host)."""
    remote: bool
    """True (default for a prefix starting with ``ssh``): the prefix takes one shell command, and
    files and processes are not this machine's: files are copied, processes killed by pid there."""

    def endpoint(self, port: int) -> str:
        """The Zenoh TCP endpoint on this host's address."""
        return f"tcp/[{self.address}]:{port}" if ":" in self.address else f"tcp/{self.address}:{port}"


@dataclass(frozen=True)
class Topology:
    mode: str
    """``mesh``: every process a peer listening on its host's address; ``router``: agents are
    clients of one router."""
    router: str
    """Router mode: ``clock`` (the clock's session routes) or ``process`` (a router of its own)."""
    router_host: str
    """The host of the router process (``router = "process"``); the clock's host otherwise."""
    port: int
    """The TCP port the clock (mesh, ``router = "clock"``) or the router process listens on; 0: a
    free one, reported by that process once it listens (``launch.bound_endpoint``)."""
    peer_port: int
    """Mesh: agent a (0: the leader, i: follower i) listens on port ``peer_port + a`` of its host,
    and dials the partners of lower id it exchanges states with (``graphs.link_partners``), so
    that a link closed by a cut longer than the lease comes back when the cut heals (Zenoh
    redials an endpoint it was told to connect to; peers that only found each other by gossip
    never link again). 0: free ports and gossip only, no relinking. Router mode: 0, unused."""


@dataclass(frozen=True)
class Placement:
    source: str
    """The file, as named in every message."""
    scenario: str
    """A scenario file (absolute) or a built-in name."""
    design: Path | None
    faults: Path | None
    steps: int | None
    seed: int | None
    out: Path | None
    run_id: str | None
    run: dict[str, Any]
    """The ``[run]`` options as given (checked by the runtime's own records when planned)."""
    hosts: dict[str, Host]
    topology: Topology
    clock: str
    leader: str
    followers: tuple[tuple[int, str], ...]
    """Followers placed explicitly: (id, host), in file order."""
    spread: tuple[str, ...]
    """Hosts the other followers go to, round-robin in id order."""


def _where(source: str, *path: str) -> str:
    return ": ".join([source, *path])


def _table(v: Any, source: str, *path: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ScenarioError(_where(source, *path), f"must be a table, found {type(v).__name__}")
    return v


def _keys(t: dict[str, Any], allowed: Iterable[str], source: str, *path: str) -> None:
    extra = sorted(set(t) - set(allowed))
    if extra:
        raise ScenarioError(_where(source, *path), f"unknown field {extra[0]!r} (allowed: {', '.join(sorted(allowed))})")


def _typed(t: dict[str, Any], key: str, kind: type | tuple[type, ...], source: str, *path: str) -> Any:
    v = t.get(key)
    if v is not None and (not isinstance(v, kind) or (isinstance(v, bool) and kind is int)):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise ScenarioError(_where(source, *path, key), f"must be {names}, found {v!r}")
    return v


def _path(v: str | None, base: Path) -> Path | None:
    return None if v is None else (base / v).resolve()


def check_address(address: Any, source: str, host: str) -> str:
    """An IP address or a host name; ``ScenarioError`` naming the host otherwise."""
    where = _where(source, f"hosts.{host}", "address")
    if not isinstance(address, str) or not address:
        raise ScenarioError(where, f"required: the address this host listens on, found {address!r}")
    try:
        ipaddress.ip_address(address)
    except ValueError:
        if not HOSTNAME_RE.match(address) or address.replace(".", "").isdigit():
            raise ScenarioError(where, f"not an IP address or host name: {address!r}") from None
    return address


def _host(name: str, t: Any, source: str) -> Host:
    if not HOST_NAME_RE.match(name):
        raise ScenarioError(_where(source, f"hosts.{name}"), "a host name is 1-64 of [A-Za-z0-9_.-]")
    t = _table(t, source, f"hosts.{name}")
    _keys(t, HOST_KEYS, source, f"hosts.{name}")
    run = t.get("run", "")
    if isinstance(run, str):
        try:
            prefix = tuple(shlex.split(run))
        except ValueError as e:
            raise ScenarioError(_where(source, f"hosts.{name}", "run"), f"cannot split {run!r}: {e}") from None
    elif isinstance(run, list) and all(isinstance(w, str) and w for w in run):
        prefix = tuple(run)
    else:
        raise ScenarioError(_where(source, f"hosts.{name}", "run"), f"must be a command string or a list of "
                            f"words, found {run!r}")
    remote = _typed(t, "remote", bool, source, f"hosts.{name}")
    if remote is None:
        remote = bool(prefix) and Path(prefix[0]).name == "ssh"
    if remote and not prefix:
        raise ScenarioError(_where(source, f"hosts.{name}", "remote"), "a remote host needs a command prefix (run)")
    return Host(name=name, run=prefix, address=check_address(t.get("address"), source, name),
                python=_typed(t, "python", str, source, f"hosts.{name}"),
                workdir=_typed(t, "workdir", str, source, f"hosts.{name}"), remote=remote)


def _known(host: Any, hosts: dict[str, Host], source: str, *path: str) -> str:
    if host is None:
        raise ScenarioError(_where(source, *path), f"required: the host that runs it (hosts: {', '.join(hosts)})")
    if not isinstance(host, str) or host not in hosts:
        raise ScenarioError(_where(source, *path), f"unknown host {host!r} (hosts: {', '.join(hosts)})")
    return host


def _topology(t: Any, hosts: dict[str, Host], clock: str, source: str) -> Topology:
    t = _table(t, source, "topology")
    _keys(t, TOPOLOGY_KEYS, source, "topology")
    mode = t.get("mode", "mesh")
    if mode not in MODES:
        raise ScenarioError(_where(source, "topology", "mode"), f"must be one of {', '.join(MODES)}, found {mode!r}")
    router = t.get("router", "clock")
    if router not in ROUTERS:
        raise ScenarioError(_where(source, "topology", "router"), f"must be one of {', '.join(ROUTERS)}, "
                            f"found {router!r}")
    if mode == "mesh" and ("router" in t or "router_host" in t):
        raise ScenarioError(_where(source, "topology"), "router and router_host apply to mode = \"router\" only")
    if router != "process" and "router_host" in t:
        raise ScenarioError(_where(source, "topology", "router_host"), "applies to router = \"process\" only")
    router_host = _known(t.get("router_host", clock), hosts, source, "topology", "router_host")
    port = t.get("port", DEFAULT_PORT)
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        # 0: a free port, which the clock (or the router process) reports once it listens
        raise ScenarioError(_where(source, "topology", "port"), f"must be a TCP port in 0..65535 (0: any free "
                            f"one), found {port!r}")
    if mode == "router" and "peer_port" in t:
        raise ScenarioError(_where(source, "topology", "peer_port"), "applies to mode = \"mesh\" only")
    peer_port = t.get("peer_port", port + 1 if mode == "mesh" and port else 0)
    if "peer_port" not in t and peer_port > 65535:
        raise ScenarioError(_where(source, "topology", "peer_port"), f"the agents' ports start at port + 1 = "
                            f"{peer_port} by default, past 65535: give a lower port or a peer_port")
    if isinstance(peer_port, bool) or not isinstance(peer_port, int) or not 0 <= peer_port <= 65535:
        raise ScenarioError(_where(source, "topology", "peer_port"), f"must be a TCP port in 0..65535 (0: free "
                            f"ports, no relinking after a long cut), found {peer_port!r}")
    return Topology(mode=mode, router=router, router_host=router_host, port=port, peer_port=peer_port)


def _followers(t: Any, hosts: dict[str, Host], source: str) -> tuple[tuple[int, str], ...]:
    t = _table(t, source, "agents", "followers")
    out: list[tuple[int, str]] = []
    for host, ids in t.items():
        _known(host, hosts, source, "agents", f"followers.{host}")
        if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            raise ScenarioError(_where(source, "agents", f"followers.{host}"),
                                f"must be a list of follower ids, found {ids!r}")
        out += [(i, host) for i in ids]
    return tuple(out)


def parse_placement(text: str, source: str, base: Path) -> Placement:
    """The placement in ``text`` (TOML); relative paths are relative to ``base``."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(source, f"not valid TOML: {e}") from None
    _keys(doc, TOP_KEYS, source)
    scenario = doc.get("scenario")
    if not isinstance(scenario, str) or not scenario:
        raise ScenarioError(_where(source, "scenario"), "required: a scenario file or a built-in name")
    if scenario.endswith(".toml") or "/" in scenario:
        scenario = str(_path(scenario, base))
    for key in ("design", "faults", "out", "run_id"):
        _typed(doc, key, str, source)
    for key in ("steps", "seed"):
        _typed(doc, key, int, source)
    hosts_t = _table(doc.get("hosts", {}), source, "hosts")
    if not hosts_t:
        raise ScenarioError(_where(source, "hosts"), "required: at least one [hosts.NAME] table")
    hosts = {name: _host(name, t, source) for name, t in hosts_t.items()}
    agents = _table(doc.get("agents", {}), source, "agents")
    _keys(agents, AGENT_KEYS, source, "agents")
    clock = _known(agents.get("clock"), hosts, source, "agents", "clock")
    leader = _known(agents.get("leader"), hosts, source, "agents", "leader")
    spread = agents.get("spread", [])
    if not isinstance(spread, list) or not spread and "spread" in agents:
        raise ScenarioError(_where(source, "agents", "spread"), f"must be a non-empty list of hosts, found {spread!r}")
    for h in spread:
        _known(h, hosts, source, "agents", "spread")
    run = _table(doc.get("run", {}), source, "run")
    _keys(run, RUN_KEYS, source, "run")
    return Placement(source=source, scenario=scenario, design=_path(doc.get("design"), base),
                     faults=_path(doc.get("faults"), base), steps=doc.get("steps"), seed=doc.get("seed"),
                     out=_path(doc.get("out"), base), run_id=doc.get("run_id"), run=dict(run), hosts=hosts,
                     topology=_topology(doc.get("topology", {}), hosts, clock, source), clock=clock,
                     leader=leader, followers=_followers(agents.get("followers", {}), hosts, source),
                     spread=tuple(spread))


def load_placement(path: Path) -> Placement:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ScenarioError(str(path), f"cannot read the placement file: {e.strerror or e}") from None
    return parse_placement(text, str(path), path.resolve().parent)


def assign(pl: Placement, ids: Iterable[int]) -> dict[str, str]:
    """Process name (``clock``, ``leader``, ``follower I``, and ``router`` for a router process)
    -> host name, for a scenario with follower ``ids``: every follower exactly once."""
    ids = list(ids)
    out = {"clock": pl.clock, "leader": pl.leader}
    if pl.topology.mode == "router" and pl.topology.router == "process":
        out["router"] = pl.topology.router_host
    for fid, host in pl.followers:
        where = _where(pl.source, "agents", f"followers.{host}")
        if fid not in ids:
            raise ScenarioError(where, f"unknown agent: the scenario has no follower {fid} (ids: {ids})")
        if f"follower {fid}" in out:
            raise ScenarioError(where, f"follower {fid} is placed twice (also on host {out[f'follower {fid}']!r})")
        out[f"follower {fid}"] = host
    rest = [i for i in ids if f"follower {i}" not in out]
    if rest and not pl.spread:
        raise ScenarioError(_where(pl.source, "agents"), f"followers {rest} are placed nowhere (list them "
                            "under [agents.followers] or give agents.spread)")
    for k, fid in enumerate(rest):
        out[f"follower {fid}"] = pl.spread[k % len(pl.spread)]
    peer_ports(pl, ids)  # a port range past 65535 or over the clock's port ends here
    return out


def peer_ports(pl: Placement, ids: Iterable[int]) -> dict[str, int]:
    """Agent name (``leader``, ``follower I``) -> the port it listens on in a mesh
    (``Topology.peer_port``); empty when the agents take free ports."""
    first = pl.topology.peer_port
    if not first:
        return {}
    ports = {agent_name(a): first + a for a in (0, *ids)}
    where = _where(pl.source, "topology", "peer_port")
    last = max(ports.values())
    if last > 65535:
        raise ScenarioError(where, f"agents listen on ports {first}..{last} (peer_port, by default port + 1, "
                            "plus the agent id), past 65535: give a lower port or peer_port")
    if first <= pl.topology.port <= last:
        raise ScenarioError(where, f"agents listen on ports {first}..{last} (peer_port + agent id), which take "
                            f"the clock's port {pl.topology.port}: move peer_port off it")
    return ports
