"""Where a run's Rerun stream goes: ``RerunOptions``, the ``--rerun`` flags, and Rerun's addresses.

Every Rerun port and URL default is defined here, once. Importing this module imports no rerun.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from poscon.shared.errors import ScenarioError

MODES: tuple[str, ...] = ("save", "connect", "spawn", "serve-web", "off")
DEFAULT_GRPC_PORT = 9876
"""rerun's own default: a viewer started with plain ``rerun`` listens for SDKs on this port."""
DEFAULT_WEB_PORT = 9090
"""rerun's own default port of the web viewer's HTTP server."""
LOCALHOST = "127.0.0.1"
URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def grpc_url(host: str, port: int) -> str:
    """The URL an SDK streams to: ``rerun+http://HOST:PORT/proxy``."""
    return f"rerun+http://{host}:{port}/proxy"


DEFAULT_URL = grpc_url(LOCALHOST, DEFAULT_GRPC_PORT)
"""Where a Rerun viewer started with plain ``rerun`` listens."""


def url_address(url: str) -> tuple[str, int]:
    """(host, port) of a rerun URL; the port defaults to ``DEFAULT_GRPC_PORT``. Raises ValueError."""
    rest = url.split("://", 1)[1].split("/", 1)[0]
    if rest.startswith("["):  # an IPv6 address: [::1]:9876
        host, _, tail = rest[1:].partition("]")
        port = tail[1:] if tail.startswith(":") else ""
    else:
        host, _, port = rest.partition(":")
    return host or LOCALHOST, int(port) if port else DEFAULT_GRPC_PORT


def check_url(url: str) -> str:
    """A rerun gRPC URL: ``rerun[+http|+https]://HOST:PORT/proxy``. Raises ``ScenarioError``."""
    if not isinstance(url, str) or not url.startswith(URL_SCHEMES) or not url.rstrip("/").endswith("/proxy"):
        raise ScenarioError("--rerun-url", f"expected rerun+http://HOST:PORT/proxy, found {url!r}")
    return url


