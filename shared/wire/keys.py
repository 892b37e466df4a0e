"""Every Zenoh key expression poscon uses, built by typed functions. Nothing else writes keys.

Layout (``R`` = run id, ``I`` = agent id, 0 = leader, ``P`` = graph index; ``v3`` = protocol
version, ``messages.VERSION``)::

    poscon/v4/R/obs/I/P          follower I -> its out-neighbours in graph P: ObserverState of a
                                 step k with sigma(k) = P (w_I(k) only)
    poscon/v4/R/leader           leader -> followers with a_i0 = 1 and clock: LeaderBlock
    poscon/v4/R/record/I         follower I -> clock: RecordBlock (x, w, eta, y, u of some steps)
    poscon/v4/R/ctl/grant        clock -> all: Grant (steps allowed, sigma and planned link
                                 faults of each step)
    poscon/v4/R/ctl/end          clock -> all: End (run done or aborted)
    poscon/v4/R/ctl/rejoin/I     clock -> follower I: Rejoin (resume step and held state)
    poscon/v4/R/ready/I          agent -> clock: Ready (subscribed, and sees its peers)
    poscon/v4/R/seen/I           agent -> clock: Seen (a rejoining follower's token is seen)
    poscon/v4/R/report/I         agent -> clock: Report (drop counts, at the end)
    poscon/v4/R/alive/clock      liveliness token of the clock
    poscon/v4/R/alive/agent/I    liveliness token of agent I (one per agent per run)

The run id is in every key, so two runs on one network never deliver to each other. Wildcards
(``*``, ``**``) appear only in the ``*_sub`` functions, i.e. only in subscriptions. Room for later
issues: faults (planned link faults travel in the Grant; ``ctl/...`` can carry more record
types), security (an ACL grants agent I write on ``obs/I/*``, ``record/I``, ``ready/I``,
``report/I`` and nothing else), scale (keys are per agent and per graph: no fan-out to strangers).
"""

from __future__ import annotations

import re

from poscon.shared.errors import ProtocolError
from poscon.shared.wire.messages import VERSION

ROOT = f"poscon/v{VERSION}"
"""The first chunks of every key: a peer of another protocol version shares no key with this one."""
LEADER_ID = 0
RUN_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
"""A run id: one key chunk (no '/', no wildcard), short enough for every key and payload."""


def _run(run_id: str) -> str:
    if not RUN_ID_RE.match(run_id):
        raise ProtocolError("bad_key", f"run id {run_id!r} does not match {RUN_ID_RE.pattern}")
    return f"{ROOT}/{run_id}"


def _agent(agent: int) -> str:
    if isinstance(agent, bool) or not isinstance(agent, int) or agent < 0 or agent >= 2**31:
        raise ProtocolError("bad_key", f"agent id {agent!r} is not an int in [0, 2**31)")
    return str(agent)


def observer(run_id: str, agent: int, graph: int) -> str:
    """Where follower ``agent`` publishes w(k) for the steps k with sigma(k) = ``graph``.

    A follower subscribes only to (j, P) with j a neighbour in graph P, so Zenoh delivers it
    the states of the current neighbours and nothing else (it still checks every message); in a
    run whose plan delays links, to (j, P) for every graph P of each possible neighbour j, since
    a delayed link reads a state of an earlier step, published under that step's graph.
    """
    return f"{_run(run_id)}/obs/{_agent(agent)}/{_agent(graph)}"


def leader(run_id: str) -> str:
    """Where the leader publishes its LeaderBlocks."""
    return f"{_run(run_id)}/leader"


def record(run_id: str, agent: int) -> str:
    """Where follower ``agent`` sends its RecordBlocks to the clock."""
    return f"{_run(run_id)}/record/{_agent(agent)}"


def grant(run_id: str) -> str:
    return f"{_run(run_id)}/ctl/grant"


def end(run_id: str) -> str:
    return f"{_run(run_id)}/ctl/end"


def rejoin(run_id: str, agent: int) -> str:
    """Where the clock answers follower ``agent``'s rejoin."""
    return f"{_run(run_id)}/ctl/rejoin/{_agent(agent)}"


def ready(run_id: str, agent: int) -> str:
    return f"{_run(run_id)}/ready/{_agent(agent)}"


def seen(run_id: str, agent: int) -> str:
    """Where agent ``agent`` says whose (rejoining follower's) token it has seen (``Seen``)."""
    return f"{_run(run_id)}/seen/{_agent(agent)}"


def report(run_id: str, agent: int) -> str:
    return f"{_run(run_id)}/report/{_agent(agent)}"


def alive_clock(run_id: str) -> str:
    return f"{_run(run_id)}/alive/clock"


def alive_agent(run_id: str, agent: int) -> str:
    return f"{_run(run_id)}/alive/agent/{_agent(agent)}"


# -- subscriptions (the only place wildcards appear) -------------------------------------------


def alive_sub(run_id: str) -> str:
    """Every liveliness token of the run (clock and agents)."""
    return f"{_run(run_id)}/alive/**"


def observer_graphs_sub(run_id: str, agent: int) -> str:
    """Every graph's observer key of ``agent``: ``.../obs/I/*``."""
    return f"{_run(run_id)}/obs/{_agent(agent)}/*"


def record_sub(run_id: str) -> str:
    """Every follower's record key."""
    return f"{_run(run_id)}/record/*"


def ctl_sub(run_id: str) -> str:
    """Every control key (grant, end, rejoin/I): ``.../ctl/**``."""
    return f"{_run(run_id)}/ctl/**"


def run_sub(run_id: str) -> str:
    """Every key of the run: ``poscon/vN/R/**``."""
    return f"{_run(run_id)}/**"


def ready_sub(run_id: str) -> str:
    return f"{_run(run_id)}/ready/*"


def seen_sub(run_id: str) -> str:
    return f"{_run(run_id)}/seen/*"


def report_sub(run_id: str) -> str:
    return f"{_run(run_id)}/report/*"


# -- parsing (keys that arrive on wildcard subscriptions) --------------------------------------


def parse_alive(run_id: str, key: str) -> int | None:
    """The agent id of a liveliness key, ``None`` for the clock; ``ProtocolError`` if foreign."""
    base = f"{_run(run_id)}/alive/"
    if not key.startswith(base):
        raise ProtocolError("foreign_run", f"liveliness key {key!r} is not of run {run_id}")
    rest = key[len(base):]
    if rest == "clock":
        return None
    return _parse_tail(rest, "agent/", key)


def parse_agent_key(run_id: str, kind: str, key: str) -> int:
    """The agent id of ``poscon/v4/R/<kind>/I``."""
    base = f"{_run(run_id)}/"
    if not key.startswith(base):
        raise ProtocolError("foreign_run", f"key {key!r} is not of run {run_id}")
    return _parse_tail(key[len(base):], f"{kind}/", key)


def _parse_tail(rest: str, prefix: str, key: str) -> int:
    # a key that arrived on a wildcard subscription: a stranger's, counted as malformed
    if not rest.startswith(prefix):
        raise ProtocolError("malformed", f"unexpected key {key[:120]!r}")
    tail = rest[len(prefix):]
    if not tail.isdigit() or len(tail) > 10 or (len(tail) > 1 and tail[0] == "0"):
        raise ProtocolError("malformed", f"unexpected key {key[:120]!r}")
    return int(tail)
