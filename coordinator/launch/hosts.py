"""Running programs on the hosts of a placement, through each host's command prefix.

A host whose prefix is not remote (nothing, ``ip netns exec NS``, ``sudo -u ...``) shares this
machine's files and processes: its programs are ``prefix + argv``, its files are ours, and a
process group reaches its processes. A remote host (``ssh user@host``) gets one shell command
(``prefix + [quoted argv]``), its files are copied with ``cat > path``, and each program it runs
writes its pid to a file there first, so that teardown can ``kill`` it by pid.
"""

from __future__ import annotations

import hashlib
import io
import shlex
import socket
import subprocess
import sys
import tarfile
from pathlib import Path

from poscon.coordinator.launch.placement import Host
from poscon.shared.errors import RunError, ScenarioError

PROBE_TIMEOUT = 20.0
"""Seconds a host may take to answer one probe or copy (an ssh login included)."""

BIND_FAILED, NO_POSCON = 3, 4
PROBE = r"""
import socket, sys
address = sys.argv[1]
for port in map(int, sys.argv[2:]):
    try:
        family, kind, _, _, addr = socket.getaddrinfo(address, port, type=socket.SOCK_STREAM)[0]
        with socket.socket(family, kind) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(addr)
    except OSError as e:
        print(port, e, file=sys.stderr)
        sys.exit(3)
try:
    import poscon.coordinator.cli
except Exception as e:
    print(f"{type(e).__name__}: {e}", file=sys.stderr)
    sys.exit(4)
"""
"""Run on a host with its interpreter: the address (and each port) can be bound there, poscon
imports. A port that fails is the first word of its message."""

SHA256 = "import hashlib, sys; print(hashlib.sha256(open(sys.argv[1], 'rb').read()).hexdigest())"


def python_of(host: Host) -> str:
    return host.python or sys.executable


def command(host: Host, argv: list[str]) -> list[str]:
    """The words that run ``argv`` on ``host``."""
    return [*host.run, shlex.join(argv)] if host.remote else [*host.run, *argv]


def spawn_argv(host: Host, argv: list[str], pidfile: str | None) -> list[str]:
    """The words that start a long-running ``argv`` on ``host``; on a remote host it first writes
    its pid to ``pidfile`` (``exec`` keeps the pid)."""
    if not host.remote:
        return command(host, argv)
    pid = shlex.quote(pidfile or "/dev/null")
    script = f"mkdir -p $(dirname {pid}) && echo $$ > {pid} && exec {shlex.join(argv)}"
    return command(host, ["sh", "-c", script])


