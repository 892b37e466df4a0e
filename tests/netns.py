"""Network namespaces for tests: ``deploy/netns.sh`` driven from Python, and the checks that say
whether this machine can make them at all.

The capability checks never call the harness under test: they try the bare OS operation
(``ip netns add``, a bridge, ``iptables`` inside a namespace) and undo it. ``Namespaces`` is a
context manager whose exit removes everything it made (and kills what still runs inside), also
when the test failed.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

SCRIPT = Path(__file__).resolve().parents[1] / "deploy" / "netns.sh"
_count = itertools.count()


def _ok(*cmd: str) -> bool:
    try:
        return subprocess.run(list(cmd), capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@contextmanager
def _probe_namespace(tag: str) -> Iterator[str | None]:
    """A bare namespace of our own for a capability check (None if it cannot be made), removed after."""
    name = f"poscon-probe-{tag}-{os.getpid()}"
    made = _ok("ip", "netns", "add", name)
    try:
        yield name if made else None
    finally:
        if made:
            _ok("ip", "netns", "del", name)


def netns_unavailable() -> str | None:
    """Why namespaces joined by a bridge cannot be made here, or None if they can."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    with _probe_namespace("ns") as ns:
        if ns is None:
            return "`ip netns add` fails here (needs root and network namespaces)"
        bridge = f"pcprobe{os.getpid() % 10**7}"
        if not _ok("ip", "link", "add", bridge, "type", "bridge"):
            return "cannot create a bridge device here"
        _ok("ip", "link", "del", bridge)
        return None


def iptables_unavailable() -> str | None:
    """Why packets cannot be dropped inside a namespace here (``iptables``), or None."""
    if shutil.which("iptables") is None:
        return "iptables is not installed (.ci/run installs it where apt-get is available)"
    with _probe_namespace("ipt") as ns:
        if ns is None:
            return "`ip netns add` fails here"
        if not _ok("ip", "netns", "exec", ns, "iptables", "-S"):
            return "iptables does not work inside a network namespace here"
        return None


def _script(*args: str) -> str:
    cp = subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=60)
    if cp.returncode != 0:
        raise RuntimeError(f"netns.sh {' '.join(args)} failed ({cp.returncode}): {cp.stderr.strip()}")
    return cp.stdout


class Namespaces:
    """``n`` namespaces under a prefix of this process's own; removed at exit, whatever happened."""

    def __init__(self, n: int) -> None:
        # ends with a letter (netns.sh's rule), unique per process and per use
        self.prefix = f"t{os.getpid() % 10**7}{'abcdefghijklmnopqrstuvwxyz'[next(_count) % 26]}"
        self.n = n
        self.names = [f"{self.prefix}{i}" for i in range(1, n + 1)]

    def __enter__(self) -> "Namespaces":
        try:
            _script("up", str(self.n), self.prefix)
        except BaseException:
            self.down()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.down()

    def down(self) -> None:
        subprocess.run(["bash", str(SCRIPT), "down", self.prefix], capture_output=True, timeout=60)

    def addr(self, ns: str) -> str:
        return _script("addr", ns).strip()

    def cut(self, a: str, b: str) -> None:
        _script("cut", a, b)

    def heal(self, a: str, b: str) -> None:
        _script("heal", a, b)

    def loss(self, ns: str, percent: float) -> None:
        _script("loss", ns, repr(percent))

    def pids(self) -> dict[str, list[int]]:
        """The processes running in each namespace (``ip netns pids``)."""
        out = {}
        for ns in self.names:
            cp = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True, timeout=30)
            out[ns] = [int(p) for p in cp.stdout.split()]
        return out

    def existing(self) -> list[str]:
        """Those of our namespaces that exist now."""
        cp = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=30)
        have = {line.split()[0] for line in cp.stdout.splitlines() if line.strip()}
        return [ns for ns in self.names if ns in have]
