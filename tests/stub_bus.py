"""A bus with no transport: the subscriber callbacks are handed to the caller (``subs``, by key),
and what is published is kept (``puts``, by key) or let go. For driving one agent's state machine
by hand: the unit tests, and ``benchmarks/bench_follower_step.py`` (which keeps nothing, so that
its loop times the agent alone)."""

from __future__ import annotations


class StubPub:
    def __init__(self, box: list[bytes] | None) -> None:
        self.box = box

    def put(self, payload: bytes) -> None:
        if self.box is not None:
            self.box.append(payload)


class StubBus:
    on_error = None

    def __init__(self, keep: bool = True) -> None:
        self.keep = keep
        self.puts: dict[str, list[bytes]] = {}
        self.subs: dict[str, object] = {}

    def publisher(self, key: str) -> StubPub:
        return StubPub(self.puts.setdefault(key, []) if self.keep else None)

    def subscribe(self, key: str, fn) -> None:
        self.subs[key] = fn

    def token(self, key: str) -> None:
        pass

    def watch(self, key: str, fn) -> None:
        pass
