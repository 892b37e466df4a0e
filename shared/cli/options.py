"""The flags every poscon runtime program shares, and their validated, frozen form.

One helper, ``add_runtime_args``, adds them to a parser; ``runtime_options`` turns the parsed
namespace into ``RuntimeOptions``. Pure argparse: no zenoh here (``transport`` builds the Zenoh
config from these options), so ``--help`` stays instant.

    --connect EP      (repeatable) Zenoh endpoints to connect to, e.g. tcp/10.0.0.5:7447
    --listen EP       (repeatable) Zenoh endpoints to listen on; tcp/127.0.0.1:0 picks a free port
    --config FILE     a Zenoh JSON5 config file; the flags above override its endpoints and mode
    --mode M          peer | client | router (default: the config file's, else peer)
    --run-id ID       the run this process belongs to (in every key and every payload)
    --deadline S      seconds a step may take before the run is declared failed (default 2)
    --sched P         batch | normal: the process's Linux scheduling policy (default batch)
"""

from __future__ import annotations

import argparse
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
    """Linux scheduling policy of the process and its threads (``transport.apply_sched``):
    ``batch`` (SCHED_BATCH: a woken process does not preempt a running one mid-step) or
    ``normal`` (SCHED_OTHER)."""

    pin_threads: bool = False
    """Pin a Python thread state on every zenoh thread (``transport.gilpin``): a process-wide
    effect, so off unless asked; the runtime programs ask by default (``--pin-threads on``)."""

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ScenarioError("--mode", f"must be one of {', '.join(MODES)}, found {self.mode!r}")
        if not RUN_ID_RE.match(self.run_id):
            raise ScenarioError("--run-id", f"must match {RUN_ID_RE.pattern}, found {self.run_id!r}")
        if not (math.isfinite(self.deadline) and 0 < self.deadline <= 3600):
            raise ScenarioError("--deadline", f"must be in (0, 3600] seconds, found {self.deadline!r}")
        for ep in (*self.connect, *self.listen):
            if not ENDPOINT_RE.match(ep):
                raise ScenarioError("--connect/--listen", f"not a Zenoh endpoint: {ep!r} "
                                    "(expected e.g. tcp/127.0.0.1:7447)")
        if self.sched not in SCHED_POLICIES:
            raise ScenarioError("--sched", f"must be one of {', '.join(SCHED_POLICIES)}, found {self.sched!r}")
        if self.config is not None and not self.config.is_file():
            raise ScenarioError(str(self.config), "no such Zenoh config file")

    def argv(self) -> list[str]:
        """These options as command-line flags (what the launcher passes to its children)."""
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
        return out


def add_runtime_args(parser: argparse.ArgumentParser, *, run_id_required: bool = False) -> None:
    """Add the shared flags (one group) to ``parser``."""
    g = parser.add_argument_group("network (Zenoh) and run")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.5:7447")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable); port 0 picks a free one")
    g.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="Zenoh JSON5 config file (see deploy/); flags override its endpoints and mode")
    g.add_argument("--mode", choices=MODES, default=None,
                   help="Zenoh mode (default: the --config file's, else peer)")
    g.add_argument("--run-id", required=run_id_required, default="default", metavar="ID",
                   help="run id shared by every process of one run ([A-Za-z0-9_-], <= 64 chars)")
    g.add_argument("--deadline", type=float, default=DEFAULT_DEADLINE, metavar="SECONDS",
                   help=f"seconds a step may take before the run fails (default {DEFAULT_DEADLINE:g})")
    add_sched_arg(g)
    g.add_argument("--pin-threads", choices=("on", "off"), default="on",
                   help="keep a Python thread state on each zenoh thread (default on: ~40 %% less "
                        "system time per step; see transport/gilpin.py)")


def add_sched_arg(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    parser.add_argument("--sched", choices=SCHED_POLICIES, default="batch",
                        help="Linux scheduling policy: batch (default; a woken agent waits for the running "
                             "one to block instead of preempting it mid-step) or normal")


def runtime_options(ns: argparse.Namespace) -> RuntimeOptions:
    """The shared flags of a parsed namespace, validated (``ScenarioError`` names the flag)."""
    return RuntimeOptions(connect=tuple(ns.connect), listen=tuple(ns.listen), config=ns.config,
                          mode=ns.mode, run_id=ns.run_id, deadline=float(ns.deadline), sched=ns.sched,
                          pin_threads=getattr(ns, "pin_threads", "on") == "on")
