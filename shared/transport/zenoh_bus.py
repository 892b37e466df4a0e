"""The one module that imports zenoh: the session config from the shared flags, and ``ZenohBus``,
the ``base.Bus`` on one zenoh session.

Resource rules (field notes): every publisher, subscriber and token is undeclared and the session
closed in ``close()``, which ``open_bus`` calls in ``finally`` -- also when SIGINT/SIGTERM ends a
process (``process.SignalStop`` turns both into a flag the main loop sees).
"""

from __future__ import annotations

import json
import re
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import zenoh

from poscon.shared.errors import RunError, ScenarioError
from poscon.shared.transport.base import CallbackErrors, Keyed, Payload, Presence, Pub
from poscon.shared.transport.gilpin import ThreadStatePin
from poscon.shared.transport.options import CA_CERT, SECURE_PROTOCOL, RuntimeOptions, identity_files

MAX_MESSAGE_SIZE = 2 * 1024 * 1024
OVERSIZE = b""
"""What a subscriber gets instead of a payload over MAX_MESSAGE_SIZE (a malformed record)."""
"""Zenoh-level cap on a message (the codec's own cap is lower)."""

LINK_BATCH = 16384
"""Bytes per Zenoh batch and per link receive buffer (default 65535)."""

CONNECT_TIMEOUT_MS = 30_000
"""How long a client keeps trying to reach its router before the session fails to open."""

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
"""Where a peer without ``--listen`` (and without a config file) listens: a free loopback port."""
SECURE_LOOPBACK_ANY_PORT = f"{SECURE_PROTOCOL}/127.0.0.1:0"
"""``LOOPBACK_ANY_PORT`` of a ``--secure`` session."""

LEASE_MS = 2000
"""Link lease: a peer that sends nothing (not even a keep-alive) for this long is gone, its
liveliness tokens deleted. Zenoh's default, 10 s, is how long a frozen or cut-off process would
go unnoticed (deploy/RUNTIME.md)."""
KEEP_ALIVE = 4
"""Keep-alives per lease (Zenoh's default ratio): one every 500 ms, so one lost is no loss of the link."""


def zenoh_config(opts: RuntimeOptions, *, identity: str | None = None,
                 acl: dict[str, Any] | None = None) -> "zenoh.Config":
    """The session config, in this order (a later step wins over an earlier one):

    1. the ``--config`` file, if any; without one: multicast scouting off (runs are joined by
       explicit endpoints, gossip links the peers), timestamping off, 16 kB link batches, and in
       a router or client session (router topologies) no QoS;
    2. ``--mode`` (without it: the file's mode, else peer), the message size cap (always), and a
       link lease of ``LEASE_MS`` unless the file sets one (a file's lease equal to Zenoh's
       default counts as unset: ``--zenoh-set`` sets any value);
    3. with ``--secure DIR``: mutual TLS with ``identity``'s certificate and key from DIR and
       DIR's CA, and ``acl`` (``acl.run_acl``: the runtime programs always pass one; without it
       the session is authenticated but not access-controlled);
    4. every ``--zenoh-set PATH=VALUE``, in order;
    5. ``--listen`` / ``--connect``. Without a file, a peer with no ``--listen`` listens on a free
       loopback port (``tls/`` under ``--secure``) so that other peers can reach it directly:
       since Zenoh 1.9 peers do not relay for each other. Under ``--secure`` every endpoint of
       the result must be ``tls/``: a file's ``tcp/`` endpoint is an error naming the file.
    """
    conf = zenoh.Config.from_file(str(opts.config)) if opts.config is not None else zenoh.Config()
    if opts.mode is not None or opts.config is None:
        conf.insert_json5("mode", json.dumps(opts.mode or "peer"))
    if opts.config is None:
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("timestamping/enabled", "false")
        # poscon's messages are small (w: ~60 bytes; blocks: a few kB): 16 kB batches instead of
        # 64 kB cut the buffers of every link, which matters in a mesh of 50 peers.
        conf.insert_json5("transport/link/tx/batch_size", str(LINK_BATCH))
        conf.insert_json5("transport/link/rx/buffer_size", str(LINK_BATCH))
        if json.loads(conf.get_json("mode")) in ("router", "client"):
            # poscon sets no priorities: one transmit queue per link instead of Zenoh's eight.
            # Where a router forwards every state (N = 100, 5 interleaved pairs of runs):
            # 103-114 steps/s with QoS, 105-123 without (deploy/RUNTIME.md); a link has QoS only
            # if both ends do, so a peer keeps it
            conf.insert_json5("transport/unicast/qos/enabled", "false")
    conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_SIZE))
    if opts.config is None:
        # Zenoh's shared memory maps a 16 MiB pool into every process that receives a message over
        # 3 kB from a peer of the same host: poscon's messages are smaller, so a stranger's large
        # payloads would only inflate every process (measured: +17 MB each)
        conf.insert_json5("transport/shared_memory/enabled", "false")
    if conf.get_json("transport/link/tx/lease") == zenoh.Config().get_json("transport/link/tx/lease"):
        conf.insert_json5("transport/link/tx/lease", str(LEASE_MS))
        conf.insert_json5("transport/link/tx/keep_alive", str(KEEP_ALIVE))
    if opts.secure is not None:
        _apply_secure(conf, opts.secure, identity, acl)
    apply_zenoh_set(conf, opts.zenoh_set)
    listen = list(opts.listen)
    if not listen and opts.config is None and json.loads(conf.get_json("mode")) == "peer":
        listen = [LOOPBACK_ANY_PORT if opts.secure is None else SECURE_LOOPBACK_ANY_PORT]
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
    if opts.secure is not None:
        _check_tls_endpoints(conf, opts)
    return conf


