"""An in-process stand-in for the Zenoh bus, for unit tests of the state machines: the
``base.Bus`` interface on a shared ``MemoryNetwork``. Its one dispatcher thread delivers every
message and liveliness change in order, as one Zenoh link would, and callbacks never run inside
``put`` (as with Zenoh, a callback may publish without re-entering itself)."""

from __future__ import annotations

import queue
import threading

from poscon.shared.transport.base import CallbackErrors, Keyed, Payload, Presence, Pub


class MemoryNetwork:
    """What MemoryBus instances share: subscriptions, liveliness tokens and the dispatcher."""

    def __init__(self) -> None:
        self._subs: list[tuple[str, Keyed, "MemoryBus"]] = []
        self._watch: list[tuple[str, Presence, "MemoryBus"]] = []
        self._tokens: dict[str, int] = {}
        self._q: "queue.Queue[tuple | None]" = queue.Queue()
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, name="memory-bus", daemon=True)
        self._t.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fn, args, bus = item
            if not bus.closed:
                bus._guard(fn, *args)

    def put(self, key: str, payload: bytes) -> None:
        with self._lock:
            for pat, fn, bus in self._subs:
                if key_matches(pat, key):
                    self._q.put((fn, (key, payload), bus))

    def token(self, key: str, alive: bool) -> None:
        with self._lock:
            self._tokens[key] = self._tokens.get(key, 0) + (1 if alive else -1)
            for pat, fn, bus in self._watch:
                if key_matches(pat, key):
                    self._q.put((fn, (key, alive), bus))

    def add_sub(self, pat: str, fn: Keyed, bus: "MemoryBus") -> None:
        with self._lock:
            self._subs.append((pat, fn, bus))

    def add_watch(self, pat: str, fn: Presence, bus: "MemoryBus") -> None:
        """Watch ``pat``: the tokens alive now are reported first (Zenoh's ``history=True``)."""
        with self._lock:
            self._watch.append((pat, fn, bus))
            for key, n in self._tokens.items():
                if n > 0 and key_matches(pat, key):
                    self._q.put((fn, (key, True), bus))

    def remove(self, bus: "MemoryBus") -> None:
        with self._lock:
            self._subs = [s for s in self._subs if s[2] is not bus]
            self._watch = [w for w in self._watch if w[2] is not bus]

    def shutdown(self) -> None:
        """Stop the dispatcher after what is queued (tests call it at teardown)."""
        self._q.put(None)
        self._t.join(timeout=5)


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh's rule for a key expression ``pattern`` and a concrete ``key``, for the wildcards
    poscon uses: ``*`` is exactly one chunk, ``**`` any number of chunks (zero included)."""
    return _chunks_match(pattern.split("/"), key.split("/"))


def _chunks_match(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    if p[0] == "**":
        return any(_chunks_match(p[1:], k[i:]) for i in range(len(k) + 1))
    return bool(k) and (p[0] == "*" or p[0] == k[0]) and _chunks_match(p[1:], k[1:])


class _MemPub:
    __slots__ = ("_net", "_key")

    def __init__(self, net: MemoryNetwork, key: str) -> None:
        self._net, self._key = net, key

    def put(self, payload: bytes) -> None:
        self._net.put(self._key, bytes(payload))


class MemoryBus(CallbackErrors):
    """The Bus interface on a MemoryNetwork; after ``close`` it receives nothing, not even what
    was queued before."""

    def __init__(self, net: MemoryNetwork) -> None:
        self.net = net
        self.closed = False
        self._tokens: list[str] = []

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
