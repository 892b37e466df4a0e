"""``--secure``: the Zenoh config it builds (TLS files, mTLS, the ACL, tls/ endpoints only) and
real sessions over loopback TLS with real certificates (``poscon certs``): the right identity
communicates; a session without a certificate, or with one of another CA, never links; a session
holding follower 3's certificate delivers nothing it puts on keys that are not follower 3's, and
receives nothing it does not need. Each forged-traffic test runs once without the ACL too, to show
the same traffic does get through then (so the test can fail)."""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import socket
import threading
import time
from pathlib import Path
from typing import Iterator

import pytest
import zenoh

from poscon.coordinator.security import certs
from poscon.shared.errors import ScenarioError
from poscon.shared.model.load import load_scenario
from poscon.shared.transport.acl import process_names, run_acl
from poscon.shared.transport.options import CA_CERT, RuntimeOptions
from poscon.shared.transport.zenoh_bus import SECURE_LOOPBACK_ANY_PORT, ZenohBus, open_bus, zenoh_config
from poscon.shared.wire import keys

R = "sec-1"
WAIT = 20.0
"""Upper bound on waiting for a delivery on loopback (never reached when things work)."""
AFTER = 20
"""Rounds of forged traffic sent after the links it would use are known to be up."""


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


@pytest.fixture(scope="module")
def dirs(tmp_path_factory, paper) -> tuple[Path, Path, Path]:
    """The run's certificate directory, another CA's with the same names, and one holding the
    run's CA certificate and a follower-3 pair of the run's CA that expired yesterday."""
    ours, theirs = tmp_path_factory.mktemp("ours") / "certs", tmp_path_factory.mktemp("theirs") / "certs"
    certs.init(ours, process_names(paper))
    certs.init(theirs, process_names(paper))
    stale = tmp_path_factory.mktemp("stale")
    ca_key, ca = certs.load_ca(ours)
    (stale / CA_CERT).write_bytes((ours / CA_CERT).read_bytes())
    issued = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=3)
    certs.write_pair(stale, "follower-3", *certs.make_leaf("follower-3", ca_key, ca, days=2, now=issued))
    assert certs.status(stale, "follower-3", ca) == certs.EXPIRED
    return ours, theirs, stale


def get(conf: zenoh.Config, path: str):
    return json.loads(conf.get_json(path))


def without_nulls(x):
    """``x`` without the unset (null) fields Zenoh's schema adds when it stores a section."""
    if isinstance(x, dict):
        return {k: without_nulls(v) for k, v in x.items() if v is not None}
    if isinstance(x, list):
        return [without_nulls(v) for v in x]
    return x


def free_tls() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tls/127.0.0.1:{s.getsockname()[1]}"


# -- the config ----------------------------------------------------------------------------------


def test_secure_config_is_mutual_tls_with_the_identitys_files_and_the_acl(dirs, paper):
    d = dirs[0]
    table = run_acl(paper, R)
    conf = zenoh_config(RuntimeOptions(secure=d), identity="follower-3", acl=table)
    tls = get(conf, "transport/link/tls")
    assert tls["root_ca_certificate"] == str(d / CA_CERT) and tls["enable_mtls"] is True
    assert tls["listen_certificate"] == tls["connect_certificate"] == str(d / "follower-3.crt")
    assert tls["listen_private_key"] == tls["connect_private_key"] == str(d / "follower-3.key")
    assert tls["close_link_on_expiration"] is True
    assert without_nulls(get(conf, "access_control")) == table
    assert get(conf, "listen/endpoints") == [SECURE_LOOPBACK_ANY_PORT]
    conf = zenoh_config(RuntimeOptions(secure=d, zenoh_set=(("transport/link/tls/verify_name_on_connect", "false"),)),
                        identity="clock")
    assert get(conf, "transport/link/tls/verify_name_on_connect") is False  # --zenoh-set still goes over it
    assert get(conf, "access_control")["enabled"] is False  # no list given: authenticated only


def test_secure_config_errors_name_the_flag_or_the_file(dirs, tmp_path):
    d = dirs[0]
    with pytest.raises(ScenarioError) as e:
        zenoh_config(RuntimeOptions(secure=d))
    assert e.value.where == f"--secure {d}" and "no identity" in str(e.value)
    with pytest.raises(ScenarioError) as e:
        zenoh_config(RuntimeOptions(secure=d), identity="follower-9")
    assert e.value.where == str(d / "follower-9.crt") and f"poscon certs add {d} --name follower-9" in str(e.value)
    f = tmp_path / "z.json5"
    f.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:7001"] } }', encoding="utf-8")
    with pytest.raises(ScenarioError) as e:
        zenoh_config(RuntimeOptions(secure=d, config=f), identity="clock")
    assert e.value.where == f"--secure {d}" and str(f) in str(e.value) and "tcp/127.0.0.1:7001" in str(e.value)
    with pytest.raises(ScenarioError) as e:  # a router listens on Zenoh's tcp/[::]:7447 unless told otherwise
        zenoh_config(RuntimeOptions(secure=d, mode="router"), identity="clock")
    assert "give --listen tls/HOST:PORT" in str(e.value)
    conf = zenoh_config(RuntimeOptions(secure=d, mode="client", connect=(free_tls(),)), identity="follower-1")
    assert get(conf, "mode") == "client"  # a client listens nowhere: nothing to refuse


