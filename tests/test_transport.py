"""shared/transport: the in-memory bus (against Zenoh's own key matching), the Zenoh session
config (against a real zenoh.Config), and the Zenoh bus on real sessions over a Unix socket: the
GIL-state pin where it is claimed to act, delivery without it, and the shutdown steps the pin's
safety rests on (gilpin.py's docstring)."""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import threading
from pathlib import Path
from typing import Iterator

import pytest
import zenoh

from poscon.shared.errors import RunError, ScenarioError
from poscon.shared.transport.memory import MemoryBus, MemoryNetwork, key_matches
from poscon.shared.transport.options import RuntimeOptions
from poscon.shared.transport.zenoh_bus import (CONNECT_TIMEOUT_MS, LEASE_MS, LINK_BATCH, LOOPBACK_ANY_PORT,
                                               MAX_MESSAGE_SIZE, ZenohBus, open_bus, zenoh_config)
from poscon.shared.wire import keys

WAIT = 20.0
"""Upper bound on waiting for a delivery on loopback (never reached when things work)."""

# -- the in-memory bus ------------------------------------------------------------------------

R = "run-1"
CONCRETE = [keys.observer(R, 3, 1), keys.observer(R, 12, 0), keys.leader(R), keys.record(R, 2), keys.grant(R),
            keys.end(R), keys.ready(R, 0), keys.report(R, 7), keys.alive_clock(R), keys.alive_agent(R, 5),
            keys.leader("run-2"), keys.alive_agent("run-2", 5), f"{keys.ROOT}/{R}", f"{keys.ROOT}/{R}/alive"]
PATTERNS = [keys.alive_sub(R), keys.ready_sub(R), keys.report_sub(R),  # poscon's subscriptions
            *CONCRETE[:5], f"{keys.ROOT}/{R}/**", f"{keys.ROOT}/*/leader", "poscon/**/agent/5", "**",
            f"{keys.ROOT}/{R}/*", f"{keys.ROOT}/{R}/ctl/*", "poscon/**/alive/**", "*/*/*/obs/*/*"]


@pytest.mark.parametrize("pattern", PATTERNS)
def test_memory_matching_is_zenohs_for_poscons_keys(pattern):
    want = {k for k in CONCRETE if zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(k))}
    assert {k for k in CONCRETE if key_matches(pattern, k)} == want


def test_the_matching_table_has_both_verdicts():
    verdicts = {key_matches(p, k) for p in PATTERNS for k in CONCRETE}
    assert verdicts == {True, False}
    assert key_matches(keys.alive_sub(R), f"{keys.ROOT}/{R}/alive")  # ** is zero chunks too
    assert not key_matches(keys.ready_sub(R), f"{keys.ROOT}/{R}/ready")  # * is exactly one


@pytest.fixture
def net() -> Iterator[MemoryNetwork]:
    n = MemoryNetwork()
    yield n
    n.shutdown()


def collect(bus: MemoryBus, key: str, until: int) -> tuple[list[tuple[str, bytes]], threading.Event]:
    got: list[tuple[str, bytes]] = []
    done = threading.Event()

    def on(k: str, p: bytes) -> None:
        got.append((k, p))
        if len(got) == until:
            done.set()

    bus.subscribe_keyed(key, on)
    return got, done


def test_memory_bus_delivers_in_publication_order_across_keys(net):
    a, b = MemoryBus(net), MemoryBus(net)
    got, done = collect(b, keys.report_sub(R), 200)
    pubs = [a.publisher(keys.report(R, i)) for i in range(3)]
    sent = []
    for n in range(200):
        pubs[n % 3].put(str(n).encode())
        sent.append((keys.report(R, n % 3), str(n).encode()))
    assert done.wait(WAIT)
    assert got == sent


def test_memory_liveliness_reports_present_tokens_then_changes(net):
    a, b, c = MemoryBus(net), MemoryBus(net), MemoryBus(net)
    a.token(keys.alive_agent(R, 1))
    seen: list[tuple[str, bool]] = []
    gone = threading.Event()
    c.watch(keys.alive_sub(R), lambda k, alive: (seen.append((k, alive)), None if alive else gone.set()))
    b.token(keys.alive_clock(R))
    a.close()
    assert gone.wait(WAIT)
    assert seen == [(keys.alive_agent(R, 1), True), (keys.alive_clock(R), True), (keys.alive_agent(R, 1), False)]


