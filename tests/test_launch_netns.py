"""``poscon launch`` across real network namespaces (deploy/netns.sh): three "hosts" on one
machine joined by a bridge, the clock on one, the leader and the followers spread over the other
two, Zenoh over TCP between them.

Skipped, with the reason, only where namespaces cannot be made (``tests/netns.py`` checks with a
bare ``ip netns add``, not with the harness). The namespaces are removed at the end of the module
whatever happened; every test also checks that no process of its run is left, in any namespace.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from poscon.shared.transport.zenoh_bus import LEASE_MS
from tests.netns import Namespaces, iptables_unavailable, netns_unavailable
from tests.test_runtime import wait_gone

pytestmark = pytest.mark.slow

NETNS = netns_unavailable()
IPTABLES = iptables_unavailable() if NETNS is None else NETNS
if NETNS is not None:
    pytestmark = [pytestmark, pytest.mark.skip(reason=f"no network namespaces here: {NETNS}")]

CLI = [sys.executable, "-m", "poscon.coordinator.cli"]
WAIT = 180.0
"""Bound on one launch in these tests (a loaded 2-core machine), seconds."""
DEADLINE = 2.0
"""The runtime's default deadline: the cut test's claim is about it."""
SLACK_DEADLINE = 10.0
"""The deadline of the runs whose claim is exactness: a step starved for 2 s by a loaded machine
(other sessions, 22 processes on 2 cores) must not fail them; a lost message still would."""
LEASE = LEASE_MS / 1000
"""The link lease of poscon's sessions, seconds: a cut peer is gone after it."""
TEARDOWN = 10.0
"""Seconds the launcher may take to stop everything once the clock has ended the run."""


@pytest.fixture(scope="module")
def hosts():
    with Namespaces(3) as ns:
        yield ns


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("gen") / "gen20.toml"
    cp = subprocess.run(CLI + ["generate", "20", "--seed", "3", "--switching", "random", "--dwell", "4",
                               "-o", str(path)], capture_output=True, text=True, timeout=120)
    assert cp.returncode == 0, cp.stderr
    return path


def placement(hosts: Namespaces, tmp: Path, scenario: str, *, topology: str = "mesh", steps: int = 300,
              seed: int = 5, run: str = "", remote: bool = False, leader: str = "b",
              deadline: float = DEADLINE) -> tuple[Path, str, Path]:
    """A placement file: clock on the first namespace (a), leader on ``leader``, followers
    round-robin over b and c. ``remote``: every host is driven as an ssh host would be (one shell
    command, pid files, kill by pid), through ``setsid`` so that our process group misses them."""
    run_id = "N" + uuid.uuid4().hex[:10]
    out = tmp / f"run-{run_id}"
    top = {"mesh": 'mode = "mesh"', "router": 'mode = "router"',
           "router-process": 'mode = "router"\nrouter = "process"\nrouter_host = "c"'}[topology]
    lines = [f'scenario = "{scenario}"', f"steps = {steps}", f"seed = {seed}", f'run_id = "{run_id}"',
             f'out = "{out}"', "[run]", f"deadline = {deadline}", run, "[topology]", top]
    for name, ns in zip("abc", hosts.names):
        lines.append(f"[hosts.{name}]")
        if remote:
            lines += [f'run = ["setsid", "-w", "ip", "netns", "exec", "{ns}", "sh", "-c"]', "remote = true",
                      f'workdir = "{tmp / ("work-" + name + "-" + run_id)}"']
        else:
            lines.append(f'run = "ip netns exec {ns}"')
        lines.append(f'address = "{hosts.addr(ns)}"')
    lines += ["[agents]", 'clock = "a"', f'leader = "{leader}"', 'spread = ["b", "c"]']
    path = tmp / f"placement-{run_id}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path, run_id, out


