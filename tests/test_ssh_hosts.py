"""``poscon launch`` through a real OpenSSH server: two of three network namespaces run an sshd of
their own, and the placement reaches them with ``ssh -i KEY root@ADDRESS``, as a user with lab
machines would. The launcher copies the inputs over ssh, checks their digests there, starts the
agents there, gathers nothing from them (the clock is local) and kills them by pid.

Skipped, with the reason, only where namespaces cannot be made or OpenSSH's server and client are
not installed (``.ci/run`` installs them where it can); the checks never call the code under test.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
import uuid
from pathlib import Path
from typing import Iterator

import pytest

from tests.netns import Namespaces, netns_unavailable
from tests.test_launch_netns import CLI, SLACK_DEADLINE, assert_equals_simulate, interrupt_launch, launch

pytestmark = pytest.mark.slow

SSHD = shutil.which("sshd") or ("/usr/sbin/sshd" if os.path.exists("/usr/sbin/sshd") else None)


def ssh_unavailable() -> str | None:
    why = netns_unavailable()
    if why is not None:
        return f"no network namespaces here: {why}"
    if SSHD is None or shutil.which("ssh") is None or shutil.which("ssh-keygen") is None:
        return "OpenSSH is not installed (apt-get install openssh-server; .ci/run does where it can)"
    return None


WHY = ssh_unavailable()
if WHY is not None:
    pytestmark = [pytestmark, pytest.mark.skip(reason=WHY)]

PORT = 2222


def _reachable(ns: str, address: str, port: int) -> bool:
    probe = f"import socket; socket.create_connection(({address!r}, {port}), timeout=1).close()"
    return subprocess.run(["ip", "netns", "exec", ns, "python3", "-c", probe], capture_output=True,
                          timeout=30).returncode == 0


class SshHosts:
    """An sshd in each given namespace (root login by a key made here), ended at exit."""

    def __init__(self, hosts: Namespaces, names: list[str], tmp: Path) -> None:
        self.hosts, self.names, self.tmp = hosts, names, tmp
        self.key = tmp / "client_key"
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> "SshHosts":
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(self.key)], check=True)
        host_key = self.tmp / "host_key"
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(host_key)], check=True)
        Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)  # sshd's privilege-separation directory
        # this machine joins the namespaces' LAN (an address on their bridge), as the machine a
        # user launches from would be: ssh runs here, the agents' hosts are reached over the bridge
        subprocess.run(["ip", "addr", "add", f"{self.here()}/24", "dev", f"{self.hosts.prefix}-br"], check=True)
        try:
            for ns in self.names:
                conf = self.tmp / f"sshd-{ns}.conf"
                conf.write_text("\n".join([
                    f"Port {PORT}", f"ListenAddress {self.hosts.addr(ns)}", f"HostKey {host_key}",
                    f"AuthorizedKeysFile {self.key}.pub", "PermitRootLogin prohibit-password",
                    "PasswordAuthentication no", "KbdInteractiveAuthentication no", "UsePAM no",
                    "StrictModes no", f"PidFile {self.tmp / f'sshd-{ns}.pid'}"]) + "\n")
                self.procs.append(subprocess.Popen(["ip", "netns", "exec", ns, SSHD, "-D", "-e", "-f", str(conf)],
                                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            for ns in self.names:
                deadline = time.monotonic() + 30
                while not _reachable(self.hosts.names[0], self.hosts.addr(ns), PORT):
                    assert time.monotonic() < deadline, f"sshd in {ns} never listened"
                    time.sleep(0.2)
        except BaseException:
            self.__exit__()
            raise
        return self

    def here(self) -> str:
        return self.hosts.addr(self.hosts.names[0]).rsplit(".", 1)[0] + ".254"

    def __exit__(self, *exc: object) -> None:
        subprocess.run(["ip", "addr", "del", f"{self.here()}/24", "dev", f"{self.hosts.prefix}-br"],
                       capture_output=True)
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def listeners(self) -> frozenset[int]:
        return frozenset(p.pid for p in self.procs)  # `ip netns exec` execs sshd: the same pid

    def prefix(self, ns: str) -> str:
        return (f"ssh -i {self.key} -p {PORT} -o BatchMode=yes -o StrictHostKeyChecking=no "
                f"-o UserKnownHostsFile=/dev/null -o LogLevel=ERROR root@{self.hosts.addr(ns)}")


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Iterator[tuple[Namespaces, SshHosts]]:
    with Namespaces(3) as hosts, SshHosts(hosts, hosts.names[1:], tmp_path_factory.mktemp("ssh")) as ssh:
        yield hosts, ssh


def placement(lab: tuple[Namespaces, SshHosts], tmp: Path, steps: int, run: str = "") -> tuple[Path, str, Path]:
    """Clock on namespace a (this machine's files, ``ip netns exec``), the leader and followers
    on b and c, reached over ssh, each with a workdir of its own."""
    hosts, ssh = lab
    run_id = "S" + uuid.uuid4().hex[:10]
    out = tmp / f"run-{run_id}"
    a, b, c = hosts.names
    lines = ['scenario = "paper-repaired"', f"steps = {steps}", "seed = 5", f'run_id = "{run_id}"',
             f'out = "{out}"', "[run]", f"deadline = {SLACK_DEADLINE}", run, "[topology]", 'mode = "mesh"',
             "[hosts.a]", f'run = "ip netns exec {a}"', f'address = "{hosts.addr(a)}"']
    for name, ns in (("b", b), ("c", c)):
        lines += [f"[hosts.{name}]", f'run = "{ssh.prefix(ns)}"', f'address = "{hosts.addr(ns)}"',
                  f'python = "{CLI[0]}"', f'workdir = "{tmp / f"work-{name}-{run_id}"}"']
    lines += ["[agents]", 'clock = "a"', 'leader = "b"', 'spread = ["b", "c"]']
    path = tmp / f"placement-{run_id}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path, run_id, out


def test_launch_over_real_ssh_equals_simulate_and_leaves_nothing(lab, tmp_path):
    path, run_id, out = placement(lab, tmp_path, 300)
    cp = launch(lab[0], path, run_id, lab[1].listeners())
    assert cp.returncode == 0, cp.stderr
    for name in "bc":
        work = tmp_path / f"work-{name}-{run_id}"
        assert (work / "scenario.toml").read_bytes() == (out / "launch" / "scenario.toml").read_bytes()
        assert not (work / "pids").exists(), "pid files are removed once their processes are gone"
    assert_equals_simulate(out, "paper-repaired", 300, 5, tmp_path)


def test_ctrl_c_of_a_launch_over_ssh_kills_the_remote_agents(lab, tmp_path):
    path, run_id, out = placement(lab, tmp_path, 10**6, run="rate = 200.0")
    interrupt_launch(lab[0], path, run_id, SLACK_DEADLINE, lab[1].listeners())