@dataclass(frozen=True, kw_only=True)
class RerunOptions:
    """Where a run's Rerun stream goes. Validated when built; raises ``ScenarioError`` (exit 2)."""

    modes: tuple[str, ...] = ("save",)
    """Any of "save", "connect", "spawn", "serve-web", without repeats; ("off",) disables Rerun."""
    save_path: Path | None = None
    """The .rrd written by "save" (``run_dir/run.rrd`` from ``options_from_args``)."""
    url: str = DEFAULT_URL
    """The viewer or server "connect" streams to: ``rerun+http://HOST:PORT/proxy``."""
    spawn_port: int = DEFAULT_GRPC_PORT
    """Port of the viewer "spawn" starts (or finds already running)."""
    grpc_port: int = DEFAULT_GRPC_PORT
    """Port of the gRPC server "serve-web" hosts (the web viewer reads from it)."""
    web_port: int = DEFAULT_WEB_PORT
    """Port of the HTTP server "serve-web" hosts the web viewer on."""
    flush_interval: float | None = None
    """Seconds between hand-offs to the outputs: live viewers update this often. None: 0.2 s
    (rerun's own batching default) for up to 5 followers, growing with N to 1 s at 25 or more,
    because a hand-off costs an output a fixed amount of CPU per follower, whatever the number of
    steps in it."""
    block_steps: int = 2048
    """Steps per block; a full block is handed off at once."""
    max_pending: int = 64
    """Blocks an output may have queued before new ones are dropped (and counted): 64 hand-offs
    are >= 12 s of a run, more than rerun's 5 s connect attempt; memory <= 64 x 1.1 MB (paper)."""
    close_timeout: float = 30.0
    """Seconds ``close`` waits, in all, for the outputs to drain and finish their files."""
    application_id: str = "poscon"
    recording_id: str | None = None
    """Shared by all outputs of a sink; a fresh uuid when None."""

    def __post_init__(self) -> None:
        modes = tuple(self.modes)
        object.__setattr__(self, "modes", modes)
        if not modes:
            raise ScenarioError("--rerun", "no mode given")
        for m in modes:
            if m not in MODES:
                raise ScenarioError("--rerun", f"unknown mode {m!r} (modes: {', '.join(MODES)})")
        if len(set(modes)) != len(modes):
            raise ScenarioError("--rerun", f"a mode is given twice: {list(modes)}")
        _check_off_alone(modes)
        if "save" in modes:
            if self.save_path is None:
                raise ScenarioError("--rerun save", "needs a file to write (save_path)")
            object.__setattr__(self, "save_path", Path(self.save_path))
        check_url(self.url)
        for name in ("spawn_port", "grpc_port", "web_port"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 < v < 65536:
                raise ScenarioError(f"--rerun: {name}", f"must be a port number 1..65535, found {v!r}")
        if "serve-web" in modes and self.grpc_port == self.web_port:
            raise ScenarioError("--rerun serve-web", f"gRPC and web ports must differ (both {self.web_port})")
        if self.flush_interval is not None and not (
                isinstance(self.flush_interval, (int, float)) and 0 < self.flush_interval <= 10):
            raise ScenarioError("--rerun: flush_interval", f"must be in (0, 10] s, found {self.flush_interval!r}")
        for name in ("block_steps", "max_pending"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ScenarioError(f"--rerun: {name}", f"must be an integer >= 1, found {v!r}")
        if not self.close_timeout > 0:
            raise ScenarioError("--rerun: close_timeout", f"must be > 0, found {self.close_timeout!r}")

    @property
    def enabled(self) -> bool:
        return self.modes != ("off",)


def _check_off_alone(modes: Sequence[str]) -> None:
    if "off" in modes and len(modes) > 1:
        raise ScenarioError("--rerun", f"'off' cannot be combined with other modes: {list(modes)}")


def auto_flush_interval(n_followers: int) -> float:
    """0.2 s up to 5 followers, then 0.04 s per follower, at most 1 s."""
    return min(1.0, max(0.2, 0.04 * n_followers))


# ----------------------------------------------------------------------------------------------
# The command-line flags

_PORT_FLAGS = (("--rerun-web-port", "rerun_web_port", DEFAULT_WEB_PORT),
               ("--rerun-grpc-port", "rerun_grpc_port", DEFAULT_GRPC_PORT))
"""(flag, argparse dest, default) of the port flags."""


class _RerunModeAction(argparse.Action):
    """``--rerun MODE`` or ``--rerun connect URL``, repeatable; collects (mode, url|None) pairs."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        vals = list(values)
        mode = vals[0]
        if mode not in MODES:
            parser.error(f"argument --rerun: invalid mode {mode!r} (choose from {', '.join(MODES)})")
        url = None
        if len(vals) > 2 or (len(vals) == 2 and mode != "connect"):
            parser.error(f"argument --rerun: only 'connect' takes a value (a URL), found {vals} "
                         "(put --rerun after the positional arguments)")
        if len(vals) == 2:
            url = vals[1]
            if not url.startswith(URL_SCHEMES):
                parser.error(f"argument --rerun connect: {url!r} is not a rerun URL "
                             "(rerun+http://HOST:PORT/proxy); put --rerun after the positional arguments")
        got = list(getattr(namespace, self.dest, None) or [])
        got.append((mode, url))
        setattr(namespace, self.dest, got)


def add_rerun_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--rerun MODE [URL]`` (repeatable, default save), ``--rerun-url URL`` and the ports."""
    g = parser.add_argument_group("Rerun visualization")
    g.add_argument(
        "--rerun", action=_RerunModeAction, nargs="+", metavar=("MODE", "URL"), dest="rerun", default=None,
        help="save (default: run.rrd in the run directory), connect [URL] (stream to a running "
             f"viewer, default {DEFAULT_URL}), spawn (start a viewer; needs a display), serve-web "
             "(host the web viewer, prints its URL), off. Repeatable: --rerun save --rerun connect.",
    )
    g.add_argument("--rerun-url", metavar="URL", default=None,
                   help="the viewer 'connect' streams to (implies --rerun connect)")
    g.add_argument("--rerun-web-port", metavar="PORT", type=int, default=DEFAULT_WEB_PORT,
                   help=f"HTTP port of the web viewer for serve-web (default {DEFAULT_WEB_PORT})")
    g.add_argument("--rerun-grpc-port", metavar="PORT", type=int, default=DEFAULT_GRPC_PORT,
                   help=f"gRPC port of the spawned viewer / serve-web server (default {DEFAULT_GRPC_PORT})")


def rerun_argv(args: argparse.Namespace) -> list[str]:
    """The ``add_rerun_args`` flags of ``args`` as command-line words again, for a launcher that
    passes them on to the clock process: ``["--rerun", "connect", URL, "--rerun", "save", ...]``."""
    out: list[str] = []
    for mode, url in getattr(args, "rerun", None) or []:
        out += ["--rerun", mode] + ([url] if url else [])
    if getattr(args, "rerun_url", None):
        out += ["--rerun-url", args.rerun_url]
    for flag, dest, default in _PORT_FLAGS:
        v = getattr(args, dest, default)
        if v != default:
            out += [flag, str(v)]
    return out


def options_from_args(args: argparse.Namespace, run_dir: Path | str | None, *,
                      save_name: str = "run.rrd", default_modes: Sequence[str] = ("save",),
                      recording_id: str | None = None) -> RerunOptions:
    """The ``RerunOptions`` of parsed ``add_rerun_args`` flags; "save" writes ``run_dir/save_name``.

    With no ``--rerun`` flag the modes are ``default_modes`` ("save" for runs; replay uses "connect").
    Raises ``ScenarioError`` (exit code 2) for an invalid combination.
    """
    pairs: list[tuple[str, str | None]] = list(getattr(args, "rerun", None) or [])
    url_flag = getattr(args, "rerun_url", None)
    if not pairs:
        pairs = [(m, None) for m in default_modes]
    if url_flag is not None and not any(m == "connect" for m, _ in pairs):
        pairs.append(("connect", None))
    modes: list[str] = []
    url = url_flag
    for m, u in pairs:
        if u is not None:
            if url is not None and u != url:
                raise ScenarioError("--rerun connect", f"two different URLs: {url!r} and {u!r}")
            url = u
        if m not in modes:
            modes.append(m)
    _check_off_alone(modes)
    save_path = None
    if "save" in modes:
        if run_dir is None:
            raise ScenarioError("--rerun save", "there is no run directory to save run.rrd in")
        save_path = Path(run_dir) / save_name
    grpc_port = int(getattr(args, "rerun_grpc_port", DEFAULT_GRPC_PORT))
    return RerunOptions(
        modes=tuple(modes), save_path=save_path, url=url or DEFAULT_URL,
        spawn_port=grpc_port, grpc_port=grpc_port,
        web_port=int(getattr(args, "rerun_web_port", DEFAULT_WEB_PORT)), recording_id=recording_id,
    )