def assert_nothing_left(hosts: Namespaces, run_id: str, keep: frozenset[int] = frozenset()) -> None:
    """No process of the run anywhere, and none in the namespaces but ``keep`` (e.g. sshd
    listeners: an ssh session's own sshd may take a moment to go once its client has)."""
    left = wait_gone(run_id, TEARDOWN)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert left == [], f"processes of run {run_id} left behind: {left}"
    deadline = time.monotonic() + TEARDOWN
    while any(others := {ns: set(p) - keep for ns, p in hosts.pids().items()}.values()):
        assert time.monotonic() < deadline, f"processes left in the namespaces: {others}"
        time.sleep(0.1)


def cut_for(hosts: Namespaces, a: str, b: str, seconds: float) -> None:
    """Cut the link between namespaces a and b for ``seconds``; healed whatever happens."""
    hosts.cut(a, b)
    try:
        time.sleep(seconds)
    finally:
        hosts.heal(a, b)


def end_launch(hosts: Namespaces, p: subprocess.Popen, run_id: str) -> None:
    """Kill a launch still running, then check that nothing of its run is left anywhere."""
    if p.poll() is None:
        p.kill()
        p.wait(timeout=10)
    assert_nothing_left(hosts, run_id)


def launch(hosts: Namespaces, path: Path, run_id: str, keep: frozenset[int] = frozenset()) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(CLI + ["launch", str(path), "--rerun", "off", "--quiet"], capture_output=True,
                              text=True, timeout=WAIT)
    finally:
        assert_nothing_left(hosts, run_id, keep)


def interrupt_launch(hosts: Namespaces, path: Path, run_id: str, deadline: float,
                     keep: frozenset[int] = frozenset()) -> None:
    """Start ``poscon launch``, Ctrl-C it once step 1 is done: it exits 130 and leaves nothing."""
    p = subprocess.Popen(CLI + ["launch", str(path), "--rerun", "off"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        progress = Progress(p)
        assert progress.wait_for_step(1, WAIT), progress.text()
        p.send_signal(signal.SIGINT)
        p.wait(timeout=deadline + TEARDOWN + 20)
        assert p.returncode == 130, progress.text()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
        assert_nothing_left(hosts, run_id, keep)


def assert_equals_simulate(out: Path, scenario: str, steps: int, seed: int, tmp: Path, *flags: str) -> None:
    """The run's trajectory.npz equals ``poscon simulate``'s with the same design (and ``flags``,
    e.g. ``--faults-from RUN_DIR``), every array."""
    sim = tmp / f"sim-{out.name}"
    cp = subprocess.run(CLI + ["simulate", scenario, "--steps", str(steps), "--seed", str(seed), "--design",
                               str(out / "design.json"), *flags, "--out", str(sim), "--no-figures"],
                        capture_output=True, text=True, timeout=WAIT)
    assert cp.returncode == 0, cp.stderr
    got, ref = np.load(out / "trajectory.npz"), np.load(sim / "trajectory.npz")
    assert sorted(got.files) == sorted(ref.files)
    for key in ref.files:
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key, strict=True)


# -- the harness itself ------------------------------------------------------------------------


def _connects(src: str, address: str, port: int) -> bool:
    code = f"import socket; socket.create_connection(({address!r}, {port}), timeout=1.5).close()"
    return subprocess.run(["ip", "netns", "exec", src, sys.executable, "-c", code], capture_output=True,
                          timeout=30).returncode == 0


@pytest.mark.skipif(IPTABLES is not None, reason=f"cannot drop packets here: {IPTABLES}")
def test_netns_harness_links_cuts_heals_and_removes_everything():
    with Namespaces(3) as ns:
        a, b, c = ns.names
        assert [ns.addr(n) for n in ns.names] == ["10.77.0.1", "10.77.0.2", "10.77.0.3"]
        server = subprocess.Popen(["ip", "netns", "exec", c, sys.executable, "-c",
                                   "import socket, time; s = socket.socket(); s.bind(('0.0.0.0', 7000)); "
                                   "s.listen(64); print('up', flush=True)\nwhile True: s.accept()[0].close()"],
                                  stdout=subprocess.PIPE, text=True)
        try:
            assert server.stdout.readline().strip() == "up"
            assert _connects(a, "10.77.0.3", 7000) and _connects(b, "10.77.0.3", 7000)
            ns.cut(a, c)
            assert not _connects(a, "10.77.0.3", 7000)
            assert _connects(b, "10.77.0.3", 7000), "a cut between a and c must leave b alone"
            ns.heal(a, c)
            assert _connects(a, "10.77.0.3", 7000)
            ns.loss(c, 100)  # all of c's packets: nothing gets through, both ways
            assert not _connects(a, "10.77.0.3", 7000)
            ns.loss(c, 0)
            assert _connects(a, "10.77.0.3", 7000)
            assert ns.pids()[c] == [server.pid]
        finally:
            server.kill()
            server.wait(timeout=10)
    assert ns.existing() == []
    links = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True, timeout=30).stdout
    assert f"{ns.prefix}-" not in links, "a veth or the bridge is left"


