"""Whole runs on the in-memory bus, in virtual time: the harness of ``test_protocol.py``.

The clock, the leader and the followers are the objects the processes run, wired through
``transport.memory`` buses instead of Zenoh, all reading a ``VirtualTime``. Each bus here is a
``TapBus``: a public wrapper around a ``MemoryBus`` that

- counts what it put on the network until the network's one dispatcher has delivered it (a marker
  message queued behind every put), so the ``VirtualTime`` knows when nothing is in flight and
  may jump to the next deadline;
- can cut its agent off (``cut_off``, or ``cut_when`` on what it sends): from then on it neither
  sends nor receives, as a frozen or unreachable process whose liveliness token is still there;
- can lose single messages (``lose_when`` on what it sends, ``lose_in_when`` on what it is
  delivered: a link cut at its receiver): those never arrive, the rest does.
"""

from __future__ import annotations

import threading
from typing import Callable

import numpy as np

from poscon.agents.follower import FollowerAgent
from poscon.agents.leader import LeaderAgent
from poscon.coordinator.runtime.clock import Clock, ClockOptions
from poscon.coordinator.runtime.recorder import Recorder
from poscon.shared.model.fault_realization import FaultRealization, cut_record
from poscon.shared.record.trajectory import Trajectory
from poscon.shared.timesource import VirtualTime
from poscon.shared.transport.base import Keyed, Payload, Presence, Pub
from poscon.shared.transport.memory import MemoryBus, MemoryNetwork
from poscon.shared.wire.messages import STARTUP_TIMEOUT

RID = "unit"
MARKER = "test/settled"
"""Key of the marker messages (no poscon subscription matches it)."""


class SettlingNetwork:
    """A MemoryNetwork and the VirtualTime of everything on it: time jumps only when settled."""

    def __init__(self) -> None:
        self.net = MemoryNetwork()
        self._lock = threading.Lock()
        self._pending = 0
        self.time = VirtualTime(quiet=self.quiet)
        self._markers = MemoryBus(self.net)
        self._markers.subscribe(MARKER, self._delivered)
        self._marker = self._markers.publisher(MARKER)

    def quiet(self) -> bool:
        with self._lock:
            return self._pending == 0

    def around(self, action: Callable[[], None]) -> None:
        """Run ``action`` (which queues deliveries), counted as in flight until its marker,
        queued behind them, is delivered."""
        with self._lock:
            self._pending += 1
        try:
            action()
        finally:
            self._marker.put(b"")

    def _delivered(self, _payload: bytes) -> None:
        with self._lock:
            self._pending -= 1
        self.time.poke()

    def bus(self, cut_when: Callable[[str, bytes], bool] | None = None) -> "TapBus":
        return TapBus(self, cut_when)

    def shutdown(self) -> None:
        self.net.shutdown()


class _TapPub:
    def __init__(self, tap: "TapBus", key: str, inner: Pub) -> None:
        self._tap, self._key, self._inner = tap, key, inner

    def put(self, payload: bytes) -> None:
        tap = self._tap
        if tap.cut or (tap.lose_when is not None and tap.lose_when(self._key, payload)):
            return
        tap.network.around(lambda: self._inner.put(payload))
        if tap.cut_when is not None and tap.cut_when(self._key, payload):
            tap.cut_off()


class TapBus:
    """The ``Bus`` interface on a MemoryBus of a SettlingNetwork, with a switch that cuts it off."""

    def __init__(self, network: SettlingNetwork, cut_when: Callable[[str, bytes], bool] | None = None) -> None:
        self.network, self.cut_when = network, cut_when
        self.inner = MemoryBus(network.net)
        self.cut = False
        self.lose_when: Callable[[str, bytes], bool] | None = None
        self.lose_in_when: Callable[[str, bytes], bool] | None = None

    @property
    def on_error(self):
        return self.inner.on_error

    @on_error.setter
    def on_error(self, fn) -> None:
        self.inner.on_error = fn

    def cut_off(self) -> None:
        """From now on this bus neither sends nor delivers anything (its token stays)."""
        self.cut = True

    def publisher(self, key: str) -> Pub:
        return _TapPub(self, key, self.inner.publisher(key))

    def subscribe(self, key: str, fn: Payload) -> None:
        def deliver(p: bytes) -> None:
            if not self.cut and (self.lose_in_when is None or not self.lose_in_when(key, p)):
                fn(p)

        self.inner.subscribe(key, deliver)

    def subscribe_keyed(self, key: str, fn: Keyed) -> None:
        self.inner.subscribe_keyed(key, lambda k, p: None if self.cut else fn(k, p))

    def token(self, key: str) -> None:
        self.network.around(lambda: self.inner.token(key))

    def watch(self, key: str, fn: Presence) -> None:
        self.network.around(lambda: self.inner.watch(key, lambda k, a: None if self.cut else fn(k, a)))

    def close(self) -> None:
        self.network.around(self.inner.close)