def _apply_secure(conf: "zenoh.Config", secure: Path, identity: str | None, acl: dict[str, Any] | None) -> None:
    """Mutual TLS as ``identity`` (the same certificate whether this session listens or
    connects: the other side checks it against the CA and the ACL knows it by common name)."""
    if identity is None:
        raise ScenarioError(f"--secure {secure}", "this session has no identity (clock, leader, follower-<i>) "
                            "to pick its certificate by")
    cert, key = identity_files(secure, identity)
    for path, what in ((secure / CA_CERT, "the CA certificate"), (cert, f"the certificate of {identity}"),
                       (key, f"the private key of {identity}")):
        if not path.is_file():
            raise ScenarioError(str(path), f"no such file: {what} (make it with: poscon certs add "
                                f"{secure} --name {identity})")
    tls = {"root_ca_certificate": str(secure / CA_CERT), "enable_mtls": True,
           "listen_certificate": str(cert), "listen_private_key": str(key),
           "connect_certificate": str(cert), "connect_private_key": str(key),
           # a certificate that expires during a run stops being accepted then, not at the next link
           "close_link_on_expiration": True}
    for name, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    if acl is not None:
        conf.insert_json5("access_control", json.dumps(acl))


def _check_tls_endpoints(conf: "zenoh.Config", opts: RuntimeOptions) -> None:
    """Every endpoint this session will use is ``tls/`` (the flags' were checked in the options;
    this catches the file's, ``--zenoh-set``'s and Zenoh's per-mode defaults, e.g. a router's
    ``tcp/[::]:7447``)."""
    mode = json.loads(conf.get_json("mode"))
    for section in ("listen", "connect"):
        raw = json.loads(conf.get_json(f"{section}/endpoints"))
        eps = raw if isinstance(raw, list) else (raw or {}).get(mode, [])  # a per-mode table
        for ep in eps:
            if not str(ep).startswith(f"{SECURE_PROTOCOL}/"):
                source = (f"the --config file {opts.config}" if opts.config is not None else
                          "a --zenoh-set" if opts.zenoh_set else f"Zenoh's default for a {mode}")
                raise ScenarioError(f"--secure {opts.secure}", f"{section} endpoint {ep!r} from {source} is not "
                                    f"{SECURE_PROTOCOL}/HOST:PORT: give --{section} {SECURE_PROTOCOL}/HOST:PORT")


TLS_LOG = "zenoh_link_tls=warn"
"""Zenoh's log filter for ``log_link_rejections``: TLS link warnings only (a refused handshake:
unknown CA, expired certificate, no certificate), not the rest of Zenoh's warnings."""


def log_link_rejections() -> None:
    """Have Zenoh print each refused TLS handshake (a ``--secure`` clock calls this before it
    opens its session, so a stranger's attempts show in its log). Zenoh's logger writes to
    *standard output*, one line per attempt: a reader of the process's output must skip lines
    that are not its own. ``RUST_LOG``, if set, wins. Once per process: later calls do nothing."""
    try:
        zenoh.init_log_from_env_or(TLS_LOG)
    except Exception:  # noqa: BLE001 -- already set up (by an earlier call or by the host program)
        pass


def apply_zenoh_set(conf: "zenoh.Config", pairs: Iterable[tuple[str, str]]) -> None:
    """Insert each ``(path, JSON5 value)`` of ``--zenoh-set`` into ``conf``. Zenoh checks both
    against its schema; a refusal is a ``ScenarioError`` naming the flag."""
    for path, value in pairs:
        try:
            conf.insert_json5(path, value)
        except zenoh.ZError as e:
            why = ("no such Zenoh config path" if "unknown key" in str(e) else
                   f"Zenoh does not accept this value there ({_zenoh_reason(e)}; VALUE is JSON5, "
                   "e.g. 2000, true, 'peer')")
            raise ScenarioError("--zenoh-set", f"{path}={value}: {why}") from None


def check_zenoh_set(pairs: Iterable[tuple[str, str]]) -> None:
    """``apply_zenoh_set`` on a fresh config (the schema is the same with or without a file):
    what ``RuntimeOptions`` calls when built, so a bad pair stops a program before it starts
    anything, not when it opens its session."""
    apply_zenoh_set(zenoh.Config(), pairs)


