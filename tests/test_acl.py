"""shared/transport/acl.py: the process names and the access-control list of a --secure run,
from the scenario, as pure data. Who may put, subscribe and declare a token on each key is
checked against Zenoh's own key matching (``zenoh.KeyExpr.includes``) over every concrete key
the runtime uses, and the expected sets are computed from the graphs' arcs here, not with
the module's helpers. Real sessions enforcing the list: tests/test_secure_transport.py."""

from __future__ import annotations

import json

import pytest
import zenoh

from poscon.shared.model.load import load_scenario
from poscon.shared.transport import acl
from poscon.shared.wire import keys
from tests.test_options import loaded_after

R = "run-7"


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


def heard_by(sc, fid: int) -> set[int]:
    """Every agent follower ``fid`` receives from in some graph (0 = leader), from the arcs."""
    return {s for g in sc.graphs for s, r in g.arcs if r == fid} | {0 for g in sc.graphs if fid in g.leader}


def run_keys(sc) -> dict[str, str]:
    """Every concrete key of a run of ``sc`` -> the process that rightfully puts on it (or
    declares it as a token)."""
    graphs = range(len(sc.graphs))
    out = {keys.grant(R): "clock", keys.end(R): "clock", f"{keys.ROOT}/{R}/ctl/rejoin/3": "clock",
           keys.leader(R): "leader", keys.ready(R, 0): "leader", keys.report(R, 0): "leader"}
    for i in sc.ids:
        name = f"follower-{i}"
        out.update({keys.observer(R, i, p): name for p in graphs})
        out.update({keys.record(R, i): name, keys.ready(R, i): name, keys.report(R, i): name})
    return out


def tokens(sc) -> dict[str, str]:
    return {keys.alive_clock(R): "clock", keys.alive_agent(R, 0): "leader",
            **{keys.alive_agent(R, i): f"follower-{i}" for i in sc.ids}}


