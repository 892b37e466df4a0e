"""The clock program: ``poscon clock SCENARIO [--rate HZ] [--out DIR] [--window W] [--faults PLAN] [flags]``.

It parses the flags, loads the scenario, the fault plan (``--faults``, else the scenario's own
``[[fault]]`` tables; realized once for the run's sigma and seed) and the design, opens the Rerun sink (unless ``--rerun
off``, which never imports rerun), runs the ``clock.Clock`` on one Zenoh session, and writes the
run directory through the ``recorder.Recorder`` -- on success, on abort and on Ctrl-C. A Rerun
output that failed (``RerunSink.failures``, e.g. a ``run.rrd`` that could not be written) is an
error after the rest of the record is written: exit 1, naming the output.
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from poscon.coordinator.viz.options import RerunOptions, add_rerun_args, options_from_args
from poscon.shared.cli.args import add_agent_loss_arg, add_runtime_args, runtime_design, runtime_options
from poscon.shared.cli.exits import EXIT_INTERRUPTED, EXIT_OK
from poscon.shared.errors import RunError
from poscon.shared.wire.messages import DEFAULT_WINDOW, MAX_WINDOW, STARTUP_TIMEOUT

if TYPE_CHECKING:  # main() imports the runtime (numpy, zenoh): `poscon clock --help` stays instant
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario

SINK_READY_WAIT = 2.0
"""Seconds the clock gives the Rerun outputs to open (import, connect) while the agents start."""


def clock_parser(prog: str = "poscon clock") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="The clock of a distributed run: roll call, "
                                "grants, deadline, run record.")
    p.add_argument("scenario", help="scenario file or built-in name")
    p.add_argument("--design", type=Path, default=None, help="design.json (default: compute it)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default: runs/<scenario>-<run id>)")
    p.add_argument("--steps", type=int, default=None, help="T (default: the scenario's)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ", help="pace steps in real time (implies --window 1)")
    p.add_argument("--window", type=int, default=DEFAULT_WINDOW,
                   help=f"grant window W in 1..{MAX_WINDOW} (1 = strict lock-step; default {DEFAULT_WINDOW})")
    p.add_argument("--startup-timeout", type=float, default=STARTUP_TIMEOUT, metavar="S",
                   help=f"seconds to wait for every agent (default {STARTUP_TIMEOUT:g})")
    p.add_argument("--faults", type=Path, default=None, metavar="PLAN",
                   help="fault plan (TOML [[fault]] tables) to apply, instead of the scenario's own; "
                        "followers need --delays if it delays links")
    add_agent_loss_arg(p)
    p.add_argument("--progress", action="store_true", help="print 'progress K T' lines on stdout")
    add_runtime_args(p)
    add_rerun_args(p)
    return p


def open_sink(opts: RerunOptions, sc: Scenario, design: Design, metadata: dict) -> Any:
    """A RerunSink for ``opts``, or None for ``--rerun off`` (then nothing imports rerun).

    The sink's metadata gets ``"checks"``: the scenario checks of ``sc`` with ``design``
    (``run_checks``, computed only when a Rerun output is active)."""
    if not opts.enabled:
        return None
    from poscon.coordinator.viz.sink import RerunSink
    from poscon.shared.theory.checks import run_checks  # coordinator side only, and only for the viewer

    return RerunSink(opts, sc, design, {**metadata, "checks": run_checks(sc, design).to_json()})


def default_out(sc: Scenario, run_id: str) -> Path:
    return Path("runs") / f"{sc.name}-{run_id}"


def _print_progress(k: int, T: int) -> None:
    print(f"progress {k} {T}", flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    args = clock_parser().parse_args(argv)
    from poscon.shared.cli.args import planned_steps
    from poscon.coordinator.runtime.clock import Clock, ClockOptions
    from poscon.coordinator.runtime.faults import run_plan, run_realization
    from poscon.coordinator.runtime.recorder import Recorder, runtime_summary
    from poscon.shared.model.load import load_scenario
    from poscon.shared.transport.process import SignalStop, prepare_runtime_process, quiet_gc
    from poscon.shared.transport.acl import CLOCK
    from poscon.shared.transport.zenoh_bus import open_bus

    opts = runtime_options(args)
    # before zenoh and Rerun start threads (they inherit the policy); the hub layout: every agent talks to
    # the clock, whose callbacks must not hold up its keep-alives (process.runtime_layout)
    prepare_runtime_process(opts, hub=True)
    sc = load_scenario(args.scenario)
    acl = None
    if opts.secure is not None:
        from poscon.coordinator.security.certs import check_identity
        from poscon.shared.transport.acl import run_acl
        from poscon.shared.transport.zenoh_bus import log_link_rejections

        check_identity(opts.secure, CLOCK)  # a bad certificate: exit 2 naming the file, nothing opened
        acl = run_acl(sc, opts.run_id, router="clock" if opts.mode == "router" else None)
        log_link_rejections()  # a stranger's refused handshakes show in the clock's log
    T = planned_steps(sc, args.steps)
    pacing = ClockOptions(window=args.window, rate=args.rate, startup_timeout=args.startup_timeout,
                          on_agent_loss=args.on_agent_loss)
    plan = run_plan(sc, args.faults)
    faults = None if plan is None else run_realization(plan, sc, T, args.seed)
    design = runtime_design(sc, args.design)
    out = args.out if args.out is not None else default_out(sc, opts.run_id)
    sink = open_sink(options_from_args(args, out), sc, design,
                     {"scenario": sc.name, "N": sc.N, "mu": design.mu, "controller": sc.controller,
                      "run_id": opts.run_id, "steps": T})
    recorder = Recorder(sc, T, sink, faults=faults, out=out, design=design, seed=args.seed)  # streams to out
    stop = threading.Event()
    failures: list[str] = []
    try:
        with SignalStop(stop) as sig:
            with open_bus(opts, identity=CLOCK, acl=acl, locators=True) as bus:
                # where it really listens (a port 0 resolved): what agents elsewhere connect to
                print(f"listening {' '.join(bus.locators() or opts.listen) or '-'}", flush=True)
                if sink is not None:
                    # the agents start now: Rerun's start-up (import, connect) overlaps theirs, not step 0
                    sink.ready(SINK_READY_WAIT)
                clock = Clock(sc, bus, opts.run_id, T, args.seed, deadline=opts.deadline, options=pacing,
                              recorder=recorder, on_progress=_print_progress if args.progress else None,
                              faults=faults, design=design,
                              freezes=() if plan is None else tuple((f.agent, f.step, f.seconds) for f in plan.freezes))
                sig.also_wake(clock.wake)
                clock.start()
                quiet_gc()
                clock.run(stop)
            # the session is closed: agents see the clock leave only after End and their reports
            extra = runtime_summary(clock.outcome(), opts, opts.run_id, T)
            if sink is not None:
                sink.close()  # never raises; its counters go into summary.json
                extra["rerun"] = sink.stats()
                failures = sink.failures()
            if recorder.sink_error is not None:
                failures.append(recorder.sink_error)
            recorder.write(out, design, extra, last_complete=clock.last_complete, seed=args.seed)
    finally:
        if sink is not None:
            sink.close()  # idempotent; here for the ways out that skipped the one above
    failed = f"; Rerun output failed: {'; '.join(failures)}" if failures else ""
    if clock.error is not None:
        if stop.is_set():
            print(f"poscon clock: interrupted at step {clock.last_complete + 1}; partial record in {out}{failed}",
                  file=sys.stderr)
            return EXIT_INTERRUPTED
        raise RunError(f"{clock.error} (record up to step {clock.last_complete} in {out}){failed}",
                       agent=clock.error.agent, step=clock.error.step)
    if failures:
        raise RunError(f"Rerun output failed: {'; '.join(failures)} (the rest of the record is in {out})",
                       agent="clock", step=clock.last_complete)
    print(f"done {out}", flush=True)
    return EXIT_OK
