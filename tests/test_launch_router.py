"""The router process of a placement (``router = "process"``: ``poscon.coordinator.launch.router``)
as a real process between client sessions, with a receiver that stops reading for a while.

A router forwards each sample on the thread that received it; a sample published with BLOCK
congestion control (all of poscon's) waits there while the outgoing link's queue is full. Here
many publishers each send a little (as followers send their record blocks), together far more
than the router's queue and the socket to the receiver hold, while the receiver is blocked in its
callback: the router must hold the samples back and deliver all of them, in order, once the
receiver reads again, and keep the receiver's link (its liveliness token stays). With the agents'
one-thread layout (``process.ONE_THREAD_RUNTIME``) the router's waiting thread was the one that
would drain the queue: it waited Zenoh's 5 s out and closed the link; at N = 100 on one machine
the clock lost followers' records and tokens through the router at step 0.
"""

from __future__ import annotations

import contextlib
import os
import selectors
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from poscon.shared.transport.options import RuntimeOptions
from poscon.shared.transport.process import ONE_THREAD_RUNTIME, ROUTER_RUNTIME, runtime_layout
from poscon.shared.transport.zenoh_bus import open_bus

RUN_ID = "router-test"
PUBLISHERS, MESSAGES, SIZE = 16, 48, 2048
"""1.5 MB in all, several times what the router's queue (4 batches of 16 kB) and the receiver's
socket hold, but under 100 kB per publisher: no publisher waits on its own queue, so every put
returns and only the router is held back."""
WAIT = 30.0
"""Upper bound on every wait below (never reached when things work)."""
FILL = 1.0
"""Seconds the receiver stays blocked after the last put, for the router to fill its queue to it.
Only whether the test exercises the router depends on it (released early, it would pass
whatever the router); not whether it passes."""
PATIENCE = (("transport/link/tx/queue/congestion_control/block/wait_before_close", "60000000"),
            ("transport/link/tx/lease", "30000"))
"""How long a blocked put may wait before Zenoh closes the link (5 s by default, in us) and the
link lease (poscon's 2 s), raised on every session: a slow machine cannot close a link that the
router would have drained; a router that cannot drain it still fails the wait below."""


@pytest.fixture
def router():
    """A router process listening on a fresh Unix socket; its endpoint. Stopped by SIGTERM."""
    sock_dir = Path(tempfile.mkdtemp(prefix="poscon-rt-", dir="/tmp"))  # a socket path has <= 107 bytes
    endpoint = f"unixsock-stream/{sock_dir / 'router.sock'}"
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}  # the program picks its own layout
    p = subprocess.Popen([sys.executable, "-m", "poscon.coordinator.launch.router", "--listen", endpoint,
                          "--run-id", RUN_ID, *(a for k, v in PATIENCE for a in ("--zenoh-set", f"{k}={v}"))],
                         stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, env=env)
    try:
        with selectors.DefaultSelector() as sel:
            sel.register(p.stdout, selectors.EVENT_READ)
            assert sel.select(timeout=WAIT), "the router did not start"
        line = p.stdout.readline().decode()
        assert line.startswith("listening"), line
        yield endpoint
        p.terminate()
        assert p.wait(timeout=WAIT) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        for f in sock_dir.iterdir():
            f.unlink()
        sock_dir.rmdir()


def test_a_router_holds_samples_back_for_a_receiver_that_stops_reading_and_delivers_all(router):
    opts = RuntimeOptions(connect=(router,), mode="client", run_id=RUN_ID, zenoh_set=PATIENCE)
    got: list[tuple[int, int]] = []
    release, all_in = threading.Event(), threading.Event()
    deleted: list[str] = []

    def on_data(payload: bytes) -> None:
        release.wait(WAIT)  # the receiver stops reading: its socket, then the router's queue to it, fill
        got.append((int.from_bytes(payload[:4], "big"), int.from_bytes(payload[4:8], "big")))
        if len(got) == PUBLISHERS * MESSAGES:
            all_in.set()

    with contextlib.ExitStack() as stack:
        rx = stack.enter_context(open_bus(opts))
        rx.subscribe("test/data", on_data)
        rx.token("test/alive/rx")  # after the subscriber: seen means the subscriber is known at the router
        seen = []
        for _ in range(PUBLISHERS):
            tx = stack.enter_context(open_bus(opts))
            present = threading.Event()
            tx.watch("test/alive/**", lambda key, alive, ev=present: ev.set() if alive else deleted.append(key))
            seen.append((tx, present))
        pubs = []
        for tx, present in seen:
            assert present.wait(WAIT), "a publisher never saw the receiver"
            pubs.append(tx.publisher("test/data"))  # BLOCK congestion control, as every poscon publisher
        filler = bytes(SIZE - 8)
        for i in range(MESSAGES):
            for j, pub in enumerate(pubs):
                pub.put(j.to_bytes(4, "big") + i.to_bytes(4, "big") + filler)
        time.sleep(FILL)  # see FILL: nothing to synchronize with inside the router
        release.set()
        assert all_in.wait(WAIT), f"{len(got)} of {PUBLISHERS * MESSAGES} samples arrived through the router"
        for j in range(PUBLISHERS):  # each publisher's samples in its order
            assert [i for p, i in got if p == j] == list(range(MESSAGES))
        assert not deleted, f"the router closed the receiver's link: {deleted}"


def test_only_a_session_that_routes_and_the_hub_get_the_router_layout():
    assert runtime_layout(RuntimeOptions(mode="router")) == ROUTER_RUNTIME
    for mode in ("client", "peer", None):
        assert runtime_layout(RuntimeOptions(mode=mode)) == ONE_THREAD_RUNTIME
        assert runtime_layout(RuntimeOptions(mode=mode), hub=True) == ROUTER_RUNTIME  # the clock
    # the difference: the rx pool, which forwards the samples, is not the thread that drains the queues
    assert "rx: (handover: app)" in ONE_THREAD_RUNTIME and "rx: (handover" not in ROUTER_RUNTIME
