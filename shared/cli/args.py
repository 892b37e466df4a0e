"""The flags every poscon runtime program shares, as argparse arguments (``add_runtime_args``),
and their conversion into the validated ``transport.options.RuntimeOptions`` (``runtime_options``);
also what the clock, the agents and the launchers read alike from their own flags: T
(``planned_steps``), ``--link-timeout`` (``check_link_timeout``) and the design (``runtime_design``).
Pure argparse, no zenoh at import, so ``--help`` stays instant (zenoh is loaded only to check
``--zenoh-set`` pairs).

    --connect EP      (repeatable) Zenoh endpoints to connect to, e.g. tcp/10.0.0.5:7447
    --listen EP       (repeatable) Zenoh endpoints to listen on; tcp/127.0.0.1:0 picks a free port
    --config FILE     a Zenoh JSON5 config file; the flags above override its endpoints and mode
    --mode M          peer | client | router (default: the config file's, else peer)
    --run-id ID       the run this process belongs to (in every key and every payload)
    --deadline S      seconds a step may take before the run is declared failed (default 2)
    --sched P         batch | normal: the process's Linux scheduling policy (default batch)
    --pin-threads B   on | off: keep a Python thread state on each zenoh thread (default on)
    --zenoh-set P=V   (repeatable) set Zenoh config path P to the JSON5 value V, over the config
                      file and poscon's defaults (the endpoint flags still win)
    --secure DIR      mutual TLS with the certificates in DIR (poscon certs) and the run's
                      access-control list; endpoints must then be tls/HOST:PORT
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from poscon.shared.errors import ScenarioError
from poscon.shared.transport.options import DEFAULT_DEADLINE, MODES, SCHED_POLICIES, RuntimeOptions

if TYPE_CHECKING:
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario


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
    add_process_args(g)


AGENT_LOSS = ("stop", "continue")
"""``--on-agent-loss``: what a run does when a follower's state stops coming (or its process ends)."""


def add_agent_loss_arg(parser: argparse.ArgumentParser) -> None:
    """``--on-agent-loss stop|continue``, the clock's, which ``poscon run`` passes on."""
    parser.add_argument("--on-agent-loss", choices=AGENT_LOSS, default="stop",
                        help="a follower lost mid-run (its state missing past the deadline, or its process "
                             "gone): stop the run (default), or continue without it, its links dropped and "
                             "its state held (it may rejoin with poscon follower --rejoin)")


def add_process_args(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The knobs of one runtime process (--sched, --pin-threads, --zenoh-set, --secure): also what a
    launcher takes once and passes on to every child (``process_kwargs``, ``RuntimeOptions.argv``)."""
    add_sched_arg(parser)
    parser.add_argument("--pin-threads", choices=("on", "off"), default="on",
                        help="keep a Python thread state on each zenoh thread (default on: less "
                             "system time per message; see deploy/RUNTIME.md)")
    parser.add_argument("--zenoh-set", action="append", default=[], metavar="PATH=VALUE",
                        help="set a Zenoh config path to a JSON5 value, over the config file and "
                             "the defaults (repeatable), e.g. transport/link/tx/lease=2000")
    parser.add_argument("--secure", type=Path, default=None, metavar="DIR",
                        help="mutual TLS with the certificates in DIR (made by poscon certs init) and an "
                             "access-control list from the scenario: only the run's processes join, each "
                             "speaks only on its own keys (see deploy/SECURITY.md)")


def add_sched_arg(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    parser.add_argument("--sched", choices=SCHED_POLICIES, default="batch",
                        help="Linux scheduling policy: batch (default; a woken agent waits for the running "
                             "one to block instead of preempting it mid-step) or normal")


def planned_steps(sc: "Scenario", steps: int | None) -> int:
    """T of a run: ``--steps`` if given, else the scenario's; ``ScenarioError`` below 1."""
    T = sc.steps if steps is None else steps
    if T < 1:
        raise ScenarioError("--steps", f"must be >= 1, found {T}")
    return T


def check_link_timeout(link_timeout: float | None, deadline: float, delays: bool) -> None:
    """``--link-timeout`` must be positive, below the deadline (else the clock aborts the step
    first), and is not combined with delayed links (a late delayed state is not modelled)."""
    if link_timeout is None:
        return
    if not (0 < link_timeout < deadline):
        raise ScenarioError("--link-timeout", f"must be in (0, --deadline = {deadline:g}) seconds, found {link_timeout!r}")
    if delays:
        raise ScenarioError("--link-timeout", "is not supported with a fault plan that delays links")


def runtime_design(sc: "Scenario", path: Path | None) -> "Design":
    """The design of a runtime program (``--design``): read from ``path`` (design.json) when
    given, else computed for ``sc``. The solvers are imported only then, so an agent started
    with a design file never loads them."""
    if path is not None:
        from poscon.shared.model.gains import read_design

        return read_design(path, sc)
    from poscon.shared.theory.design import resolve_design

    return resolve_design(sc)


def runtime_options(ns: argparse.Namespace) -> RuntimeOptions:
    """The shared flags of a parsed namespace, validated (``ScenarioError`` names the flag)."""
    return RuntimeOptions(connect=tuple(ns.connect), listen=tuple(ns.listen), config=ns.config,
                          mode=ns.mode, run_id=ns.run_id, deadline=float(ns.deadline), **process_kwargs(ns))


def process_kwargs(ns: argparse.Namespace) -> dict[str, Any]:
    """The ``RuntimeOptions`` fields of ``add_process_args``'s flags in ``ns``."""
    return {"sched": ns.sched, "pin_threads": ns.pin_threads == "on",
            "zenoh_set": tuple(_zenoh_pair(s) for s in ns.zenoh_set), "secure": ns.secure}


def _zenoh_pair(item: str) -> tuple[str, str]:
    path, eq, value = item.partition("=")
    if not eq or not path.strip():
        raise ScenarioError("--zenoh-set", f"expected PATH=VALUE, e.g. transport/link/tx/lease=2000, "
                            f"found {item!r}")
    return path.strip(), value.strip()
