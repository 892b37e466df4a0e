"""The injectable time source: VirtualTime moves only when told, or when every actor waits."""

from __future__ import annotations

import math
import threading

import pytest

from poscon.shared.timesource import SYSTEM_TIME, VirtualTime


def in_thread(fn):
    """Run fn in a thread; returns (thread, box) where box[0] gets fn's result."""
    box: list = []
    t = threading.Thread(target=lambda: box.append(fn()), daemon=True)
    t.start()
    return t, box


def test_wait_returns_at_once_for_a_set_event_and_on_timeout_only_when_time_is_advanced():
    vt = VirtualTime(start=10.0, wall_at_start=1000.0)
    ev = threading.Event()
    ev.set()
    assert vt.wait(ev, 5.0) is True and vt.monotonic() == 10.0
    ev.clear()
    t, box = in_thread(lambda: vt.wait(ev, 5.0))
    vt.advance(4.0)
    t.join(0.2)
    assert t.is_alive()  # 4 of 5 virtual seconds: still waiting (no actors: no jump)
    vt.advance(1.0)
    t.join(10)
    assert box == [False] and vt.monotonic() == 15.0 and vt.wall() == 1005.0
    with pytest.raises(ValueError):
        vt.advance(-1.0)


def test_an_event_set_by_another_thread_ends_the_wait():
    vt = VirtualTime()
    ev = threading.Event()
    t, box = in_thread(lambda: vt.wait(ev, 100.0))
    ev.set()
    vt.poke()
    t.join(10)
    assert box == [True] and vt.monotonic() == 0.0


def test_time_jumps_to_the_earliest_deadline_when_every_actor_waits():
    vt = VirtualTime()
    a, b = vt.actor(), vt.actor()
    ea, eb = threading.Event(), threading.Event()

    def waiter(actor, ev, timeout):
        with actor:
            got = vt.wait(ev, timeout)
            return got, vt.monotonic()

    ta, ra = in_thread(lambda: waiter(a, ea, 3.0))
    tb, rb = in_thread(lambda: waiter(b, eb, 7.0))
    ta.join(10)
    tb.join(10)
    assert ra == [(False, 3.0)] and rb == [(False, 7.0)] and vt.jumps == 2


def test_no_jump_while_something_is_in_flight():
    busy = [True]
    vt = VirtualTime(quiet=lambda: not busy[0])
    actor = vt.actor()
    ev = threading.Event()

    def waiter():
        with actor:
            return vt.wait(ev, 1.0)

    t, box = in_thread(waiter)
    t.join(0.2)
    assert t.is_alive() and vt.monotonic() == 0.0
    busy[0] = False
    vt.poke()
    t.join(10)
    assert box == [False] and vt.monotonic() == 1.0


def test_a_due_time_that_rounds_to_now_still_moves_time():
    """A loop waiting for ``now >= due`` with timeout ``due - now`` cannot spin in place."""
    vt = VirtualTime(start=1e9)
    actor = vt.actor()
    due = math.nextafter(1e9, math.inf)

    def loop():
        with actor:
            while vt.monotonic() < due:
                vt.wait(threading.Event(), due - vt.monotonic())
            return vt.monotonic()

    t, box = in_thread(loop)
    t.join(10)
    assert box == [due]


def test_system_time_waits_for_a_set_event_without_blocking():
    ev = threading.Event()
    ev.set()
    assert SYSTEM_TIME.wait(ev, 10.0) is True
    assert SYSTEM_TIME.monotonic() <= SYSTEM_TIME.monotonic()