def test_a_closed_memory_bus_receives_nothing_not_even_what_was_queued(net):
    a, closed, witness = MemoryBus(net), MemoryBus(net), MemoryBus(net)
    hold, held = threading.Event(), threading.Event()
    witness.subscribe(keys.grant(R), lambda p: (held.set(), hold.wait(WAIT)) if p == b"hold" else None)
    _, done = collect(witness, keys.end(R), 1)
    late, first = collect(closed, keys.grant(R), 1)  # after witness's: dispatched after it
    pub = a.publisher(keys.grant(R))
    pub.put(b"first")
    assert first.wait(WAIT)  # it did receive while open
    pub.put(b"hold")
    assert held.wait(WAIT)  # the dispatcher is busy in witness's callback: what follows is queued
    pub.put(b"queued before close")
    closed.close()
    hold.set()
    pub.put(b"after close")
    a.publisher(keys.end(R)).put(b"sync")  # delivered after everything above
    assert done.wait(WAIT)
    assert late == [(keys.grant(R), b"first")]


def test_callback_errors_reach_on_error_and_delivery_goes_on(net, capfd):
    a, b = MemoryBus(net), MemoryBus(net)
    errors: list[BaseException] = []
    b.on_error = errors.append
    _, done = collect(b, keys.end(R), 1)
    b.subscribe(keys.grant(R), lambda p: 1 / 0)
    a.publisher(keys.grant(R)).put(b"x")
    a.publisher(keys.end(R)).put(b"after")
    assert done.wait(WAIT)
    assert len(errors) == 1 and isinstance(errors[0], ZeroDivisionError)

    b.on_error = None  # nobody to tell: the traceback goes to stderr rather than nowhere
    _, done2 = collect(b, keys.ready_sub(R), 1)
    a.publisher(keys.grant(R)).put(b"y")
    a.publisher(keys.ready(R, 1)).put(b"after")
    assert done2.wait(WAIT)
    assert "ZeroDivisionError" in capfd.readouterr().err


# -- the Zenoh session config (a real zenoh.Config) -------------------------------------------


def get(conf: zenoh.Config, path: str):
    return json.loads(conf.get_json(path))


def test_config_without_a_file_is_poscons_peer():
    conf = zenoh_config(RuntimeOptions())
    assert get(conf, "mode") == "peer"
    assert get(conf, "scouting/multicast/enabled") is False and get(conf, "timestamping/enabled") is False
    assert get(conf, "transport/link/tx/batch_size") == LINK_BATCH == get(conf, "transport/link/rx/buffer_size")
    assert get(conf, "transport/link/rx/max_message_size") == MAX_MESSAGE_SIZE
    assert get(conf, "listen/endpoints") == [LOOPBACK_ANY_PORT]  # peers do not relay: reachable directly
    assert get(conf, "connect/endpoints") == []
    assert get(conf, "transport/link/tx/lease") == LEASE_MS == 2000 and get(conf, "transport/link/tx/keep_alive") == 4
    assert get(conf, "access_control")["enabled"] is False  # nothing of --secure without it
    assert get(conf, "transport/link/tls")["enable_mtls"] is None


