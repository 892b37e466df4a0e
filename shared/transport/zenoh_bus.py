"""The one module that imports zenoh: session config from the shared flags, a narrow bus API.

A ``Bus`` offers exactly what poscon's runtime needs: a publisher per key, callback subscribers,
one liveliness token, and liveliness watching. ``ZenohBus`` is the real one; ``MemoryBus`` is an
in-process stand-in (same interface, one dispatcher thread) for unit tests of the state machines.

Resource rules (field notes): every publisher, subscriber and token is undeclared and the session
closed in ``close()``, which ``open_bus`` calls in ``finally`` -- also when SIGINT/SIGTERM ends a
process (``SignalStop`` turns both into a flag the main loop sees). Exceptions raised inside a
subscriber callback would be printed and swallowed by zenoh: the bus catches them, counts them
and hands them to ``on_error`` so the owner can fail loudly.
"""

from __future__ import annotations

import ctypes
import json
import os
import queue
import signal
import threading
from contextlib import contextmanager
from fnmatch import fnmatchcase
from typing import Callable, Iterator, Protocol

import zenoh

from poscon.shared.cli.options import RuntimeOptions
from poscon.shared.errors import RunError

Payload = Callable[[bytes], None]
Keyed = Callable[[str, bytes], None]
Presence = Callable[[str, bool], None]

MAX_MESSAGE_SIZE = 2 * 1024 * 1024
"""Zenoh-level cap on a message (the codec's own cap is lower)."""

LINK_BATCH = 16384
"""Bytes per Zenoh batch and per link receive buffer (default 65535)."""

CONNECT_TIMEOUT_MS = 30_000
"""How long a client keeps trying to reach its router before the session fails to open."""

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"

ONE_THREAD_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), "
                      "rx: (handover: app), net: (handover: app))")
"""ZENOH_RUNTIME for runtime processes: every zenoh pool hands its tasks over to one app thread.

Measured on 2 cores (deploy/RUNTIME.md): context switches per step fall ~6x against one worker
per pool, because receiving, routing, our callback and sending all run on that one thread."""


class Pub(Protocol):
    def put(self, payload: bytes) -> None: ...


class Bus(Protocol):
    on_error: Callable[[BaseException], None] | None

    def publisher(self, key: str) -> Pub: ...
    def subscribe(self, key: str, fn: Payload) -> None: ...
    def subscribe_keyed(self, key: str, fn: Keyed) -> None: ...
    def token(self, key: str) -> None: ...
    def watch(self, key: str, fn: Presence) -> None: ...
    def close(self) -> None: ...


def zenoh_config(opts: RuntimeOptions) -> "zenoh.Config":
    """The session config: the file (if any), then mode and endpoints from the flags.

    Without a file: multicast scouting off (runs are joined by explicit endpoints, gossip links
    the peers), and a peer with no ``--listen`` listens on a free loopback port so that other
    peers can reach it directly -- since Zenoh 1.9 peers do not relay for each other.
    """
    conf = zenoh.Config.from_file(str(opts.config)) if opts.config is not None else zenoh.Config()
    if opts.mode is not None or opts.config is None:
        conf.insert_json5("mode", json.dumps(opts.mode or "peer"))
    mode = json.loads(conf.get_json("mode"))
    if opts.config is None:
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("timestamping/enabled", "false")
        # poscon's messages are small (w: ~60 bytes; blocks: a few kB): 16 kB batches instead of
        # 64 kB cut the buffers of every link, which matters in a mesh of 50 peers.
        conf.insert_json5("transport/link/tx/batch_size", str(LINK_BATCH))
        conf.insert_json5("transport/link/rx/buffer_size", str(LINK_BATCH))
    conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_SIZE))
    # Tuning hook for measurements (documented in deploy/RUNTIME.md): {"config/path": value, ...}.
    for path, value in json.loads(os.environ.get("POSCON_ZENOH_SET", "{}")).items():
        conf.insert_json5(path, json.dumps(value))
    listen = list(opts.listen)
    if not listen and mode == "peer" and opts.config is None:
        listen = [LOOPBACK_ANY_PORT]
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("listen/exit_on_failure", "true")
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
        # A process may start before the one it connects to listens: keep trying (a client
        # would otherwise fail at once), quickly at first; the roll call bounds the wait.
        conf.insert_json5("connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": CONNECT_TIMEOUT_MS}))
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 20, "period_max_ms": 1000, "period_increase_factor": 2}))
    return conf