# -- exactness ---------------------------------------------------------------------------------


@pytest.mark.parametrize("scenario, topology", [
    ("paper-repaired", "mesh"), ("paper-repaired", "router"), ("paper-repaired", "router-process"),
    ("generated", "mesh"), ("generated", "router"),
])
def test_launch_over_three_namespaces_equals_simulate(hosts, generated, tmp_path, scenario, topology):
    sc = str(generated) if scenario == "generated" else scenario
    path, run_id, out = placement(hosts, tmp_path, sc, topology=topology, deadline=SLACK_DEADLINE)
    cp = launch(hosts, path, run_id)
    assert cp.returncode == 0, cp.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["runtime"]["last_complete_step"] == 300 and s["dropped"]["total"] == {}
    placed = cp.stdout.splitlines()[1:4]
    assert [line.split()[0] for line in placed] == ["a", "b", "c"]
    assert placed[0].endswith(": clock") and "leader" in placed[1]
    assert ("router" in placed[2]) == (topology == "router-process")
    assert_equals_simulate(out, sc, 300, 5, tmp_path)


def test_launch_through_remote_prefixes_copies_checks_gathers_and_kills_by_pid(hosts, tmp_path):
    # the ssh code path: each host takes one shell command, reads its own copy of the inputs, and
    # runs in a session of its own (setsid), beyond the launcher's process group
    path, run_id, out = placement(hosts, tmp_path, "paper-repaired", remote=True, deadline=SLACK_DEADLINE)
    cp = launch(hosts, path, run_id)
    assert cp.returncode == 0, cp.stderr
    for name in "abc":
        work = tmp_path / f"work-{name}-{run_id}"
        assert (work / "scenario.toml").read_bytes() == (out / "launch" / "scenario.toml").read_bytes()
        assert not (work / "pids").exists(), "pid files are removed once their processes are gone"
    assert (tmp_path / f"work-a-{run_id}" / "run" / "trajectory.npz").is_file()  # written on the clock's host
    assert_equals_simulate(out, "paper-repaired", 300, 5, tmp_path)  # ... and gathered here


def test_ctrl_c_of_launch_leaves_no_process_on_any_host(hosts, tmp_path):
    path, run_id, out = placement(hosts, tmp_path, "paper-repaired", steps=10**6, remote=True,
                                  run="rate = 200.0")
    interrupt_launch(hosts, path, run_id, DEADLINE)
    s = json.loads((out / "summary.json").read_text())  # the clock wrote the partial record
    assert s["status"] == "aborted" and s["runtime"]["last_complete_step"] > 0


def test_an_address_that_is_not_the_namespaces_is_refused_before_anything_starts(hosts, tmp_path):
    path, run_id, out = placement(hosts, tmp_path, "paper-repaired")
    text = path.read_text().replace(f'address = "{hosts.addr(hosts.names[1])}"', 'address = "10.77.0.99"')
    path.write_text(text)
    cp = launch(hosts, path, run_id)
    assert cp.returncode == 2
    assert f"{path}: hosts.b: address: cannot listen on 10.77.0.99" in cp.stderr
    assert not out.exists()