def test_the_lease_is_poscons_unless_the_file_or_a_zenoh_set_says_otherwise(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{ transport: { link: { tx: { lease: 5000, keep_alive: 5 } } } }", encoding="utf-8")
    conf = zenoh_config(RuntimeOptions(config=f))
    assert (get(conf, "transport/link/tx/lease"), get(conf, "transport/link/tx/keep_alive")) == (5000, 5)
    f.write_text("{ mode: 'peer' }", encoding="utf-8")
    assert get(zenoh_config(RuntimeOptions(config=f)), "transport/link/tx/lease") == LEASE_MS
    conf = zenoh_config(RuntimeOptions(zenoh_set=(("transport/link/tx/lease", "1000"),)))
    assert (get(conf, "transport/link/tx/lease"), get(conf, "transport/link/tx/keep_alive")) == (1000, 4)


@pytest.mark.parametrize("mode, qos", [("peer", True), ("client", False), ("router", False)])
def test_router_topologies_run_without_qos_unless_a_file_or_a_zenoh_set_says(mode, qos, tmp_path):
    assert get(zenoh_config(RuntimeOptions(mode=mode)), "transport/unicast/qos/enabled") is qos
    f = tmp_path / "z.json5"
    f.write_text(f"{{ mode: '{mode}' }}", encoding="utf-8")
    assert get(zenoh_config(RuntimeOptions(config=f)), "transport/unicast/qos/enabled") is True  # Zenoh's default
    on = RuntimeOptions(mode=mode, zenoh_set=(("transport/unicast/qos/enabled", "true"),))
    assert get(zenoh_config(on), "transport/unicast/qos/enabled") is True


@pytest.mark.parametrize("mode", ["client", "router"])
def test_only_a_peer_gets_the_default_listen_endpoint(mode):
    assert get(zenoh_config(RuntimeOptions(mode=mode)), "listen/endpoints") == get(zenoh.Config(), "listen/endpoints")


def test_flags_win_over_the_file_for_mode_and_endpoints_and_the_file_over_the_defaults(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("""{ mode: "client", // a JSON5 file, as in deploy/
                      scouting: { multicast: { enabled: true } },
                      transport: { link: { tx: { batch_size: 8192 }, rx: { max_message_size: 999999999 } } },
                      listen: { endpoints: ["tcp/127.0.0.1:7001"] }, connect: { endpoints: ["tcp/127.0.0.1:7002"] } }""",
                 encoding="utf-8")
    conf = zenoh_config(RuntimeOptions(config=f))
    assert get(conf, "mode") == "client"
    assert get(conf, "scouting/multicast/enabled") is True and get(conf, "transport/link/tx/batch_size") == 8192
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7001"] and get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7002"]
    assert get(conf, "transport/link/rx/max_message_size") == MAX_MESSAGE_SIZE  # poscon's cap, always

    conf = zenoh_config(RuntimeOptions(config=f, mode="peer", listen=("tcp/127.0.0.1:7003",),
                                       connect=("tcp/127.0.0.1:7004",)))
    assert get(conf, "mode") == "peer"
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7003"] and get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7004"]

    f.write_text('{ mode: "peer" }', encoding="utf-8")  # a file's peer keeps the file's listen setting
    assert get(zenoh_config(RuntimeOptions(config=f)), "listen/endpoints") == get(zenoh.Config(), "listen/endpoints")


def test_connect_keeps_retrying_and_a_client_waits_for_its_router():
    conf = zenoh_config(RuntimeOptions(mode="client", connect=("tcp/127.0.0.1:7447",)))
    assert get(conf, "connect/timeout_ms") == {"router": -1, "peer": -1, "client": CONNECT_TIMEOUT_MS}
    assert get(conf, "connect/retry")["period_init_ms"] == 20


def test_zenoh_set_goes_over_file_and_defaults_but_under_the_endpoint_flags(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{ transport: { link: { tx: { lease: 10000 } } } }", encoding="utf-8")
    conf = zenoh_config(RuntimeOptions(config=f, listen=("tcp/127.0.0.1:7005",), zenoh_set=(
        ("transport/link/tx/lease", "1500"), ("transport/link/rx/max_message_size", "4096"),
        ("listen/endpoints", "['tcp/127.0.0.1:9']"), ("transport/link/tx/lease", "2500"))))
    assert get(conf, "transport/link/tx/lease") == 2500  # in order: the last one wins
    assert get(conf, "transport/link/rx/max_message_size") == 4096
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7005"]
    conf = zenoh_config(RuntimeOptions(zenoh_set=(("transport/link/tx/batch_size", "4096"), ("mode", "'client'"))))
    assert get(conf, "transport/link/tx/batch_size") == 4096
    assert get(conf, "listen/endpoints") == get(zenoh.Config(), "listen/endpoints")  # a client: no default listen


def test_a_zenoh_set_zenoh_refuses_when_the_config_is_built_is_an_error_naming_the_flag():
    opts = RuntimeOptions()
    object.__setattr__(opts, "zenoh_set", (("transport/link/tx/lease", "[1]"),))  # past the record's own check
    with pytest.raises(ScenarioError) as e:
        zenoh_config(opts)
    assert e.value.where == "--zenoh-set" and "transport/link/tx/lease=[1]" in str(e.value)


# -- the Zenoh bus on real sessions ------------------------------------------------------------


@pytest.fixture
def sock_dir() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="poscon-t-", dir="/tmp"))  # a socket path has at most 107 bytes
    yield d
    shutil.rmtree(d, ignore_errors=True)