class _ZPub:
    __slots__ = ("_p",)

    def __init__(self, p: "zenoh.Publisher") -> None:
        self._p = p

    def put(self, payload: bytes) -> None:
        self._p.put(payload)


class ZenohBus:
    """A Bus on one zenoh session. Build with ``open_bus``."""

    def __init__(self, session: "zenoh.Session") -> None:
        self._s = session
        self._live = session.liveliness()
        self._owned: list = []
        self.on_error: Callable[[BaseException], None] | None = None
        self.callback_errors = 0
        self._closed = False
        self._pinned: set[int] = set()

    def _guard(self, fn: Callable, *args) -> None:
        try:
            fn(*args)
        except BaseException as e:  # noqa: BLE001 -- surfaced through on_error, never swallowed
            self._callback_failed(e)

    def _callback_failed(self, e: BaseException) -> None:
        self.callback_errors += 1
        if self.on_error is not None:
            try:
                self.on_error(e)
            except BaseException:  # noqa: BLE001
                pass

    @staticmethod
    def _direct(cb: Callable[["zenoh.Sample"], None]) -> "zenoh.handlers.Callback":
        """Run ``cb`` on the zenoh thread that received the sample (``indirect=False``).

        zenoh-python's default hands every sample to a Python thread of its own per subscriber:
        one more thread wake-up per message, which is most of a step's cost on a busy machine
        (measured: deploy/RUNTIME.md). Our callbacks are short and never block.
        """
        return zenoh.handlers.Callback(cb, indirect=False)

    def _pin_thread_state(self) -> None:
        """Keep the Python thread state of the zenoh thread we are called on, for good.

        A zenoh (Rust) thread has no Python thread state of its own: for every sample, pyo3's
        ``PyGILState_Ensure`` creates one (and mmaps a frame stack for it) and ``PyGILState_Release``
        destroys it (munmap, TLB shoot-down). One extra ``PyGILState_Ensure`` per thread, never
        released, keeps the counter above zero, so that state lives on and the GIL is still
        released after every callback (CPython's documented nesting). Measured: -40 % system
        time per follower step, +14 % steps/s at N = 5 (deploy/RUNTIME.md). Every callback calls
        this first."""
        t = threading.get_ident()
        if t not in self._pinned:
            self._pinned.add(t)
            ctypes.pythonapi.PyGILState_Ensure()

    def publisher(self, key: str) -> Pub:
        p = self._s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._owned.append(p)
        return _ZPub(p)

    def subscribe(self, key: str, fn: Payload) -> None:
        # the hot path: one Python frame per sample (pin, unwrap, call, surface errors)
        pinned, pin, get_ident, failed = self._pinned, self._pin_thread_state, threading.get_ident, self._callback_failed

        def cb(sample: "zenoh.Sample") -> None:
            if get_ident() not in pinned:
                pin()
            try:
                fn(sample.payload.to_bytes())
            except BaseException as e:  # noqa: BLE001 -- surfaced through on_error
                failed(e)

        self._owned.append(self._s.declare_subscriber(key, self._direct(cb)))

    def subscribe_keyed(self, key: str, fn: Keyed) -> None:
        guard, pin = self._guard, self._pin_thread_state

        def cb(sample: "zenoh.Sample") -> None:
            pin()
            guard(fn, str(sample.key_expr), sample.payload.to_bytes())

        self._owned.append(self._s.declare_subscriber(key, self._direct(cb)))

    def token(self, key: str) -> None:
        self._owned.append(self._live.declare_token(key))

    def watch(self, key: str, fn: Presence) -> None:
        """``fn(key, alive)`` for every token matching ``key``: those present now, then changes."""
        guard = self._guard
        PUT = zenoh.SampleKind.PUT

        def cb(sample: "zenoh.Sample") -> None:
            guard(fn, str(sample.key_expr), sample.kind == PUT)

        self._owned.append(self._live.declare_subscriber(key, cb, history=True))

    def zid(self) -> str:
        return str(self._s.zid())

    def close(self) -> None:
        """Undeclare everything (tokens first, so peers see us leave), then close the session."""
        if self._closed:
            return
        self._closed = True
        for r in reversed(self._owned):
            try:
                r.undeclare()
            except Exception:  # noqa: BLE001 -- closing must go on
                pass
        self._owned.clear()
        try:
            self._s.close()
        except Exception:  # noqa: BLE001
            pass


