"""The validated, frozen form of the flags every poscon runtime program shares: ``RuntimeOptions``.

It is the transport's configuration (``zenoh_bus`` builds the session from it) and holds no
argparse: ``shared.cli.args`` adds the flags to a parser and builds this record from them.
Validation happens here, so a bad value is a ``ScenarioError`` naming its flag however the
record was built (flags, launcher, test).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from poscon.shared.errors import ScenarioError
from poscon.shared.wire.keys import RUN_ID_RE

MODES = ("peer", "client", "router")
SCHED_POLICIES = ("batch", "normal")
DEFAULT_DEADLINE = 2.0
ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/[^\s]+$")
SECURE_PROTOCOL = "tls"
"""The only link protocol of a ``--secure`` session (mutual TLS: both sides show a certificate)."""

CA_CERT = "ca.crt"
"""The CA certificate in a ``--secure`` directory (``poscon certs init``); every process trusts it."""


def identity_files(secure: Path, name: str) -> tuple[Path, Path]:
    """(certificate, private key) of process ``name`` in the ``--secure`` directory."""
    return secure / f"{name}.crt", secure / f"{name}.key"


@dataclass(frozen=True, kw_only=True)
class RuntimeOptions:
    """Validated shared flags of one runtime process."""

    connect: tuple[str, ...] = ()
    """Endpoints this session connects to."""
    listen: tuple[str, ...] = ()
    """Endpoints this session listens on."""
    config: Path | None = None
    """Zenoh JSON5 config file (endpoints and mode from the flags win over it)."""
    mode: str | None = None
    """Zenoh mode: peer | client | router; None: the config file's, else peer."""
    run_id: str = "default"
    """Run id: a key segment and a payload field, so runs sharing a network never mix."""
    deadline: float = DEFAULT_DEADLINE
    """Seconds a step may take (and the bound on every shutdown wait)."""
    sched: str = "batch"
    """Linux scheduling policy of the process and its threads (``process.apply_sched``):
    ``batch`` (SCHED_BATCH: a woken process does not preempt a running one mid-step) or
    ``normal`` (SCHED_OTHER)."""
    pin_threads: bool = False
    """Pin a Python thread state on every zenoh thread (``gilpin``): a process-wide effect, so
    off unless asked; the runtime programs ask by default (``--pin-threads on``)."""
    zenoh_set: tuple[tuple[str, str], ...] = ()
    """``(config path, JSON5 value)`` pairs (``--zenoh-set PATH=VALUE``, in order) that
    ``zenoh_config`` inserts over the config file and poscon's defaults, before the endpoint
    flags: the knob for Zenoh settings no flag covers (lease, queues, TLS, ...). Checked against
    Zenoh's schema when the options are built."""
    secure: Path | None = None
    """``--secure DIR``: mutual TLS with the certificates in DIR (``poscon certs``) and the run's
    access-control list; every endpoint must then be ``tls/HOST:PORT``."""

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ScenarioError("--mode", f"must be one of {', '.join(MODES)}, found {self.mode!r}")
        if not RUN_ID_RE.match(self.run_id):
            raise ScenarioError("--run-id", f"must match {RUN_ID_RE.pattern}, found {self.run_id!r}")
        if not (math.isfinite(self.deadline) and 0 < self.deadline <= 3600):
            raise ScenarioError("--deadline", f"must be in (0, 3600] seconds, found {self.deadline!r}")
        for flag, endpoints in (("--connect", self.connect), ("--listen", self.listen)):
            for ep in endpoints:
                if not ENDPOINT_RE.match(ep):
                    raise ScenarioError(flag, f"not a Zenoh endpoint: {ep!r} (expected e.g. tcp/127.0.0.1:7447)")
        if self.sched not in SCHED_POLICIES:
            raise ScenarioError("--sched", f"must be one of {', '.join(SCHED_POLICIES)}, found {self.sched!r}")
        if self.config is not None and not self.config.is_file():
            raise ScenarioError(f"--config {self.config}", "no such Zenoh config file")
        if self.secure is not None:
            _check_secure(self)
        if self.zenoh_set:
            # only Zenoh knows its schema; imported here so that options without it (and --help)
            # never load zenoh
            from poscon.shared.transport.zenoh_bus import check_zenoh_set
            check_zenoh_set(self.zenoh_set)

    def argv(self) -> list[str]:
        """These options as command-line flags, the inverse of ``cli.args.runtime_options``
        (what a launcher passes on to its children)."""
        out: list[str] = []
        for ep in self.connect:
            out += ["--connect", ep]
        for ep in self.listen:
            out += ["--listen", ep]
        if self.config is not None:
            out += ["--config", str(self.config)]
        if self.mode is not None:
            out += ["--mode", self.mode]
        out += ["--run-id", self.run_id, "--deadline", repr(self.deadline), "--sched", self.sched,
                "--pin-threads", "on" if self.pin_threads else "off"]
        for path, value in self.zenoh_set:
            out += ["--zenoh-set", f"{path}={value}"]
        if self.secure is not None:
            out += ["--secure", str(self.secure)]
        return out


def _check_secure(opts: RuntimeOptions) -> None:
    """DIR holds a CA, and no endpoint flag names a protocol without TLS (a plain link would get
    a session nobody may talk to, since the access-control list knows only certificates)."""
    where = f"--secure {opts.secure}"
    if not opts.secure.is_dir():
        raise ScenarioError(where, "no such directory (create it with: poscon certs init DIR --scenario S)")
    if not (opts.secure / CA_CERT).is_file():
        raise ScenarioError(where, f"holds no CA certificate {CA_CERT} (create one with: poscon certs init)")
    for flag, endpoints in (("--connect", opts.connect), ("--listen", opts.listen)):
        for ep in endpoints:
            if not ep.startswith(f"{SECURE_PROTOCOL}/"):
                raise ScenarioError(flag, f"{ep!r}: with --secure every endpoint must be "
                                    f"{SECURE_PROTOCOL}/HOST:PORT (TLS has no Unix-socket variant)")