# -- real sessions -------------------------------------------------------------------------------


class Inbox:
    """What one session received: (key, payload) samples and liveliness changes."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self.tokens: list[tuple[str, bool]] = []
        self._cv = threading.Condition()

    def on_sample(self, key: str, payload: bytes) -> None:
        with self._cv:
            self.samples.append((key, payload))
            self._cv.notify_all()

    def on_token(self, key: str, alive: bool) -> None:
        with self._cv:
            self.tokens.append((key, alive))
            self._cv.notify_all()

    def keys(self) -> set[str]:
        with self._cv:
            return {k for k, _ in self.samples}

    def alive(self) -> set[str]:
        with self._cv:
            return {k for k, a in self.tokens if a}

    def wait(self, pred, what: str) -> None:
        with self._cv:
            if not self._cv.wait_for(pred, WAIT):
                pytest.fail(f"not received within {WAIT} s: {what}")


def listen(bus: ZenohBus, subs: list[str]) -> Inbox:
    box = Inbox()
    for key in subs:
        bus.subscribe_keyed(key, box.on_sample)
    bus.watch(keys.alive_sub(R), box.on_token)
    return box


def secure(d: Path, **kw) -> RuntimeOptions:
    return RuntimeOptions(secure=d, **kw)


def test_the_right_certificates_communicate_both_ways(dirs, paper):
    d, table = dirs[0], run_acl(paper, R)
    ep = free_tls()
    with open_bus(secure(d, listen=(ep,)), identity="clock", acl=table) as clock, \
            open_bus(secure(d, connect=(ep,)), identity="follower-3", acl=table) as f3:
        at_clock = listen(clock, [keys.ready_sub(R)])
        at_f3 = listen(f3, [keys.grant(R)])
        clock.token(keys.alive_clock(R))
        f3.token(keys.alive_agent(R, 3))
        grant, ready = clock.publisher(keys.grant(R)), f3.publisher(keys.ready(R, 3))
        at_clock.wait(lambda: keys.alive_agent(R, 3) in at_clock.alive(), "follower 3's token at the clock")
        at_f3.wait(lambda: keys.alive_clock(R) in at_f3.alive(), "the clock's token at follower 3")
        for n in range(200):  # until both are matched; a late subscriber misses what came before
            grant.put(b"g")
            ready.put(b"r")
            if at_clock.keys() and at_f3.keys():
                break
            time.sleep(0.01)
        at_clock.wait(lambda: at_clock.keys() == {keys.ready(R, 3)}, "follower 3's ready at the clock")
        at_f3.wait(lambda: at_f3.keys() == {keys.grant(R)}, "the clock's grant at follower 3")


def impostor_options(case: str, dirs: tuple[Path, Path, Path], ep: str) -> tuple[RuntimeOptions, str | None]:
    if case in ("another CA", "expired"):
        return secure(dirs[1] if case == "another CA" else dirs[2], connect=(ep,)), "follower-3"
    return RuntimeOptions(connect=(ep,), listen=("tcp/127.0.0.1:0",)), None


def ca_only(conf: zenoh.Config, ours: Path) -> None:
    """A session that trusts the run's CA (so it would accept the listener) but has no
    certificate of its own to show."""
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ours / CA_CERT)))
    conf.insert_json5("transport/link/tls/enable_mtls", "true")


@pytest.mark.parametrize("case", ["no TLS settings", "the CA but no certificate", "another CA", "expired"])
def test_a_session_without_a_certificate_of_the_runs_ca_never_links(dirs, paper, case):
    ours, table = dirs[0], run_acl(paper, R)
    ep = free_tls()
    opts, identity = impostor_options(case, dirs, ep)
    conf = zenoh_config(opts, identity=identity, acl=table)
    if case == "the CA but no certificate":
        ca_only(conf, ours)
    with open_bus(secure(ours, listen=(ep,)), identity="clock", acl=table) as clock:
        at_clock = listen(clock, [keys.ready_sub(R)])
        intruder = zenoh.open(conf)
        try:
            intruder.liveliness().declare_token(keys.alive_agent(R, 3))
            forged = intruder.declare_publisher(keys.ready(R, 3))
            with open_bus(secure(ours, connect=(ep,)), identity="follower-2", acl=table) as f2:  # the control
                f2.token(keys.alive_agent(R, 2))
                ready = f2.publisher(keys.ready(R, 2))
                at_clock.wait(lambda: keys.alive_agent(R, 2) in at_clock.alive(), "follower 2's token")
                for n in range(1000):
                    forged.put(b"forged")
                    ready.put(b"real")
                    if n >= AFTER and at_clock.keys():
                        break
                    time.sleep(0.005)
            assert at_clock.keys() == {keys.ready(R, 2)}
            assert keys.alive_agent(R, 3) not in at_clock.alive()
            assert intruder.info.peers_zid() == [] and intruder.info.routers_zid() == []  # no link at all
        finally:
            intruder.close()


@contextlib.contextmanager
def three(d: Path, table: dict | None) -> Iterator[tuple[ZenohBus, ZenohBus, ZenohBus, str]]:
    """The clock (listening), follower 1 (listening, connected to the clock) and a session with
    follower 3's certificate connected to both, so every message it sends goes over a direct
    link to each (peers do not relay)."""
    ep_clock, ep_f1 = free_tls(), free_tls()
    with open_bus(secure(d, listen=(ep_clock,)), identity="clock", acl=table) as clock, \
            open_bus(secure(d, listen=(ep_f1,), connect=(ep_clock,)), identity="follower-1", acl=table) as f1, \
            open_bus(secure(d, connect=(ep_clock, ep_f1)), identity="follower-3", acl=table) as f3:
        yield clock, f1, f3, ep_clock


FORGED = [keys.observer(R, 2, 0), keys.observer(R, 2, 1), keys.grant(R), keys.end(R), keys.leader(R),
          keys.ready(R, 2), keys.record(R, 2)]
"""What follower 3's holder puts that is not follower 3's to say."""


def spray(clock: ZenohBus, f3: ZenohBus, at_clock: Inbox, at_f1: Inbox) -> None:
    """Follower 3's holder puts on every FORGED key and on its own ready/3, the clock grants, in
    rounds, until AFTER rounds have passed since both allowed messages arrived (so the forged
    ones had every chance to arrive too)."""
    pubs = [f3.publisher(k) for k in FORGED]
    own, grant = f3.publisher(keys.ready(R, 3)), clock.publisher(keys.grant(R))
    rounds = 0
    for _ in range(1000):
        for p in pubs:
            p.put(b"forged")
        own.put(b"mine")
        grant.put(b"real")
        rounds += keys.ready(R, 3) in at_clock.keys() and (keys.grant(R), b"real") in at_f1.samples
        if rounds >= AFTER:
            return
        time.sleep(0.005)
    pytest.fail("the allowed traffic (follower 3's ready, the clock's grant) did not get through")


def forged_seen(*boxes: Inbox) -> set[str]:
    return {k for b in boxes for k, p in b.samples if p == b"forged"}


@pytest.mark.parametrize("with_acl", [True, False], ids=["acl", "control-without-acl"])
def test_follower_3s_certificate_speaks_only_for_follower_3(dirs, paper, with_acl):
    d = dirs[0]
    table = run_acl(paper, R) if with_acl else None
    with three(d, table) as (clock, f1, f3, _):
        # the rightful receivers: the clock hears leader, ready/*, record/2; follower 1 hears
        # follower 2 (both graphs) and the controls
        at_clock = listen(clock, [keys.leader(R), keys.ready_sub(R), keys.record(R, 2)])
        at_f1 = listen(f1, [keys.observer(R, 2, 0), keys.observer(R, 2, 1), keys.grant(R), keys.end(R)])
        f3.token(keys.alive_agent(R, 3))  # its own: allowed
        f3.token(keys.alive_agent(R, 2))  # follower 2's: not
        at_f1.wait(lambda: keys.alive_agent(R, 3) in at_f1.alive(), "follower 3's token at follower 1 (direct link)")
        at_clock.wait(lambda: keys.alive_agent(R, 3) in at_clock.alive(), "follower 3's token at the clock")
        spray(clock, f3, at_clock, at_f1)  # what follower 3 may say, and the clock's grant, get through
        if with_acl:
            assert forged_seen(at_clock, at_f1) == set()
            assert keys.alive_agent(R, 2) not in at_clock.alive() | at_f1.alive()
        else:  # the same traffic without the list: all of it is believed
            for key in FORGED:
                f3.publisher(key).put(b"forged")
            at_f1.wait(lambda: forged_seen(at_clock, at_f1) == set(FORGED), "the forged traffic without the list")
            assert keys.alive_agent(R, 2) in at_clock.alive()


@pytest.mark.parametrize("with_acl", [True, False], ids=["acl", "control-without-acl"])
def test_follower_3s_certificate_receives_only_what_follower_3_needs(dirs, paper, with_acl):
    d = dirs[0]
    table = run_acl(paper, R) if with_acl else None
    with three(d, table) as (clock, f1, f3, ep_clock):
        with open_bus(secure(d, connect=(ep_clock,)), identity="follower-2", acl=table) as f2:
            # follower 1's state is for its out-neighbours (2 and 4), not for 3; records are the clock's
            snooped = listen(f3, [keys.observer(R, 1, 0), keys.record(R, 1)])
            rightful = listen(f2, [keys.observer(R, 1, 0)])
            at_f1 = listen(f1, [])
            f3.token(keys.alive_agent(R, 3))
            state, rec = f1.publisher(keys.observer(R, 1, 0)), f1.publisher(keys.record(R, 1))
            at_f1.wait(lambda: keys.alive_agent(R, 3) in at_f1.alive(), "follower 3's token at follower 1 (direct link)")
            got = 0
            for _ in range(1000):
                state.put(b"w")
                rec.put(b"rows")
                got += bool(rightful.samples)
                if got >= AFTER and (with_acl or snooped.samples):
                    break
                time.sleep(0.005)
            assert keys.observer(R, 1, 0) in rightful.keys()
            if with_acl:
                assert snooped.samples == []
            else:
                snooped.wait(lambda: snooped.keys() == {keys.observer(R, 1, 0), keys.record(R, 1)},
                             "follower 1's traffic at follower 3 without the list")


def test_through_a_router_clock_follower_3s_certificate_still_speaks_only_for_follower_3(dirs, paper):
    """Router mode (``poscon run`` beyond 20 followers): the clock routes and checks each client's
    ingress, so its relaying rights carry nothing forged to the clients."""
    d, table = dirs[0], run_acl(paper, R, router="clock")
    ep = free_tls()
    with open_bus(secure(d, listen=(ep,), mode="router"), identity="clock", acl=table) as clock, \
            open_bus(secure(d, connect=(ep,), mode="client"), identity="follower-1", acl=table) as f1, \
            open_bus(secure(d, connect=(ep,), mode="client"), identity="follower-3", acl=table) as f3:
        at_clock = listen(clock, [keys.leader(R), keys.ready_sub(R)])
        at_f1 = listen(f1, [keys.observer(R, 2, 0), keys.grant(R), keys.end(R)])
        f3.token(keys.alive_agent(R, 3))
        f3.token(keys.alive_agent(R, 2))
        at_f1.wait(lambda: keys.alive_agent(R, 3) in at_f1.alive(), "follower 3's token at follower 1, routed")
        spray(clock, f3, at_clock, at_f1)
        assert forged_seen(at_clock, at_f1) == set()
        assert keys.alive_agent(R, 2) not in at_clock.alive() | at_f1.alive()


@pytest.mark.parametrize("hosts", [(), ("localhost",)], ids=["no-host", "host-localhost"])
def test_the_connecting_side_checks_the_listeners_name_and_host_adds_it(tmp_path, hosts):
    """Dialling tls/localhost needs a certificate naming localhost (``certs init --host``): the
    default one names IP 127.0.0.1 only, and then nothing links."""
    d = tmp_path / "certs"
    certs.init(d, ["clock", "leader"], hosts=hosts)
    ep = free_tls().replace("127.0.0.1", "localhost")
    with open_bus(secure(d, listen=(ep,)), identity="clock") as rx, \
            open_bus(secure(d, connect=(ep,)), identity="leader") as tx:
        box = listen(rx, ["t/x"])
        tx.token(keys.alive_agent(R, 0))
        pub = tx.publisher("t/x")
        for n in range(60):
            pub.put(b"x")
            time.sleep(0.005)
        if hosts:
            box.wait(lambda: box.keys() == {"t/x"}, "a put over the checked link")
        else:
            assert box.samples == [] and box.alive() == set()


REJECTION_LOG = """
import json, sys, time
from pathlib import Path
from poscon.shared.transport.options import RuntimeOptions
from poscon.shared.transport.zenoh_bus import log_link_rejections, open_bus
ours, theirs, ep = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
log_link_rejections()
log_link_rejections()  # a second call is harmless
with open_bus(RuntimeOptions(listen=(ep,), secure=ours), identity="clock"):
    with open_bus(RuntimeOptions(connect=(ep,), secure=theirs), identity="follower-3"):
        time.sleep(1.0)  # a few connection attempts
"""


def test_a_refused_handshake_shows_in_the_listeners_log(dirs):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", REJECTION_LOG, str(dirs[0]), str(dirs[1]), free_tls()],
                         capture_output=True, text=True, timeout=60, env={"PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()  # Zenoh's logger writes to standard output
    assert lines and all("zenoh_link_tls" in line for line in lines), out.stdout  # TLS warnings only
    assert any("UnknownCA" in line for line in lines), out.stdout