@contextmanager
def open_bus(opts: RuntimeOptions) -> Iterator[ZenohBus]:
    """A ZenohBus for the flags, closed on the way out whatever happens.

    Unless the user chose one, ZENOH_RUNTIME is set to ``ONE_THREAD_RUNTIME`` first (zenoh reads
    it when its first session starts).
    """
    os.environ.setdefault("ZENOH_RUNTIME", ONE_THREAD_RUNTIME)
    try:
        session = zenoh.open(zenoh_config(opts))
    except zenoh.ZError as e:
        raise RunError(f"cannot open the Zenoh session ({opts.mode or 'peer'} mode, listen "
                       f"{list(opts.listen) or '-'}, connect {list(opts.connect) or '-'}): {e}") from None
    bus = ZenohBus(session)
    try:
        yield bus
    finally:
        bus.close()


def apply_sched(policy: str) -> bool:
    """Put this thread (and the threads it starts later) under ``policy``; False where the OS
    has no such policy (not Linux), which changes nothing else. The runtime programs call it
    first thing in ``main`` (``RuntimeOptions.sched``), before zenoh or Rerun start threads;
    ``open_bus`` does not, so a library user's process keeps its policy.

    ``batch`` is SCHED_BATCH: same priority and share of the CPU as normal, but a process woken
    by a message does not preempt the one running. Each agent works ~0.1 ms per wake-up and then
    blocks, so the woken one waits at most that long, and no agent is interrupted mid-step with
    its caches cold on return. Measured at N = 5 on 2 cores, four interleaved sets: medians
    +5 % to +14 % steps/s, involuntary context switches per step 0.18 -> 0.003 (deploy/RUNTIME.md)."""
    want = {"batch": getattr(os, "SCHED_BATCH", None), "normal": getattr(os, "SCHED_OTHER", None)}[policy]
    if want is None or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, want, os.sched_param(0))
    except OSError:
        return False
    return True


def child_environment(base: dict[str, str] | None = None, threads: str | None = ONE_THREAD_RUNTIME) -> dict[str, str]:
    """Environment for a runtime child process (ZENOH_RUNTIME unless the user set one)."""
    env = dict(os.environ if base is None else base)
    if threads and "ZENOH_RUNTIME" not in env:
        env["ZENOH_RUNTIME"] = threads
    return env


class SignalStop:
    """SIGINT and SIGTERM set ``event`` (and ``signum``) instead of killing the main thread mid-call.

    Use as a context manager in ``main``; the previous handlers are restored on exit.
    """

    def __init__(self, event: threading.Event) -> None:
        self.event = event
        self.signum: int | None = None
        self._old: dict[int, object] = {}
        self._also: list[threading.Event] = []

    def also_wake(self, event: threading.Event) -> None:
        """Set ``event`` too on a signal (e.g. the event a main loop waits on)."""
        self._also.append(event)

    def _handler(self, signum: int, _frame: object) -> None:
        self.signum = signum
        self.event.set()
        for e in self._also:
            e.set()

    def __enter__(self) -> "SignalStop":
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *_exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)  # type: ignore[arg-type]