@contextlib.contextmanager
def two_buses(sock_dir: Path, pin_threads: bool) -> Iterator[tuple[ZenohBus, ZenohBus]]:
    """A receiver (listening, pinned or not) and a sender connected to it, as two sessions."""
    ep = f"unixsock-stream/{sock_dir / 'rx.sock'}"
    with open_bus(RuntimeOptions(listen=(ep,), pin_threads=pin_threads)) as rx:
        with open_bus(RuntimeOptions(connect=(ep,))) as tx:
            yield rx, tx


_capi = ctypes.PyDLL(None)
_capi.PyGILState_GetThisThreadState.restype = ctypes.c_void_p
_capi.PyInterpreterState_Get.restype = ctypes.c_void_p
_capi.PyInterpreterState_ThreadHead.argtypes = [ctypes.c_void_p]
_capi.PyInterpreterState_ThreadHead.restype = ctypes.c_void_p
_capi.PyThreadState_Next.argtypes = [ctypes.c_void_p]
_capi.PyThreadState_Next.restype = ctypes.c_void_p


def interpreter_thread_states() -> set[int]:
    """Every thread state of this interpreter: the ones finalization clears and frees."""
    out, ts = set(), _capi.PyInterpreterState_ThreadHead(_capi.PyInterpreterState_Get())
    while ts:
        out.add(ts)
        ts = _capi.PyThreadState_Next(ts)
    return out


class Deliveries:
    """What each callback saw: payload, thread, its Python thread state, and whether a
    thread-local value set by an earlier callback on the same thread was still there."""

    def __init__(self, until: bytes) -> None:
        self.rows: list[tuple[bytes, int, int, int | None, bool]] = []
        self.done = threading.Event()
        self._until, self._local = until, threading.local()

    def __call__(self, payload: bytes) -> None:
        if payload == b"probe":
            return
        kept = getattr(self._local, "seen", False)
        self._local.seen = True
        self.rows.append((payload, threading.get_ident(), threading.get_native_id(),
                          _capi.PyGILState_GetThisThreadState(), kept))
        if payload == self._until:
            self.done.set()


def until_matched(tx: ZenohBus, probes: dict[str, threading.Event]) -> None:
    """Publish a probe on each key until the receiver has seen one on every key: its subscribers
    are matched from then on (one that matches late misses what was sent before: field notes)."""
    pubs = {key: tx.publisher(key) for key in probes}
    for _ in range(int(WAIT / 0.02)):
        for key, seen in probes.items():
            if not seen.is_set():
                pubs[key].put(b"probe")
        if all(seen.wait(0.02) for seen in probes.values()):
            return
    pytest.fail(f"no probe reached the receiver on {[k for k, e in probes.items() if not e.is_set()]}")


def probe_aware(fn, probed: threading.Event):
    def cb(p: bytes) -> None:
        if p == b"probe":
            probed.set()
        fn(p)
    return cb