def allowed(table: dict, name: str, flow: str, message: str, key: str) -> bool:
    """Whether ``table`` (an access_control dict) lets subject ``name`` do ``message`` on
    ``key`` in ``flow``: some rule of a policy naming the subject allows it (Zenoh's semantics
    for a default-deny list with allow rules only)."""
    assert table["default_permission"] == "deny"
    rules = {r["id"]: r for r in table["rules"]}
    subjects = {s["id"] for s in table["subjects"] if name in s["cert_common_names"]}
    for pol in table["policies"]:
        if not subjects & set(pol["subjects"]):
            continue
        for rid in pol["rules"]:
            r = rules[rid]
            assert r["permission"] == "allow"
            if flow in r["flows"] and message in r["messages"] and any(
                    zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"]):
                return True
    return False


def test_the_process_names_are_the_clock_the_leader_and_every_follower(paper):
    assert acl.process_names(paper) == ("clock", "leader", *(f"follower-{i}" for i in sorted(paper.ids)))
    assert acl.agent_name(0) == "leader" and acl.agent_name(12) == "follower-12"
    assert all(acl.NAME_RE.match(n) for n in acl.process_names(paper))
    assert acl.NAME_RE.match("router")  # a router process of its own, where a deployment has one
    assert not any(acl.NAME_RE.match(n) for n in ("follower-0", "follower-01", "follower-", "Clock", "leader ", "x"))


def test_the_list_is_enabled_default_deny_json_able_and_the_same_each_time(paper):
    table = acl.run_acl(paper, R)
    assert table["enabled"] is True and table["default_permission"] == "deny"
    assert json.loads(json.dumps(table)) == table == acl.run_acl(paper, R)
    assert {s["id"] for s in table["subjects"]} == set(acl.process_names(paper))
    assert all(r["permission"] == "allow" for r in table["rules"])
    assert len({r["id"] for r in table["rules"]}) == len(table["rules"])
    zenoh.Config().insert_json5("access_control", json.dumps(table))  # Zenoh's schema accepts it


def test_each_process_may_put_only_on_its_own_keys_and_declare_only_its_own_token(paper):
    table = acl.run_acl(paper, R)
    owners, toks = run_keys(paper), tokens(paper)
    for name in acl.process_names(paper):
        assert {k for k in owners if allowed(table, name, "ingress", "put", k)} == \
               {k for k, o in owners.items() if o == name}, name
        assert {k for k in toks if allowed(table, name, "ingress", "liveliness_token", k)} == \
               {k for k, o in toks.items() if o == name}, name
    # nothing else of the run, and nothing of another run, for anyone
    for name in acl.process_names(paper):
        for key in (keys.leader("run-8"), keys.grant("run-8"), keys.observer("run-8", 3, 0), f"{keys.ROOT}/{R}/x"):
            assert not allowed(table, name, "ingress", "put", key)
        assert not allowed(table, name, "ingress", "delete", keys.observer(R, 3, 0))
        assert not allowed(table, name, "ingress", "query", keys.leader(R))


def test_each_process_may_subscribe_and_receive_only_what_it_needs(paper):
    table = acl.run_acl(paper, R)
    owners = run_keys(paper)
    controls = {keys.grant(R), keys.end(R), f"{keys.ROOT}/{R}/ctl/rejoin/3"}
    for i in paper.ids:
        heard = heard_by(paper, i)
        want = {k for k, o in owners.items() if o in {f"follower-{j}" for j in heard} and "/obs/" in k}
        want |= controls | ({keys.leader(R)} if 0 in heard else set())
        for flow, message in (("ingress", "declare_subscriber"), ("egress", "put")):
            assert {k for k in owners if allowed(table, f"follower-{i}", flow, message, k)} == want, (i, flow)
    assert {k for k in owners if allowed(table, "leader", "egress", "put", k)} == controls
    clock_reads = {keys.leader(R), *(keys.record(R, i) for i in paper.ids),
                   *(keys.ready(R, a) for a in (0, *paper.ids)), *(keys.report(R, a) for a in (0, *paper.ids))}
    assert {k for k in owners if allowed(table, "clock", "egress", "put", k)} == clock_reads
    for sub in (keys.ready_sub(R), keys.report_sub(R), keys.alive_sub(R)):  # the clock's wildcard subscriptions
        assert allowed(table, "clock", "ingress", "declare_subscriber" if "alive" not in sub else
                       "declare_liveliness_subscriber", sub)
    assert not allowed(table, "follower-3", "ingress", "declare_subscriber", keys.ready_sub(R))


def test_everyone_watches_every_token_and_declares_its_subscriptions_to_everyone(paper):
    table = acl.run_acl(paper, R)
    for name in acl.process_names(paper):
        for key in tokens(paper):
            assert allowed(table, name, "egress", "liveliness_token", key)
        assert allowed(table, name, "ingress", "declare_liveliness_subscriber", keys.alive_sub(R))
        assert allowed(table, name, "egress", "declare_subscriber", keys.ready_sub(R))
    assert not allowed(table, "follower-7", "ingress", "liveliness_token", keys.alive_agent(R, 7))  # not of the run


@pytest.mark.parametrize("router", ["clock", "router"])
def test_a_router_may_relay_everything_and_the_others_keep_their_rights(paper, router):
    routed, direct = acl.run_acl(paper, R, router=router), acl.run_acl(paper, R)
    owners = run_keys(paper)
    assert all(allowed(routed, router, "ingress", "put", k) for k in owners)
    assert all(allowed(routed, router, "egress", "put", k) for k in owners)
    assert all(allowed(routed, router, "ingress", "liveliness_token", k) for k in tokens(paper))
    others = [n for n in acl.process_names(paper) if n != router]
    for name in others:
        for k in owners:
            assert allowed(routed, name, "ingress", "put", k) == allowed(direct, name, "ingress", "put", k)
    assert {s["id"] for s in routed["subjects"]} == {*acl.process_names(paper), router}
    assert not allowed(direct, "router", "ingress", "put", keys.grant(R))  # no router: no such rights
    with pytest.raises(ValueError):
        acl.run_acl(paper, R, router="follower-1")


def test_the_wildcards_match_the_keys_of_keys_py():
    obs3 = zenoh.KeyExpr(keys.observer_graphs_sub(R, 3))
    assert all(obs3.includes(zenoh.KeyExpr(keys.observer(R, 3, p))) for p in range(4))
    assert not obs3.includes(zenoh.KeyExpr(keys.observer(R, 31, 0)))
    assert not obs3.includes(zenoh.KeyExpr(keys.observer(R, 2, 3)))
    ctl = zenoh.KeyExpr(keys.ctl_sub(R))
    assert ctl.includes(zenoh.KeyExpr(keys.grant(R))) and ctl.includes(zenoh.KeyExpr(keys.end(R)))
    assert not ctl.includes(zenoh.KeyExpr(keys.leader(R)))
    rec = zenoh.KeyExpr(keys.record_sub(R))
    assert rec.includes(zenoh.KeyExpr(keys.record(R, 9))) and not rec.includes(zenoh.KeyExpr(keys.report(R, 9)))
    every = zenoh.KeyExpr(keys.run_sub(R))
    assert all(every.includes(zenoh.KeyExpr(k)) for k in (keys.leader(R), keys.alive_agent(R, 2), keys.grant(R)))
    assert not every.includes(zenoh.KeyExpr(keys.leader("run-8")))


def test_a_large_generated_scenario_gives_a_list_zenoh_accepts():
    import poscon

    sc = poscon.generate(60, seed=3)
    table = acl.run_acl(sc, R)
    assert len(table["subjects"]) == 62
    zenoh.Config().insert_json5("access_control", json.dumps(table))


def test_the_acl_module_imports_no_zenoh():
    assert not {m for m in loaded_after("import poscon.shared.transport.acl") if m.startswith("zenoh")}