# -- a real cut --------------------------------------------------------------------------------


class Progress:
    """The launcher's stderr, read on a thread: its ``step K/T`` lines and the rest."""

    def __init__(self, p: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self.cond = threading.Condition()
        threading.Thread(target=self._read, args=(p,), daemon=True).start()

    def _read(self, p: subprocess.Popen) -> None:
        for line in p.stderr:
            with self.cond:
                self.lines.append(line.rstrip("\n"))
                self.cond.notify_all()

    def step(self) -> int:
        steps = [int(ln.split()[1].split("/")[0]) for ln in self.lines if ln.startswith("step ")]
        return max(steps, default=-1)

    def wait_for_step(self, k: int, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.step() >= k, timeout)

    def text(self) -> str:
        with self.cond:
            return "\n".join(self.lines)


@pytest.mark.skipif(IPTABLES is not None, reason=f"cannot drop packets here: {IPTABLES}")
def test_a_three_second_cut_mid_run_stops_it_naming_the_unreachable_agents(hosts, tmp_path):
    path, run_id, out = placement(hosts, tmp_path, "paper-repaired", steps=10**6, run="rate = 200.0")
    a, b, _ = hosts.names
    p = subprocess.Popen(CLI + ["launch", str(path), "--rerun", "off"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    cut_at = None
    try:
        progress = Progress(p)
        assert progress.wait_for_step(1, WAIT), progress.text()
        stdout_lines = [p.stdout.readline() for _ in range(4)]  # the placement: which agents are on b
        on_b = [w.strip(",") for w in stdout_lines[2].split(":")[-1].split()]
        cut_at = time.monotonic()
        cut_for(hosts, a, b, 3.0)
        p.wait(timeout=LEASE + DEADLINE + TEARDOWN)
        stopped = time.monotonic() - cut_at
    finally:
        end_launch(hosts, p, run_id)
    assert p.returncode == 1, progress.text()
    assert stopped < LEASE + DEADLINE + TEARDOWN
    print(f"cut to launcher exit: {stopped:.1f} s; {progress.text()}")
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "aborted"
    message = s["error"]["message"]
    named = {w for w in on_b if f"{'leader' if w == 'leader' else 'follower ' + w}" in message}
    assert named, f"the error names none of b's agents {on_b}: {message}"
    assert f"was placed on host 'b' ({hosts.addr(b)}, ip netns exec {b})" in progress.text()
    assert s["runtime"]["last_complete_step"] > 0


@pytest.mark.skipif(IPTABLES is not None, reason=f"cannot drop packets here: {IPTABLES}")
def test_five_percent_packet_loss_on_one_host_slows_the_run_but_it_stays_exact(hosts, tmp_path):
    # TCP retransmits what iptables drops; the deadline is long enough for its retransmission
    # timeouts, and so is the lease: a keep-alive retransmitted with backoff can come 2 s late
    # (seen once in 8 runs on a loaded machine: a follower's token deleted at the 2 s default)
    path, run_id, out = placement(hosts, tmp_path, "paper-repaired", deadline=SLACK_DEADLINE,
                                  run='zenoh_set = ["transport/link/tx/lease=10000"]')
    c = hosts.names[2]
    hosts.loss(c, 5)
    try:
        cp = launch(hosts, path, run_id)
    finally:
        hosts.loss(c, 0)
    assert cp.returncode == 0, cp.stderr
    assert json.loads((out / "summary.json").read_text())["status"] == "ok"
    assert_equals_simulate(out, "paper-repaired", 300, 5, tmp_path)


def test_a_three_second_cut_under_link_timeout_and_continue_is_recorded_and_replayed(hosts, tmp_path):
    """The same 3 s cut, between the clock's host (a, the router) and b, with ``link_timeout`` and
    ``on_agent_loss = "continue"`` (the leader on c): the followers on c give up on b's states
    (recorded drops), the clock declares b's followers lost past the deadline (recorded absences:
    held, their links dropped), the run goes on to its end, and ``poscon simulate --faults-from
    RUN_DIR`` equals it bit for bit -- unless a follower counted a revoked state (a state sent
    just before the cut, whose row was not): then the record says where it differs.

    (A cut between two agents' hosts in a mesh: the next test.)"""
    T = 1500
    path, run_id, out = placement(hosts, tmp_path, "paper-repaired", steps=T, topology="router", leader="c",
                                  run='rate = 200.0\nlink_timeout = 0.3\non_agent_loss = "continue"')
    a, b, _ = hosts.names
    p = subprocess.Popen(CLI + ["launch", str(path), "--rerun", "off"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        progress = Progress(p)
        assert progress.wait_for_step(100, WAIT), progress.text()
        cut_for(hosts, a, b, 3.0)
        p.wait(timeout=WAIT)
    finally:
        end_launch(hosts, p, run_id)
    assert p.returncode == 0, progress.text()
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["runtime"]["last_complete_step"] == T
    record = np.load(out / "trajectory.npz")
    assert len(record["fault_absent"]) > 0, "nobody was declared lost"
    if s["dropped"]["total"].get("revoked", 0):
        return  # the boundary case the record names: no exact replay to check
    assert_equals_simulate(out, "paper-repaired", T, 5, tmp_path, "--faults-from", str(out))


@pytest.mark.skipif(IPTABLES is not None, reason=f"cannot drop packets here: {IPTABLES}")
def test_a_mesh_links_again_after_a_cut_longer_than_the_lease(hosts, tmp_path):
    """A 3 s cut between the two agents' hosts b and c of a mesh (the clock, on a, reaches both),
    with ``link_timeout`` and ``on_agent_loss = "continue"``: the followers give up on the states
    that cross the cut (recorded drops) and nobody is lost. The lease closes every b-c link 2 s
    in; each agent listens on its fixed port (``topology.peer_port``, by default the clock's port
    + 1 + agent id) and dials its partners of lower id, Zenoh redials when the cut heals, and the
    drops end there: the last 300 steps have none. (With ``peer_port = 0`` -- free ports, peers
    that found each other by gossip, which Zenoh 1.10 never links again -- every step of the rest
    of the run waits link_timeout for each cross link: measured, 1,500 steps did not end in 180 s.)
    ``poscon simulate --faults-from RUN_DIR`` equals the run bit for bit (unless a state was
    revoked: then the record says where it differs)."""
    T = 1500
    path, run_id, out = placement(hosts, tmp_path, "paper-repaired", steps=T, deadline=SLACK_DEADLINE,
                                  run='rate = 200.0\nlink_timeout = 0.3\non_agent_loss = "continue"')
    _, b, c = hosts.names
    p = subprocess.Popen(CLI + ["launch", str(path), "--rerun", "off"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        progress = Progress(p)
        assert progress.wait_for_step(100, WAIT), progress.text()
        cut_for(hosts, b, c, 3.0)
        p.wait(timeout=WAIT)
    finally:
        end_launch(hosts, p, run_id)
    assert p.returncode == 0, progress.text()
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["runtime"]["last_complete_step"] == T
    record = np.load(out / "trajectory.npz")
    assert len(record["fault_absent"]) == 0, record["fault_absent"]
    drops = record["fault_drops"]
    assert len(drops) > 0, "the cut was not recorded"
    last = int(drops[:, 0].max())
    print(f"{len(drops)} links given up, steps {int(drops[:, 0].min())}..{last}")
    assert last < T - 300, f"links still given up at step {last} of {T}: the mesh did not link again"
    if s["dropped"]["total"].get("revoked", 0):
        return
    assert_equals_simulate(out, "paper-repaired", T, 5, tmp_path, "--faults-from", str(out))