class MemoryRun:
    """Clock, leader and followers of one run on one SettlingNetwork, in virtual time."""

    def __init__(self, sc, design, T: int, seed: int | None = None, *, window: int = 16, rate: float | None = None,
                 skip: tuple[int, ...] = (), deadline: float = 2.0, startup_timeout: float = STARTUP_TIMEOUT,
                 cut_when: dict[int, Callable[[str, bytes], bool]] | None = None, sink=None,
                 faults: FaultRealization | None = None, delays: bool | None = None,
                 on_agent_loss: str = "stop", link_timeout: float | None = None) -> None:
        """``faults``: the run's fault realization (the clock sends it with its grants); the
        followers keep earlier states (``delays``, default: whether it delays links)."""
        self.network = SettlingNetwork()
        self.time = self.network.time
        self.sc, self.design, self.T, self.seed, self.faults = sc, design, T, seed, faults
        self.recorder = Recorder(sc, T, sink, faults=faults)
        self.clock_bus = self.network.bus()
        self.clock = Clock(sc, self.clock_bus, RID, T, seed, deadline=deadline, recorder=self.recorder,
                           options=ClockOptions(window=window, rate=rate, startup_timeout=startup_timeout,
                                                on_agent_loss=on_agent_loss),
                           time=self.time, faults=faults, design=design)
        if delays is None:
            delays = faults is not None and faults.has_delays
        cut_when = cut_when or {}
        self.buses = {a: self.network.bus(cut_when.get(a)) for a in (0, *sc.ids) if a not in skip}
        self.agents = [LeaderAgent(sc, self.buses[0], RID, T, seed, deadline, time=self.time)] if 0 in self.buses else []
        self.agents += [FollowerAgent(sc, design.for_follower(f.id), design.mu, f.id, self.buses[f.id], RID, T, seed,
                                      deadline, delays=delays, link_timeout=link_timeout, time=self.time)
                        for f in sc.followers if f.id in self.buses]
        self.results: dict[int, int | BaseException] = {}
        """agent id -> the exit code its ``wait`` returned, or what it raised."""

    def run(self, clock: bool = True, *, stop_agents: bool = True, stop_clock: threading.Event | None = None) -> None:
        """Start everyone and run the clock's main loop (or, ``clock=False``, no clock at all) to
        its end; then stop the agents still waiting (``stop_agents``), or wait until they end on
        their own. ``stop_clock``: the clock's stop event (a signal sets it in the program)."""
        stop = threading.Event()
        actors = [self.time.actor() for _ in range(len(self.agents) + clock)]
        if clock:
            self.clock.start()
        for a in self.agents:
            a.start()

        def body(a, actor) -> None:
            with actor:
                try:
                    self.results[a.agent_id] = a.wait(stop)
                except BaseException as e:  # noqa: BLE001 -- kept for the test to look at
                    self.results[a.agent_id] = e

        threads = [threading.Thread(target=body, args=(a, act), daemon=True) for a, act in zip(self.agents, actors)]
        for t in threads:
            t.start()
        try:
            if clock:
                with actors[-1]:
                    self.clock.run(stop_clock or stop)
        finally:
            if clock and stop_agents:
                stop.set()
                for a in self.agents:
                    a.wake.set()
            for t in threads:
                t.join(timeout=30)
            self.network.shutdown()
        assert not any(t.is_alive() for t in threads), "an agent did not end"

    def trajectory(self) -> Trajectory:
        return self.recorder.trajectory(self.clock.last_complete)

    def dropped(self) -> dict[int, dict[str, int]]:
        return {a.agent_id: a.drops.nonzero() for a in self.agents}


def assert_prefix_of(got: Trajectory, ref: Trajectory) -> None:
    """``got`` equals the first ``got.steps`` steps of ``ref`` exactly: every array, every bit."""
    K = got.steps
    a, b = got.arrays(), ref.arrays()
    assert set(a) == set(b)
    cut = {} if ref.faults is None else cut_record(ref.faults, K)  # fault rows of the steps < K
    for key, want in b.items():
        if key in cut:
            want = cut[key]
        elif want.ndim and key not in ("graph_names",):
            want = want[:K] if key == "sigma" or key.startswith("u_") else want[:K + 1]
        assert a[key].dtype == want.dtype, key
        np.testing.assert_array_equal(a[key], want, err_msg=key, strict=True)