def deliver(rx: ZenohBus, tx: ZenohBus, n: int) -> tuple[Deliveries, Deliveries]:
    """n messages on a plain and on a keyed subscription, both delivered on zenoh's threads."""
    last = b"m%d" % (n - 1)
    plain, keyed = Deliveries(last), Deliveries(last)
    probes = {"t/plain": threading.Event(), "t/keyed/1": threading.Event()}
    rx.subscribe("t/plain", probe_aware(plain, probes["t/plain"]))
    on_keyed = probe_aware(keyed, probes["t/keyed/1"])
    rx.subscribe_keyed("t/keyed/*", lambda _k, p: on_keyed(p))
    until_matched(tx, probes)
    pubs = [tx.publisher(key) for key in probes]
    for i in range(n):
        for pub in pubs:
            pub.put(b"m%d" % i)
    assert plain.done.wait(WAIT) and keyed.done.wait(WAIT)
    return plain, keyed


N_MSG = 12


def test_the_pin_keeps_the_thread_state_of_every_receiving_zenoh_thread(sock_dir):
    with two_buses(sock_dir, pin_threads=True) as (rx, tx):
        assert rx.pin is not None and tx.pin is None
        plain, keyed = deliver(rx, tx, N_MSG)
        states_now = interpreter_thread_states()
        for d in (plain, keyed):
            assert [r[0] for r in d.rows] == [b"m%d" % i for i in range(N_MSG)]
            threads = {r[1] for r in d.rows}
            assert threading.get_ident() not in threads  # delivered on zenoh's threads, not ours
            assert threads <= rx.pin.threads
            by_thread: dict[int, list[tuple]] = {}
            for r in d.rows:
                by_thread.setdefault(r[1], []).append(r)
            assert max(len(v) for v in by_thread.values()) >= 2  # so persistence is actually exercised
            for rows in by_thread.values():
                states = {r[3] for r in rows}
                assert len(states) == 1 and None not in states  # one state, kept between deliveries
                assert all(r[4] for r in rows[1:])  # and the thread's Python objects with it
                assert states <= states_now  # one of the interpreter's states: freed with it


def test_without_the_pin_there_is_none_and_delivery_is_the_same(sock_dir):
    with two_buses(sock_dir, pin_threads=False) as (rx, tx):
        assert rx.pin is None
        plain, keyed = deliver(rx, tx, N_MSG)
        for d in (plain, keyed):
            assert [r[0] for r in d.rows] == [b"m%d" % i for i in range(N_MSG)]
            assert threading.get_ident() not in {r[1] for r in d.rows}


def test_zenoh_callback_errors_reach_on_error(sock_dir):
    with two_buses(sock_dir, pin_threads=True) as (rx, tx):
        errors: list[BaseException] = []
        rx.on_error = errors.append
        probed, after = threading.Event(), threading.Event()

        def failing(p: bytes) -> None:
            if p == b"after":
                after.set()
            elif p != b"probe":
                raise KeyError(p)

        rx.subscribe("t/fail", probe_aware(failing, probed))
        until_matched(tx, {"t/fail": probed})
        pub = tx.publisher("t/fail")
        pub.put(b"boom")
        pub.put(b"after")
        assert after.wait(WAIT)
        assert [type(e) for e in errors] == [KeyError]


def test_close_waits_for_a_running_callback_and_zenoh_threads_outlive_it_idle(sock_dir):
    """gilpin.py's shutdown steps 1 and 2, on a pinned session."""
    with two_buses(sock_dir, pin_threads=True) as (rx, tx):
        entered, release, probed = threading.Event(), threading.Event(), threading.Event()
        log: list[object] = []
        native: set[int] = set()

        def cb(p: bytes) -> None:
            native.add(threading.get_native_id())
            if p == b"block":
                entered.set()
                release.wait(WAIT)
                log.append("callback returned")
            elif p != b"probe":
                log.append(p)

        rx.subscribe("t/x", probe_aware(cb, probed))
        until_matched(tx, {"t/x": probed})
        tx.publisher("t/x").put(b"block")
        assert entered.wait(WAIT)
        closer = threading.Thread(target=lambda: (rx.close(), log.append("close returned")))
        closer.start()
        closer.join(0.5)
        assert closer.is_alive(), "close() returned while a callback was still running"
        release.set()
        closer.join(WAIT)
        assert log == ["callback returned", "close returned"]

        mine, seen = tx.publisher("t/x"), threading.Event()
        tx.subscribe("t/x", lambda p: seen.set() if p == b"late" else None)  # a local witness
        mine.put(b"late")
        assert seen.wait(WAIT)
        assert log == ["callback returned", "close returned"]  # nothing after close
        if not Path("/proc/self/task").is_dir():
            pytest.skip("no /proc/self/task: cannot list this process's threads")
        alive = {int(t) for t in os.listdir("/proc/self/task")}
        assert native and native <= alive  # the pinned threads live on, idle


