"""Who may say what in a ``--secure`` run: the process names (certificate common names) and the
Zenoh access-control list of a run, generated from the scenario by pure functions (no zenoh).

Names: ``clock``, ``leader``, ``follower-<i>``; each is the common name of one certificate
(``poscon certs``) and one ACL subject. The list is default deny. For a subject S with

    W(S)  the keys S may put on          R(S)  the keys S may subscribe to
    T(S)  the liveliness tokens S may declare

every process allows, on the links to S: ingress ``put`` on W(S), ``declare_subscriber`` on
R(S), ``liveliness_token`` on T(S); egress ``put`` on R(S) only (nothing S may not read is sent
to it). Everyone may watch ``alive/**`` and may tell everyone what it subscribes to (egress
``declare_subscriber`` on the run's keys: a declaration carries no data, and what then arrives
is checked at ingress). Zenoh checks each message at the process that receives it, so every
process carries the whole list (``run_acl`` is deterministic: all processes build the same one).

    follower i   W: obs/i/*, record/i, ready/i, seen/i, report/i   T: alive/agent/i
                 R: obs/j/* for every possible in-neighbour j, leader if it ever hears it, ctl/**
    leader       W: leader, ready/0, seen/0, report/0               T: alive/agent/0
                 R: ctl/**
    clock        W: ctl/**                                          T: alive/clock
                 R: leader, record/*, ready/*, seen/*, report/*
    everyone     watches alive/** (liveliness subscriber and query)

With a router (``router="clock"``: the clock's session routes and agents are its clients, as
``poscon run`` beyond 20 followers; ``router="router"``: a router process of its own, as
``poscon launch`` can place) every message reaches a client through the router, so a client's
ingress sees the router as the sender of everything: then W, R and T of the router are all of
the run, and the router's own ingress (which checks each sender's W and R) is what stops an
impostor. The router is trusted as the clock is.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Any

from poscon.shared.wire import keys

if TYPE_CHECKING:
    from poscon.shared.model.scenario import Scenario

CLOCK = "clock"
LEADER = "leader"
ROUTER = "router"
"""A router process of its own (not the clock), where a deployment has one."""
NAME_RE = re.compile(r"^(clock|leader|router|follower-[1-9][0-9]{0,9})$")
"""A process name: the common name of its certificate and its ACL subject."""

PUT = ["put"]
WATCH = ["declare_liveliness_subscriber", "liveliness_query"]


def follower_name(fid: int) -> str:
    return f"follower-{fid}"


def agent_name(agent: int) -> str:
    """The process name of agent ``agent`` (0 = the leader)."""
    return LEADER if agent == keys.LEADER_ID else follower_name(agent)


def process_names(sc: Scenario) -> tuple[str, ...]:
    """Every process of a run of ``sc``: clock, leader, then the followers by ascending id."""
    return (CLOCK, LEADER, *(follower_name(i) for i in sorted(sc.ids)))


# -- the list -----------------------------------------------------------------------------------


def permissions(sc: Scenario, run_id: str, *, router: str | None = None) -> dict[str, dict[str, list[str]]]:
    """name -> {"put": W, "subscribe": R, "token": T} (key expressions) for every process of a
    run of ``sc`` with id ``run_id`` (and ``router``, the name of the session that routes, if
    any: ``clock`` or ``router``); see the module docstring."""
    from poscon.shared.model.graphs import possible_neighbours  # numpy: not needed for the names

    if router not in (None, CLOCK, ROUTER):
        raise ValueError(f"router must be None, {CLOCK!r} or {ROUTER!r}, not {router!r}")
    ctl, alive = keys.ctl_sub(run_id), keys.alive_sub(run_id)
    out: dict[str, dict[str, list[str]]] = {}
    out[CLOCK] = {"put": [ctl], "token": [keys.alive_clock(run_id)],
                  "subscribe": [keys.leader(run_id), keys.record_sub(run_id), keys.ready_sub(run_id),
                                keys.seen_sub(run_id), keys.report_sub(run_id)]}
    lead = keys.LEADER_ID
    out[LEADER] = {"put": [keys.leader(run_id), keys.ready(run_id, lead), keys.seen(run_id, lead),
                           keys.report(run_id, lead)],
                   "subscribe": [ctl], "token": [keys.alive_agent(run_id, lead)]}
    for i in sorted(sc.ids):
        heard = possible_neighbours(sc, i)
        out[follower_name(i)] = {
            "put": [keys.observer_graphs_sub(run_id, i), keys.record(run_id, i), keys.ready(run_id, i),
                    keys.seen(run_id, i), keys.report(run_id, i)],
            "subscribe": [*(keys.observer_graphs_sub(run_id, j) for j in heard if j != lead),
                          *([keys.leader(run_id)] if lead in heard else []), ctl],
            "token": [keys.alive_agent(run_id, i)]}
    if router is not None:
        everything = keys.run_sub(run_id)
        out[router] = {"put": [everything], "subscribe": [everything], "token": [alive]}
    return out


def _rule(rid: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def run_acl(sc: Scenario, run_id: str, *, router: str | None = None) -> dict[str, Any]:
    """The ``access_control`` section of every process's Zenoh config for a run of ``sc``:
    default deny, one subject per process (by certificate common name), the rules of
    ``permissions``. A JSON-able dict, equal in every process that builds it."""
    perms = permissions(sc, run_id, router=router)
    rules = [_rule("declare-any", "egress", ["declare_subscriber"], [keys.run_sub(run_id)]),
             _rule("watch", "ingress", WATCH, [keys.alive_sub(run_id)]),
             _rule("watch-out", "egress", [*WATCH, "liveliness_token"], [keys.alive_sub(run_id)])]
    policies = [{"id": "everyone", "rules": [r["id"] for r in rules], "subjects": list(perms)}]
    for name, p in perms.items():
        own = [_rule(f"{name}/put", "ingress", PUT, p["put"]),
               _rule(f"{name}/subscribe", "ingress", ["declare_subscriber"], p["subscribe"]),
               _rule(f"{name}/token", "ingress", ["liveliness_token"], p["token"]),
               _rule(f"{name}/deliver", "egress", PUT, p["subscribe"])]
        rules += own
        policies.append({"id": name, "rules": [r["id"] for r in own], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [{"id": name, "cert_common_names": [name]} for name in perms],
            "policies": policies}