def quiet_gc() -> None:
    """Move everything built at start-up out of the collector's sight and collect rarely: a step
    allocates only short-lived acyclic objects, and each collection costs a step's worth of time
    (measured: -13 % CPU per step)."""
    import gc

    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 20)


# -- in-memory stand-in --------------------------------------------------------------------------


class MemoryNetwork:
    """A shared in-process "network" for MemoryBus instances: one dispatcher thread delivers every
    message and liveliness change in order (like one Zenoh link), callbacks never run inside put."""

    def __init__(self) -> None:
        self._subs: list[tuple[str, Keyed, "MemoryBus"]] = []
        self._watch: list[tuple[str, Presence, "MemoryBus"]] = []
        self._tokens: dict[str, int] = {}
        self._q: "queue.Queue[tuple | None]" = queue.Queue()
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, name="memory-bus", daemon=True)
        self._t.start()
        self.delivered = 0

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fn, args, bus = item
            if not bus.closed:
                bus._guard(fn, *args)
            self.delivered += 1

    def put(self, key: str, payload: bytes) -> None:
        with self._lock:
            for pat, fn, bus in list(self._subs):
                if _match(pat, key):
                    self._q.put((fn, (key, payload), bus))

    def token(self, key: str, alive: bool) -> None:
        with self._lock:
            self._tokens[key] = self._tokens.get(key, 0) + (1 if alive else -1)
            for pat, fn, bus in list(self._watch):
                if _match(pat, key):
                    self._q.put((fn, (key, alive), bus))

    def add_sub(self, pat: str, fn: Keyed, bus: "MemoryBus") -> None:
        with self._lock:
            self._subs.append((pat, fn, bus))

    def add_watch(self, pat: str, fn: Presence, bus: "MemoryBus") -> None:
        with self._lock:
            self._watch.append((pat, fn, bus))
            for key, n in self._tokens.items():
                if n > 0 and _match(pat, key):
                    self._q.put((fn, (key, True), bus))

    def remove(self, bus: "MemoryBus") -> None:
        with self._lock:
            self._subs = [s for s in self._subs if s[2] is not bus]
            self._watch = [w for w in self._watch if w[2] is not bus]

    def shutdown(self) -> None:
        self._q.put(None)
        self._t.join(timeout=5)


def _match(pattern: str, key: str) -> bool:
    """Zenoh-style match for the wildcards poscon uses: ``*`` one chunk, ``**`` any chunks."""
    if "**" in pattern:
        head = pattern.split("**")[0]
        return key.startswith(head)
    p, k = pattern.split("/"), key.split("/")
    return len(p) == len(k) and all(fnmatchcase(kc, pc) if pc == "*" else kc == pc for pc, kc in zip(p, k))


class _MemPub:
    __slots__ = ("_net", "_key")

    def __init__(self, net: MemoryNetwork, key: str) -> None:
        self._net, self._key = net, key

    def put(self, payload: bytes) -> None:
        self._net.put(self._key, bytes(payload))


class MemoryBus:
    """The Bus interface on a MemoryNetwork (tests only; no zenoh involved)."""

    def __init__(self, net: MemoryNetwork) -> None:
        self.net = net
        self.on_error: Callable[[BaseException], None] | None = None
        self.callback_errors = 0
        self.closed = False
        self._tokens: list[str] = []

    _guard = ZenohBus._guard

    def publisher(self, key: str) -> Pub:
        return _MemPub(self.net, key)

    def subscribe(self, key: str, fn: Payload) -> None:
        self.net.add_sub(key, lambda _k, p: fn(p), self)

    def subscribe_keyed(self, key: str, fn: Keyed) -> None:
        self.net.add_sub(key, fn, self)

    def token(self, key: str) -> None:
        self._tokens.append(key)
        self.net.token(key, True)

    def watch(self, key: str, fn: Presence) -> None:
        self.net.add_watch(key, fn, self)

    def close(self) -> None:
        if self.closed:
            return
        for t in self._tokens:
            self.net.token(t, False)
        self.net.remove(self)
        self.closed = True
