"""The agent programs of a distributed run: ``poscon follower`` and ``poscon leader``.

    poscon follower SCENARIO --id I [--design FILE] [--steps T] [--seed S] [--delays]
                    [--link-timeout S] [--crash-at K ...] [--freeze-at K:SECONDS ...] [--rejoin]
                    [network flags]
    poscon leader SCENARIO [--steps T] [--seed S] [network flags]

Each parses its flags, builds its state machine (``follower.FollowerAgent``,
``leader.LeaderAgent``), sets up its process (scheduling policy, Zenoh's threads, signals, the
collector, the GIL-state pin if asked) and runs the agent on one Zenoh session to its end.
"""

from __future__ import annotations

import argparse
import threading
from pathlib import Path
from typing import Callable, Sequence

from typing import TYPE_CHECKING

from poscon.shared.cli.args import (add_runtime_args, check_link_timeout, planned_steps, runtime_design,
                                   runtime_options)
from poscon.shared.errors import ScenarioError

if TYPE_CHECKING:  # the state machines and the model load numpy: imported by the mains, so --help is instant
    from poscon.agents.base import AgentBase
    from poscon.shared.model.gains import FollowerGains
    from poscon.shared.model.scenario import Scenario
    from poscon.shared.transport.base import Bus
    from poscon.shared.transport.options import RuntimeOptions

FOLLOWER_DESCRIPTION = "One follower process of a distributed run."
LEADER_DESCRIPTION = "The leader process of a distributed run."


def agent_parser(prog: str, with_id: bool) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=FOLLOWER_DESCRIPTION if with_id else LEADER_DESCRIPTION)
    p.add_argument("scenario", help="scenario file or built-in name (paper, ...)")
    if with_id:
        p.add_argument("--id", type=int, required=True, help="this follower's id")
        p.add_argument("--design", type=Path, default=None,
                       help="design.json to read the gains from (default: compute them here)")
        p.add_argument("--delays", action="store_true",
                       help="the clock's fault plan delays links: hear every graph's key of each possible "
                            "neighbour and keep their last states, up to the plans' maximum delay (implied by a scenario whose "
                            "[[fault]] tables delay links)")
        p.add_argument("--link-timeout", type=float, default=None, metavar="SECONDS",
                       help="give up on a neighbour state still missing this long after the step could use it: "
                            "the step goes on without that link, recorded as dropped (default: wait)")
        p.add_argument("--crash-at", type=int, action="append", default=[], metavar="K",
                       help="at step K file the state and kill this process (SIGKILL): a planned crash "
                            "(the launcher passes it from the fault plan)")
        p.add_argument("--freeze-at", action="append", default=[], metavar="K:SECONDS",
                       help="at step K stop this process (SIGSTOP) for SECONDS: a planned freeze")
        p.add_argument("--rejoin", action="store_true",
                       help="restarted after a crash: resume where the clock says, from the state it holds")
    p.add_argument("--steps", type=int, default=None, help="T (default: the scenario's)")
    p.add_argument("--seed", type=int, default=None, help="seed of the initial states (default: the scenario's)")
    add_runtime_args(p)
    return p


def _gains(sc: Scenario, design_path: Path | None, fid: int) -> tuple[FollowerGains, float]:
    d = runtime_design(sc, design_path)
    return d.for_follower(fid), d.mu


def freeze_points(values: Sequence[str]) -> tuple[tuple[int, float], ...]:
    """``--freeze-at K:SECONDS`` values, checked (``ScenarioError`` naming the flag)."""
    out = []
    for v in values:
        k, _, sec = v.partition(":")
        try:
            step, seconds = int(k), float(sec)
        except ValueError:
            raise ScenarioError("--freeze-at", f"expected K:SECONDS, found {v!r}") from None
        if step < 0 or not 0 < seconds <= 3600:
            raise ScenarioError("--freeze-at", f"needs a step >= 0 and 0 < seconds <= 3600, found {v!r}")
        out.append((step, seconds))
    return tuple(out)


def run_agent(agent_factory: Callable[[Bus], AgentBase], opts: RuntimeOptions, identity: str,
              sc: Scenario) -> int:
    """Open the bus, run the agent to its end, close everything (also on SIGINT/SIGTERM).
    ``identity``: the process name (``transport.acl``) whose certificate a ``--secure`` run uses,
    under the run's access-control list."""
    # here, not at the top: the launcher and the clock import ``planned_steps`` without zenoh
    from poscon.shared.transport.acl import run_acl
    from poscon.shared.transport.process import SignalStop, prepare_runtime_process, quiet_gc
    from poscon.shared.transport.zenoh_bus import open_bus

    acl = None if opts.secure is None else run_acl(sc, opts.run_id, router="clock" if opts.mode == "client" else None)
    stop = threading.Event()
    prepare_runtime_process(opts)  # before zenoh starts its threads: they inherit the policy
    with SignalStop(stop) as sig:
        with open_bus(opts, identity=identity, acl=acl) as bus:
            agent = agent_factory(bus)
            agent.connect_to = opts.connect
            sig.also_wake(agent.wake)
            agent.start()
            quiet_gc()
            return agent.wait(stop)


def follower_main(argv: Sequence[str] | None = None) -> int:
    args = agent_parser("poscon follower", True).parse_args(argv)
    from poscon.agents.follower import FollowerAgent
    from poscon.shared.model.load import load_scenario
    from poscon.shared.transport.acl import follower_name

    opts = runtime_options(args)
    sc = load_scenario(args.scenario)
    if args.id not in sc.ids:
        raise ScenarioError(sc.source, f"no follower with id {args.id} (ids: {list(sc.ids)})")
    T = planned_steps(sc, args.steps)
    gains, mu = _gains(sc, args.design, args.id)
    delays = args.delays or (sc.faults is not None and sc.faults.has_delays)
    check_link_timeout(args.link_timeout, opts.deadline, delays)
    freezes = freeze_points(args.freeze_at)
    return run_agent(lambda bus: FollowerAgent(sc, gains, mu, args.id, bus, opts.run_id, T, args.seed,
                                                opts.deadline, delays=delays, link_timeout=args.link_timeout,
                                                crash_at=tuple(args.crash_at), freeze_at=freezes,
                                                rejoin=args.rejoin), opts, follower_name(args.id), sc)


def leader_main(argv: Sequence[str] | None = None) -> int:
    args = agent_parser("poscon leader", False).parse_args(argv)
    from poscon.agents.leader import LeaderAgent
    from poscon.shared.model.load import load_scenario
    from poscon.shared.transport.acl import LEADER

    opts = runtime_options(args)
    sc = load_scenario(args.scenario)
    T = planned_steps(sc, args.steps)
    return run_agent(lambda bus: LeaderAgent(sc, bus, opts.run_id, T, args.seed, opts.deadline), opts, LEADER, sc)