def run_on(host: Host, argv: list[str], *, data: bytes | None = None,
           timeout: float = PROBE_TIMEOUT) -> subprocess.CompletedProcess:
    """Run ``argv`` on ``host`` to its end; a timeout is an exit code of -1."""
    try:
        return subprocess.run(command(host, argv), input=data, capture_output=True, timeout=timeout,
                              stdin=None if data is not None else subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        return subprocess.CompletedProcess(argv, -1, b"", f"no answer within {timeout:g} s".encode())
    except OSError as e:
        return subprocess.CompletedProcess(argv, -1, b"", str(e).encode())


def _why(cp: subprocess.CompletedProcess) -> str:
    err = (cp.stderr or b"").decode(errors="replace").strip().splitlines()
    return f"exit {cp.returncode}" + (f": {err[-1]}" if err else "")


def probe(source: str, host: Host, ports: dict[int, str] | None = None) -> None:
    """Check ``host`` before anything starts: its prefix runs ``true``; its address, and each of
    ``ports`` (port -> the process that will listen there), can be bound there; its interpreter
    imports poscon. ``ScenarioError`` names host and field."""
    where = f"{source}: hosts.{host.name}"
    ports = ports or {0: ""}
    if host.run:
        cp = run_on(host, ["true"])
        if cp.returncode != 0:
            raise ScenarioError(f"{where}: run", f"`{shlex.join(command(host, ['true']))}` failed ({_why(cp)})")
    if not host.run and host.python is None:  # this machine, this interpreter: bind right here
        for port, who in ports.items():
            try:
                family, kind, _, _, addr = socket.getaddrinfo(host.address, port, type=socket.SOCK_STREAM)[0]
                with socket.socket(family, kind) as s:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    s.bind(addr)
            except OSError as e:
                raise ScenarioError(f"{where}: address", _not_here(host, port, who, str(e))) from None
        return
    cp = run_on(host, [python_of(host), "-c", PROBE, host.address, *map(str, ports)])
    if cp.returncode == BIND_FAILED:
        err = (cp.stderr or b"").decode(errors="replace").strip().splitlines()
        port = int(err[-1].split()[0]) if err and err[-1].split()[0].isdigit() else 0
        raise ScenarioError(f"{where}: address", _not_here(host, port, ports.get(port, ""), _why(cp)))
    if cp.returncode == NO_POSCON:
        raise ScenarioError(f"{where}: python", f"{python_of(host)} there cannot import poscon ({_why(cp)})")
    if cp.returncode != 0:
        raise ScenarioError(f"{where}: python", f"{python_of(host)} does not run there ({_why(cp)})")


def _not_here(host: Host, port: int, who: str, why: str) -> str:
    whom = "the leader" if who == "leader" else who
    what = f"{host.address} port {port}{f' (for {whom})' if who else ''}" if port else host.address
    return f"cannot listen on {what} on this host ({why}): is it this host's address{' and the port free' if port else ''}?"


def put_file(source: str, host: Host, local: Path, remote_path: str) -> None:
    """Copy ``local`` to ``remote_path`` on a remote host (``mkdir -p`` of its folder, ``cat >``)."""
    folder = str(Path(remote_path).parent)
    cp = run_on(host, ["sh", "-c", f"mkdir -p {shlex.quote(folder)} && cat > {shlex.quote(remote_path)}"],
                data=local.read_bytes())
    if cp.returncode != 0:
        raise ScenarioError(f"{source}: hosts.{host.name}: workdir", f"cannot write {remote_path} ({_why(cp)})")


def check_same(source: str, host: Host, local: Path, there: str) -> None:
    """``there`` on ``host`` has the bytes of ``local`` (sha256 computed on the host)."""
    want = hashlib.sha256(local.read_bytes()).hexdigest()
    cp = run_on(host, [python_of(host), "-c", SHA256, there])
    got = (cp.stdout or b"").decode(errors="replace").strip()
    if cp.returncode != 0 or got != want:
        problem = f"reads {there} as sha256 {got[:16]}..., not {want[:16]}..." if cp.returncode == 0 else \
            f"cannot read {there} ({_why(cp)})"
        raise ScenarioError(f"{source}: hosts.{host.name}", f"{local.name} is not the same there: {problem}")


def kill_pids(host: Host, pid_dir: str, signal_name: str, only: str = "*") -> None:
    """Send ``signal_name`` to the processes of this run on a remote host (its pid files; ``only``:
    the one of that name)."""
    script = f"for f in {shlex.quote(pid_dir)}/{only}.pid; do [ -f \"$f\" ] && kill -{signal_name} $(cat \"$f\") " \
             "2>/dev/null; done; true"
    run_on(host, ["sh", "-c", script])


def clear_pids(host: Host, pid_dir: str) -> None:
    """Remove the pid files of a remote host (before a run: a stale file must not name a pid that
    some other process has taken since; after it: every process is gone)."""
    run_on(host, ["rm", "-rf", pid_dir])


def remote_alive(host: Host, pid_dir: str) -> bool:
    """Whether any process of this run is still alive on a remote host."""
    script = f"for f in {shlex.quote(pid_dir)}/*.pid; do [ -f \"$f\" ] && kill -0 $(cat \"$f\") 2>/dev/null " \
             "&& exit 0; done; exit 1"
    return run_on(host, ["sh", "-c", script]).returncode == 0


def gather(host: Host, remote_dir: str, local: Path) -> None:
    """Copy the run directory ``remote_dir`` of a remote host into ``local`` (tar over the prefix)."""
    cp = run_on(host, ["tar", "-C", remote_dir, "-cf", "-", "."], timeout=120)
    if cp.returncode != 0:
        raise RunError(f"cannot gather the run directory {remote_dir} from host {host.name} ({_why(cp)})",
                       agent="clock")
    local.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(cp.stdout)) as tar:
        tar.extractall(local, filter="data")
