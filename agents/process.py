"""The agent programs of a distributed run: ``poscon follower`` and ``poscon leader``.

    poscon follower SCENARIO --id I [--design FILE] [--steps T] [--seed S] [--delays] [network flags]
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

from poscon.shared.cli.args import add_runtime_args, runtime_options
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
    p.add_argument("--steps", type=int, default=None, help="T (default: the scenario's)")
    p.add_argument("--seed", type=int, default=None, help="seed of the initial states (default: the scenario's)")
    add_runtime_args(p)
    return p


def planned_steps(sc: Scenario, steps: int | None) -> int:
    """T of a run: ``--steps`` if given, else the scenario's; ``ScenarioError`` below 1."""
    T = sc.steps if steps is None else steps
    if T < 1:
        raise ScenarioError("--steps", f"must be >= 1, found {T}")
    return T


def _gains(sc: Scenario, design_path: Path | None, fid: int) -> tuple[FollowerGains, float]:
    from poscon.shared.model.gains import read_design

    if design_path is not None:
        d = read_design(design_path, sc)
    else:  # lazy: only a follower started without a design pays for the solvers
        from poscon.shared.theory.design import resolve_design
        d = resolve_design(sc)
    return d.for_follower(fid), d.mu


def run_agent(agent_factory: Callable[[Bus], AgentBase], opts: RuntimeOptions) -> int:
    """Open the bus, run the agent to its end, close everything (also on SIGINT/SIGTERM)."""
    # here, not at the top: the launcher and the clock import ``planned_steps`` without zenoh
    from poscon.shared.transport.process import SignalStop, prepare_runtime_process, quiet_gc
    from poscon.shared.transport.zenoh_bus import open_bus

    stop = threading.Event()
    prepare_runtime_process(opts)  # before zenoh starts its threads: they inherit the policy
    with SignalStop(stop) as sig:
        with open_bus(opts) as bus:
            agent = agent_factory(bus)
            sig.also_wake(agent.wake)
            agent.start()
            quiet_gc()
            return agent.wait(stop)


def follower_main(argv: Sequence[str] | None = None) -> int:
    args = agent_parser("poscon follower", True).parse_args(argv)
    from poscon.agents.follower import FollowerAgent
    from poscon.shared.model.load import load_scenario

    opts = runtime_options(args)
    sc = load_scenario(args.scenario)
    if args.id not in sc.ids:
        raise ScenarioError(sc.source, f"no follower with id {args.id} (ids: {list(sc.ids)})")
    T = planned_steps(sc, args.steps)
    gains, mu = _gains(sc, args.design, args.id)
    delays = args.delays or (sc.faults is not None and sc.faults.has_delays)
    return run_agent(lambda bus: FollowerAgent(sc, gains, mu, args.id, bus, opts.run_id, T, args.seed,
                                                opts.deadline, delays=delays), opts)


def leader_main(argv: Sequence[str] | None = None) -> int:
    args = agent_parser("poscon leader", False).parse_args(argv)
    from poscon.agents.leader import LeaderAgent
    from poscon.shared.model.load import load_scenario

    opts = runtime_options(args)
    sc = load_scenario(args.scenario)
    T = planned_steps(sc, args.steps)
    return run_agent(lambda bus: LeaderAgent(sc, bus, opts.run_id, T, args.seed, opts.deadline), opts)