FINALIZE = textwrap.dedent("""
    import ctypes, os, sys, threading
    from poscon.shared.transport.options import RuntimeOptions
    from poscon.shared.transport.zenoh_bus import open_bus

    ep, pin = f"unixsock-stream/{sys.argv[1]}", sys.argv[2] == "on"
    capi = ctypes.PyDLL(None)
    capi.PyThreadState_GetDict.restype = ctypes.py_object  # ctypes takes it as a new reference,
    capi.Py_IncRef.argtypes = [ctypes.py_object]             # but it is borrowed: add one back
    probed, done = threading.Event(), threading.Event()

    class Sentinel:  # held by a zenoh thread's Python thread state only: freed when it is cleared
        def __del__(self, write=os.write, finalizing=sys.is_finalizing):
            write(2, b"cleared finalizing=%d\\n" % finalizing())

    def cb(p):
        state = capi.PyThreadState_GetDict()
        capi.Py_IncRef(state)
        if "poscon-test" not in state:
            state["poscon-test"] = Sentinel()
        (probed if p == b"probe" else done).set()

    with open_bus(RuntimeOptions(listen=(ep,), pin_threads=pin)) as rx, open_bus(RuntimeOptions(connect=(ep,))) as tx:
        rx.subscribe("t/x", cb)
        pub = tx.publisher("t/x")
        while not probed.wait(0.02):
            pub.put(b"probe")
        for _ in range(20):
            pub.put(b"m")
        done.wait(20)
    # counted once rx is closed: close() waits for running callbacks, and a probe still in flight
    # can pin one more zenoh thread after `done` (seen once in CI: two states cleared, one counted)
    n = len(rx.pin.threads) if rx.pin else 0
    print(n, flush=True)
""")


@pytest.mark.parametrize("pin", ["on", "off"])
def test_pinned_states_live_until_the_interpreter_clears_them_at_exit(pin, sock_dir):
    """gilpin.py's shutdown step 3 in a fresh process: with the pin, each pinned zenoh thread's
    state (and what it holds) is cleared once, during finalization, and the process exits
    cleanly; without it, pyo3 clears a state after every callback."""
    out = subprocess.run([sys.executable, "-c", FINALIZE, str(sock_dir / "f.sock"), pin],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stderr.splitlines()
    assert set(lines) <= {"cleared finalizing=0", "cleared finalizing=1"}, out.stderr  # nothing else: no warning
    if pin == "on":
        assert lines == ["cleared finalizing=1"] * int(out.stdout)
        assert int(out.stdout) >= 1
    else:
        assert lines.count("cleared finalizing=0") >= 2


def test_open_bus_turns_a_session_that_cannot_open_into_a_run_error(sock_dir):
    with pytest.raises(RunError) as e:
        with open_bus(RuntimeOptions(listen=(f"unixsock-stream/{sock_dir / 'no' / 'dir.sock'}",))):
            pass
    assert "cannot open the Zenoh session" in str(e.value) and "dir.sock" in str(e.value)


def test_a_session_says_where_it_really_listens():
    """``listen tcp/127.0.0.1:0`` binds a free port: ``locators()`` names it (the clock prints it
    on its ``listening`` line, for agents started elsewhere)."""
    import re

    from poscon.shared.transport.options import RuntimeOptions
    from poscon.shared.transport.zenoh_bus import open_bus

    with open_bus(RuntimeOptions(listen=("tcp/127.0.0.1:0",), run_id="loc"), locators=True) as bus:
        found = bus.locators()
    assert len(found) == 1 and re.fullmatch(r"tcp/127\.0\.0\.1:\d+", found[0]) and not found[0].endswith(":0"), found