def _zenoh_reason(e: zenoh.ZError) -> str:
    # The message is a Rust debug dump, 'Json5Err(Message { msg: "...", ... }) at <source>':
    # the last line of msg says what is wrong.
    m = re.search(r'msg: "(.*?)(?<!\\)"', str(e))
    return m.group(1).split("\\n")[-1].strip(" |=") if m else str(e)


class _ZPub:
    __slots__ = ("_p",)

    def __init__(self, p: "zenoh.Publisher") -> None:
        self._p = p

    def put(self, payload: bytes) -> None:
        self._p.put(payload)


class ZenohBus(CallbackErrors):
    """A Bus on one zenoh session. Build with ``open_bus``."""

    def __init__(self, session: "zenoh.Session", pin: ThreadStatePin | None = None) -> None:
        self._s = session
        self._live = session.liveliness()
        self._owned: list = []
        self._closed = False
        self._pin = pin

    @property
    def pin(self) -> ThreadStatePin | None:
        """The GIL-state pin (``gilpin``) every subscriber callback calls first, or None."""
        return self._pin

    def locators(self) -> list[str]:
        """The endpoints this session listens on as bound (a port 0 resolved), from its admin space
        (``open_bus(..., locators=True)``); empty if it cannot tell."""
        try:
            for reply in self._s.get(f"@/{self._s.info.zid()}/*", timeout=2.0):
                if reply.ok is not None:
                    found = json.loads(reply.ok.payload.to_bytes()).get("locators")
                    if found:
                        return [str(x) for x in found]
        except (zenoh.ZError, ValueError, TypeError):
            pass
        return []

    @staticmethod
    def _direct(cb: Callable[["zenoh.Sample"], None]) -> "zenoh.handlers.Callback":
        """Run ``cb`` on the zenoh thread that received the sample (``indirect=False``).

        zenoh-python's default hands every sample to a Python thread of its own per subscriber:
        one more thread wake-up per message, a large part of a step's cost on a busy machine
        (deploy/RUNTIME.md, Performance, item 1). Our callbacks are short and never block.
        """
        return zenoh.handlers.Callback(cb, indirect=False)

    def publisher(self, key: str) -> Pub:
        p = self._s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._owned.append(p)
        return _ZPub(p)

    def subscribe(self, key: str, fn: Payload) -> None:
        # the hot path: one Python frame per sample (pin, unwrap, call, surface errors)
        pin, failed = self._pin, self._callback_failed
        pinned = pin.threads if pin is not None else None
        get_ident = threading.get_ident

        def cb(sample: "zenoh.Sample") -> None:
            if pinned is not None and get_ident() not in pinned:
                pin()
            try:
                payload = sample.payload
                # Zenoh 1.10 delivers payloads over its max_message_size: a huge one is not
                # copied, it is handed on empty (every decoder counts that as malformed)
                fn(payload.to_bytes() if len(payload) <= MAX_MESSAGE_SIZE else OVERSIZE)
            except BaseException as e:  # noqa: BLE001 -- surfaced through on_error
                failed(e)

        self._owned.append(self._s.declare_subscriber(key, self._direct(cb)))

    def subscribe_keyed(self, key: str, fn: Keyed) -> None:
        guard, pin = self._guard, self._pin

        def cb(sample: "zenoh.Sample") -> None:
            if pin is not None:
                pin()
            payload = sample.payload
            guard(fn, str(sample.key_expr), payload.to_bytes() if len(payload) <= MAX_MESSAGE_SIZE else OVERSIZE)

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

    def close(self) -> None:
        """Undeclare everything (tokens first, so peers see us leave), then close the session,
        which returns only once a callback still running has returned (gilpin.py, step 1)."""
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
def open_bus(opts: RuntimeOptions, *, identity: str | None = None, acl: dict[str, Any] | None = None,
             locators: bool = False) -> Iterator[ZenohBus]:
    """A ZenohBus for the flags, closed on the way out whatever happens. It pins the thread states
    of zenoh's threads (``gilpin``) only if ``opts.pin_threads``. ``identity`` (a process name of
    ``acl.py``) and ``acl`` (``acl.run_acl``) matter only under ``opts.secure``: see ``zenoh_config``.
    ``locators``: the session can say where it actually listens (``ZenohBus.locators``; it opens
    Zenoh's read-only admin space, so any session that reaches it can read that too)."""
    conf = zenoh_config(opts, identity=identity, acl=acl)
    if locators:
        conf.insert_json5("adminspace", '{"enabled": true, "permissions": {"read": true, "write": false}}')
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        # Zenoh's message ends with the Rust source location: of no use to the user
        why = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(e)).strip()
        raise RunError(f"cannot open the Zenoh session ({opts.mode or 'peer'} mode, listen "
                       f"{list(opts.listen) or '-'}, connect {list(opts.connect) or '-'}): {why}") from None
    bus = ZenohBus(session, ThreadStatePin() if opts.pin_threads else None)
    try:
        yield bus
    finally:
        bus.close()


