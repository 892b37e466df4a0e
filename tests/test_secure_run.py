"""``poscon run --secure DIR`` as a whole, with real processes and real certificates: it equals
the plain run bit for bit; a stranger (no certificate, or one of another CA) never joins and the
clock's log shows the refusal; a holder of follower 3's certificate publishing as follower 2, as
the clock or as the leader changes neither the values nor the end of the run."""

from __future__ import annotations

import subprocess
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import End, Grant, LeaderBlock, ObserverState
from tests.test_runtime import CLI, assert_same_record, run_processes, summary, wait_gone

pytestmark = pytest.mark.slow

SC = "paper"
T = 1500


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> tuple[Path, Path]:
    """The run's certificates, and another CA's."""
    base = tmp_path_factory.mktemp("certs")
    for name in ("run", "other"):
        cp = subprocess.run(CLI + ["certs", "init", str(base / name), "--scenario", SC], capture_output=True,
                            text=True, timeout=60)
        assert cp.returncode == 0, cp.stderr
    return base / "run", base / "other"


def start(tmp: Path, *flags: str) -> tuple[subprocess.Popen, Path, str]:
    run_id = "S" + uuid.uuid4().hex[:10]
    out = tmp / f"run-{run_id}"
    p = subprocess.Popen(CLI + ["run", SC, "--steps", str(T), "--out", str(out), "--run-id", run_id,
                                "--rerun", "off", *flags],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return p, out, run_id


def clock_endpoint(run_id: str, timeout: float = 60.0) -> str:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for pid in run_processes(run_id):
            try:
                argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
            except OSError:
                continue
            if "clock" in argv and "--listen" in argv:
                return argv[argv.index("--listen") + 1]
        time.sleep(0.1)
    raise AssertionError("no clock")


def finish(p: subprocess.Popen, run_id: str) -> tuple[str, str]:
    try:
        return p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
        assert wait_gone(run_id, 10) == []


@pytest.fixture(scope="module")
def plain(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("plain")
    p, out, run_id = start(tmp)
    _, err = finish(p, run_id)
    assert p.returncode == 0, err
    return out


def test_a_secure_run_equals_the_plain_one(tmp_path, certs, plain):
    p, out, run_id = start(tmp_path, "--secure", str(certs[0]))
    _, err = finish(p, run_id)
    assert p.returncode == 0, err
    assert summary(out)["runtime"]["transport"] == "tls"
    assert_same_record(out, plain)


@pytest.mark.parametrize("who", ["no certificate", "another CA"])
def test_a_stranger_never_joins_and_the_clock_log_shows_it(tmp_path, certs, plain, who):
    from poscon.shared.transport.options import RuntimeOptions
    from poscon.shared.transport.zenoh_bus import open_bus

    p, out, run_id = start(tmp_path, "--secure", str(certs[0]))
    try:
        ep = clock_endpoint(run_id)
        heard: list[bytes] = []
        if who == "another CA":
            opts = RuntimeOptions(connect=(ep,), run_id=run_id, secure=certs[1], mode="peer",
                                  listen=("tls/127.0.0.1:0",))
            ident = "follower-3"
        else:  # TLS towards the endpoint, with no certificate at all
            opts = RuntimeOptions(connect=(ep,), run_id=run_id, mode="client",
                                  zenoh_set=(("transport/link/tls/root_ca_certificate",
                                              f'"{certs[0] / "ca.crt"}"'),))
            ident = None
        try:
            with open_bus(opts, identity=ident) as stranger:
                stranger.subscribe(keys.grant(run_id), heard.append)
                pub = stranger.publisher(keys.end(run_id))
                for _ in range(20):
                    pub.put(codec.encode(End(run_id=run_id, ok=False, step=0, agent="x", message="stop")))
                    time.sleep(0.1)
        except Exception:  # noqa: BLE001 -- a session that cannot even open is a stranger kept out too
            pass
    finally:
        _, err = finish(p, run_id)
    assert p.returncode == 0, err
    assert heard == []
    assert_same_record(out, plain)
    if who == "another CA":
        assert "zenoh_link_tls" in err, err  # the clock's log: the refused handshake


def test_follower_3s_certificate_speaks_only_for_follower_3(tmp_path, certs, plain):
    """An impostor holding follower 3's certificate connects to the run and publishes, all run
    long, follower 2's states, grants far ahead, an End, and leader blocks of garbage values."""
    from poscon.shared.transport.options import RuntimeOptions
    from poscon.shared.transport.zenoh_bus import open_bus

    p, out, run_id = start(tmp_path, "--secure", str(certs[0]))
    stop = threading.Event()
    try:
        ep = clock_endpoint(run_id)
        opts = RuntimeOptions(connect=(ep,), run_id=run_id, secure=certs[0], mode="peer", listen=("tls/127.0.0.1:0",))
        with open_bus(opts, identity="follower-3") as rogue:
            pubs = [rogue.publisher(keys.observer(run_id, 2, g)) for g in range(2)]
            grant, end, lead = (rogue.publisher(keys.grant(run_id)), rogue.publisher(keys.end(run_id)),
                                rogue.publisher(keys.leader(run_id)))
            sent = 0
            while p.poll() is None and sent < 2000:
                s = sent % T
                for pub in pubs:
                    pub.put(codec.encode(ObserverState(run_id=run_id, sender=2, step=s, w=np.full(3, 1e3))))
                grant.put(codec.encode(Grant(run_id=run_id, upto=T, first=0, sigma=(0,), window=64)))
                lead.put(codec.encode(LeaderBlock(run_id=run_id, first=s, x0=np.full((1, 3), 7.0),
                                                  y0=np.full((1, 1), 7.0))))
                if sent % 50 == 0:
                    end.put(codec.encode(End(run_id=run_id, ok=False, step=s, agent="clock", message="forged")))
                sent += 1
                time.sleep(0.002)
    finally:
        stop.set()
        _, err = finish(p, run_id)
    assert p.returncode == 0, err
    assert sent > 100
    s = summary(out)
    assert s["status"] == "ok", s.get("error")
    assert "forged" not in s["dropped"]["total"], s["dropped"]
    assert_same_record(out, plain)
