"""The narrow bus interface poscon's runtime needs, shared by the real and the in-memory bus.

A ``Bus`` offers a publisher per key, callback subscribers, one liveliness token, and liveliness
watching; ``zenoh_bus.ZenohBus`` is the real one, ``memory.MemoryBus`` an in-process stand-in for
unit tests of the state machines. Both hand exceptions raised inside a subscriber callback to
``on_error`` (``CallbackErrors``).
"""

from __future__ import annotations

import traceback
from typing import Callable, Protocol

Payload = Callable[[bytes], None]
Keyed = Callable[[str, bytes], None]
Presence = Callable[[str, bool], None]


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


class CallbackErrors:
    """Hands every exception raised in a callback to ``on_error``: zenoh would print and swallow
    it, and the clock and agents must fail the run instead. With no ``on_error`` (or one that
    raises), the traceback goes to stderr: never silence."""

    on_error: Callable[[BaseException], None] | None = None

    def _guard(self, fn: Callable, *args) -> None:
        try:
            fn(*args)
        except BaseException as e:  # noqa: BLE001 -- surfaced through on_error, never swallowed
            self._callback_failed(e)

    def _callback_failed(self, e: BaseException) -> None:
        if self.on_error is None:
            traceback.print_exception(e)
            return
        try:
            self.on_error(e)
        except BaseException as e2:  # noqa: BLE001 -- printed, with e as its context
            traceback.print_exception(e2)
