"""``poscon run [SCENARIO] [--out DIR] [--steps T] [--seed S] [--faults PLAN] ...``: a whole
distributed run on this machine.

1. loads the scenario (default ``paper``) and the fault plan (``--faults``, else the scenario's
   ``[[fault]]`` tables: a bad or unsupported plan ends here, exit 2, nothing started), computes
   the design once (``resolve_design``) and writes it to ``DIR/design.json``: every process reads
   its gains from there; the clock realizes the plan and sends it with its grants;
2. starts the clock (listening on a fresh Unix socket in a private directory, ``--transport
   unix``, the default on Linux, or on a free loopback port, ``--transport tcp``, retried on
   another if that one is taken meanwhile), waits for it to listen, then the leader and every
   follower, each a separate OS process (``subprocess``; with ``--spawn fork``, the default beyond
   20 followers, forked by one process that imported their modules once and never opened a
   session) in one process group, each
   with the same ``--sched`` (SCHED_BATCH by default) and ``--pin-threads`` (on by default);
3. shows progress, waits for the end, prints the summary, exits with the clock's status.

Topology (``--mode``, default ``auto``: peer up to 20 followers, router beyond): ``peer`` -- every process is a Zenoh peer listening on its own
socket or free loopback port, all connect to the clock, gossip links them directly (peers do not relay since
Zenoh 1.9); ``router`` -- the clock's session is a router and every agent a client of it.
Each run has a unique run id (in every key and payload), so two runs side by side never mix.

Faults: the clock realizes the plan and sends link faults with its grants; each follower carries
out its own crashes and freezes (``agent_fault_argv``: ``--crash-at``, ``--freeze-at``), and a
follower killed by its planned crash is started again with ``--rejoin`` when the plan restarts it.
``--link-timeout S`` is passed to every follower.

Nothing is left behind: Ctrl-C or SIGTERM of the launcher asks the clock to stop (it sends End and
writes the partial record), then terminates and finally kills the process group, each step bounded
by the deadline; the children also get SIGTERM if the launcher itself dies (PR_SET_PDEATHSIG).
The socket directory is removed on every way out but SIGKILL of the launcher itself.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import json
import os
import secrets
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Sequence

from poscon.coordinator.viz.options import add_rerun_args, options_from_args, rerun_argv
from poscon.shared.cli.args import add_agent_loss_arg, add_process_args, process_kwargs
from poscon.shared.cli.exits import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID, EXIT_OK
from poscon.shared.errors import RunError, ScenarioError
from poscon.shared.transport.options import DEFAULT_DEADLINE, RuntimeOptions
from poscon.shared.wire.messages import STARTUP_TIMEOUT

if TYPE_CHECKING:  # the run's modules load numpy: imported when a run is planned, so --help is instant
    from poscon.coordinator.runtime.clock import ClockOptions
    from poscon.coordinator.runtime.forked import ForkedProcess, ForkServerClient
    from poscon.shared.model.faults import FaultPlan
    from poscon.shared.model.scenario import Scenario

LISTEN_TIMEOUT = 30.0
"""Seconds the clock may take to open its session and listen."""
PORT_ATTEMPTS = 5
AUTO_PEER_MAX = 20
"""``--mode auto``: a peer mesh up to this many followers, a router beyond: one link per agent
instead of N + 1 costs memory and start-up in a large mesh, not speed (deploy/RUNTIME.md)."""
DEFAULT_TRANSPORT = "unix" if hasattr(socket, "AF_UNIX") and sys.platform.startswith("linux") else "tcp"
"""Local runs use Unix-domain sockets where they exist: the same Zenoh session API, at a lower
kernel cost per message than loopback TCP (deploy/RUNTIME.md)."""


@dataclass(frozen=True, kw_only=True)
class RunPlan:
    """Everything a launch needs, validated."""

    scenario_arg: str
    """What the children load (an absolute file path, or a built-in name)."""
    sc: Scenario
    out: Path
    steps: int
    seed: int | None
    pacing: ClockOptions
    """The clock's window, rate and roll-call timeout."""
    runtime: RuntimeOptions
    """Run id, deadline and the process knobs (``--sched``, ``--pin-threads``) of every child;
    each child's endpoints and mode are set per process."""
    mode: str
    rerun_argv: tuple[str, ...]
    quiet: bool
    transport: str = DEFAULT_TRANSPORT
    """``unix``: Unix-domain sockets in a private directory; ``tcp``: loopback TCP ports; ``tls``:
    loopback TLS ports with mutual authentication (``--secure DIR``)."""
    faults: Path | None = None
    """The fault plan file the clock applies (absolute), or None: the scenario's own, if any."""
    delays: bool = False
    """Whether the run's plan delays links (the followers then keep earlier states: ``--delays``)."""
    fault_plan: FaultPlan | None = None
    """The run's plan (given or the scenario's): the crashes and freezes the followers carry out."""
    link_timeout: float | None = None
    """``--link-timeout``: seconds a follower waits for a neighbour state before it goes on without."""
    fork_server: bool = False
    """``--spawn fork`` (or ``auto`` beyond ``AUTO_PEER_MAX`` followers): the agents are forked by
    one process that imported their modules once (``poscon.agents.forkserver``), not exec'd."""

    @property
    def run_id(self) -> str:
        return self.runtime.run_id

    @property
    def deadline(self) -> float:
        return self.runtime.deadline


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(3)


def _pdeathsig() -> None:  # runs in the child between fork and exec: keep it minimal
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except Exception:  # noqa: BLE001 -- not Linux: the process group still covers us
        pass


class Launch:
    """The child processes of one run and their shutdown."""

    def __init__(self, plan: RunPlan) -> None:
        self.plan = plan
        self.procs: dict[str, subprocess.Popen | ForkedProcess] = {}
        """name -> its process: a child of ours, or one the fork server forked (``--spawn fork``)."""
        self.pgid: int | None = None
        self.stop_signal: int | None = None
        self.t0 = time.time()
        self.py = [sys.executable, "-m", "poscon.coordinator.cli"]
        self.sock_dir: Path | None = None
        """Private directory of the run's Unix sockets (``--transport unix``), removed at the end."""
        from poscon.coordinator.runtime.faults import crashers, restarts
        self.restarts = restarts(plan.fault_plan, plan.steps)
        """follower -> the steps at which the plan restarts it after a crash, in order."""
        self.crashers = crashers(plan.fault_plan, plan.steps)
        """The followers the plan crashes: their SIGKILL is no failure."""
        self.endpoint: str | None = None
        self.forks: ForkServerClient | None = None
        """The fork server of ``--spawn fork``, started with the first agent."""

    def _endpoint(self, name: str) -> str:
        """A fresh listening endpoint for process ``name``."""
        if self.plan.transport == "unix":
            if self.sock_dir is None:
                # a socket path has at most 107 bytes: a long TMPDIR falls back to /tmp
                base = tempfile.gettempdir()
                try:
                    self.sock_dir = Path(tempfile.mkdtemp(prefix="poscon-", dir=base if len(base) <= 48 else "/tmp"))
                except OSError as e:
                    raise RunError(f"cannot create a directory for the run's Unix sockets ({e}); "
                                   "use --transport tcp") from None
            return f"unixsock-stream/{self.sock_dir / name}.sock"
        return f"{'tls' if self.plan.transport == 'tls' else 'tcp'}/127.0.0.1:{_free_port()}"

    def cleanup(self) -> None:
        if self.forks is not None:
            self.forks.close()
        if self.sock_dir is not None:
            shutil.rmtree(self.sock_dir, ignore_errors=True)

    # -- start ---------------------------------------------------------------------------------

    def _spawn(self, name: str, argv: list[str],
               stdout: int | IO = subprocess.DEVNULL) -> "subprocess.Popen | ForkedProcess":
        # with --spawn fork every agent is forked, its planned restarts too
        if self.plan.fork_server and name != "clock":
            if self.forks is None:
                from poscon.coordinator.runtime.forked import ForkServerClient

                self.forks = ForkServerClient(lambda cmd: self._popen(cmd, subprocess.PIPE, subprocess.PIPE),
                                             self.plan.run_id)
            p = self.forks.spawn(name, argv)
        else:
            p = self._popen(self.py + argv, stdout, subprocess.DEVNULL)
        self.procs[name] = p
        return p

    def _popen(self, cmd: list[str], stdout: int | IO, stdin: int) -> subprocess.Popen:
        """A child in the run's process group (the first one makes it), with a parent-death signal."""
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        p = subprocess.Popen(cmd, stdout=stdout, stdin=stdin, env=env,
                             process_group=0 if self.pgid is None else self.pgid, preexec_fn=_pdeathsig,
                             close_fds=True)
        if self.pgid is None:
            self.pgid = p.pid
        return p

    def _common(self, **network: object) -> list[str]:
        """--steps, --seed and the runtime flags of a child with its own ``network`` options."""
        pl = self.plan
        out = ["--steps", str(pl.steps)] + (["--seed", str(pl.seed)] if pl.seed is not None else [])
        return out + dataclasses.replace(pl.runtime, **network).argv()

    def start_clock(self) -> str:
        """Start the clock on a free port; returns the endpoint agents connect to."""
        pl = self.plan
        for attempt in range(PORT_ATTEMPTS):
            ep = self._endpoint(f"clock{attempt}")
            argv = ["clock", self.scenario_for("clock"), "--design", self.design_for("clock"), "--out", str(pl.out),
                    "--progress", *pl.pacing.argv(), *(["--faults", str(pl.faults)] if pl.faults else []),
                    *self._common(listen=(ep,), mode="router" if pl.mode == "router" else "peer"), *pl.rerun_argv]
            if self.pgid is not None:  # a previous attempt failed: start a fresh group
                self.pgid = None
            clock = self._spawn("clock", argv, stdout=subprocess.PIPE)
            if self._listening_line(clock) is not None:
                return ep
            clock.wait(timeout=5)
            if self.stop_signal is not None:
                raise KeyboardInterrupt
            if clock.returncode == EXIT_INVALID:  # it said why on stderr; another port changes nothing
                raise ScenarioError("poscon clock", "refused its arguments (see its message above)")
        raise RunError(f"the clock could not listen on a free loopback port ({PORT_ATTEMPTS} attempts)",
                       agent="clock", step=-1)

    def _listening_line(self, p: subprocess.Popen) -> str | None:
        """The ``listening ENDPOINTS`` line of process p, within LISTEN_TIMEOUT; None if it ended
        or said nothing such. Other lines are passed on to stderr: Zenoh's own log (``RUST_LOG``,
        a --secure clock's TLS refusals) is on stdout."""
        end = time.monotonic() + LISTEN_TIMEOUT
        line = self._read_line(p, LISTEN_TIMEOUT)
        while line is not None and not line.startswith("listening") and time.monotonic() < end:
            print(line, file=sys.stderr)
            line = self._read_line(p, max(0.0, end - time.monotonic()))
        return line if line is not None and line.startswith("listening") else None

    def _read_line(self, p: subprocess.Popen, timeout: float) -> str | None:
        sel = selectors.DefaultSelector()
        sel.register(p.stdout, selectors.EVENT_READ)
        try:
            end = time.monotonic() + timeout
            while time.monotonic() < end and self.stop_signal is None:
                if sel.select(timeout=0.1):
                    raw = p.stdout.readline()
                    return raw.decode(errors="replace").strip() if raw else None
                if p.poll() is not None:
                    return None
            return None
        finally:
            sel.close()

    def _net(self, name: str) -> list[str]:
        """The network flags of agent ``name``."""
        pl = self.plan
        # a peer must listen where the others reach it (no relaying since Zenoh 1.9); with
        # tcp the agent picks a free port itself, a socket path is chosen here
        listen = (self._endpoint(name),) if pl.mode != "router" and pl.transport == "unix" else ()
        return self._common(connect=(self.endpoint,), mode="client" if pl.mode == "router" else "peer", listen=listen)

    def scenario_for(self, name: str) -> str:
        """The scenario argument of process ``name`` (``clock``, ``leader``, ``follower I``): here
        the same for all; a placement over hosts gives each host's own copy."""
        return self.plan.scenario_arg

    def design_for(self, name: str) -> str:
        """The design.json process ``name`` reads."""
        return str(self.plan.out / "design.json")

    def follower_argv(self, fid: int, resume: int = 0) -> list[str]:
        """The ``poscon follower`` command line of follower fid (``resume`` > 0: its restart)."""
        from poscon.coordinator.runtime.faults import agent_fault_argv

        pl = self.plan
        tag = f"follower{fid}" + (f"-{resume}" if resume else "")
        name = f"follower {fid}"
        return ["follower", self.scenario_for(name), "--id", str(fid), "--design", self.design_for(name),
                *(["--delays"] if pl.delays else []),
                *(["--link-timeout", repr(pl.link_timeout)] if pl.link_timeout is not None else []),
                *agent_fault_argv(pl.fault_plan, pl.steps, fid, resume), *(["--rejoin"] if resume else []),
                *self._net(tag)]

    def start_agents(self, endpoint: str) -> None:
        pl = self.plan
        self.endpoint = endpoint
        self._spawn("leader", ["leader", self.scenario_for("leader"), *self._net("leader")])
        for f in pl.sc.followers:
            self._spawn(f"follower {f.id}", self.follower_argv(f.id))

    def _restart_crashed(self) -> None:
        """Start again every follower its planned crash killed (SIGKILL) that the plan restarts."""
        for fid, resumes in self.restarts.items():
            name = f"follower {fid}"
            p = self.procs.get(name)
            if resumes and p is not None and p.poll() == -signal.SIGKILL:
                self._spawn(name, self.follower_argv(fid, resumes.pop(0)))

    def _planned_exit(self, name: str, p: subprocess.Popen) -> bool:
        """Whether an agent's exit is its planned crash (SIGKILL of a follower with a crash)."""
        return name.startswith("follower ") and p.returncode == -signal.SIGKILL and int(name.split()[1]) in self.crashers

    # -- run -----------------------------------------------------------------------------------

    def watch(self) -> int:
        """Follow the clock's progress until it exits; returns its exit code."""
        clock = self.procs["clock"]
        pl = self.plan
        sel = selectors.DefaultSelector()
        sel.register(clock.stdout, selectors.EVENT_READ)
        agent_died_at: float | None = None
        dead: list[tuple[str, int]] = []  # the agents ended by then, with their exit codes
        tty = sys.stderr.isatty()
        last_shown = -1.0
        try:
            while True:
                if self.stop_signal is not None:
                    return self._interrupt()
                for _ in sel.select(timeout=0.2):
                    raw = clock.stdout.readline()
                    if not raw:
                        sel.unregister(clock.stdout)
                        break
                    line = raw.decode(errors="replace").strip()
                    if not line.startswith(("progress ", "done ")):
                        print(line, file=sys.stderr)  # Zenoh's log lines (TLS refusals under --secure)
                    elif line.startswith("progress ") and not pl.quiet:
                        k, T = (int(v) for v in line.split()[1:3])
                        now = time.monotonic()
                        if tty:
                            print(f"\rstep {k}/{T}", end="", file=sys.stderr, flush=True)
                        elif now - last_shown > 2.0 or k == T:
                            print(f"step {k}/{T}", file=sys.stderr, flush=True)
                            last_shown = now
                if clock.poll() is not None:
                    if tty and not pl.quiet:
                        print(file=sys.stderr)
                    return clock.returncode
                if self.restarts:
                    self._restart_crashed()
                if agent_died_at is None and pl.pacing.on_agent_loss == "stop":
                    dead = [(n, p.returncode) for n, p in self.procs.items()
                            if n != "clock" and p.poll() not in (None, 0) and not self._planned_exit(n, p)]
                    if dead:
                        agent_died_at = time.monotonic()
                # The clock notices a dead agent (liveliness) and ends the run; if it does not
                # within the deadline, end it ourselves: SIGTERM, so a clock that still runs writes
                # its partial record ("interrupted"); a hung one is killed and writes none. The
                # agents named are those dead when the first death was seen.
                if agent_died_at is not None and time.monotonic() - agent_died_at > pl.deadline + 3.0:
                    names = ", ".join(f"{n} ({f'signal {-rc}' if rc < 0 else f'exit code {rc}'})" for n, rc in dead)
                    print(f"poscon run: {names} ended and the clock did not end the run within "
                          f"{pl.deadline + 3.0:g} s; stopping it", file=sys.stderr)
                    self.stop_all()
                    return EXIT_FAILED
        finally:
            sel.close()

    def _interrupt(self) -> int:
        clock = self.procs.get("clock")
        if clock is not None and clock.poll() is None:
            try:
                clock.send_signal(signal.SIGTERM)  # the clock sends End and writes the partial record
            except ProcessLookupError:
                pass
            try:
                clock.wait(timeout=self.plan.deadline + 3.0)
            except subprocess.TimeoutExpired:
                pass
        self.stop_all()
        return EXIT_INTERRUPTED

    def stop_all(self, grace: float | None = None) -> None:
        """Wait for the children (bounded), then SIGTERM the group, then SIGKILL it. Reaps all."""
        self._wait_all(self.plan.deadline + 2.0 if grace is None else grace)
        for sig, wait in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
            if all(p.poll() is not None for p in self.procs.values()):
                break
            self._killpg(sig)
            self._wait_all(wait)
        self._killpg(signal.SIGKILL)  # anything that slipped out of our Popen objects but not the group

    def _wait_all(self, seconds: float) -> None:
        """Reap every child that exits within ``seconds`` in all (one deadline, not one each)."""
        end = time.monotonic() + seconds
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass

    def _killpg(self, sig: int) -> None:
        if self.pgid is None:
            return
        try:
            os.killpg(self.pgid, sig)
        except (ProcessLookupError, PermissionError):
            pass


# -- command line --------------------------------------------------------------------------------


def run_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="poscon run", description="Run a scenario distributed: clock, leader and "
                                "every follower as separate processes on this machine (Zenoh on loopback).")
    p.add_argument("scenario", nargs="?", default="paper", help="scenario file or built-in name (default: paper)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default: runs/<scenario>-<run id>)")
    p.add_argument("--steps", type=int, default=None, help="T (default: the scenario's)")
    p.add_argument("--seed", type=int, default=None, help="seed of the initial states (default: the scenario's)")
    p.add_argument("--window", type=int, default=None, help="grant window W (1 = strict lock-step; default: the clock's)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ", help="pace the steps in real time (implies W = 1)")
    p.add_argument("--deadline", type=float, default=DEFAULT_DEADLINE, metavar="S",
                   help=f"seconds a step may take before the run fails (default {DEFAULT_DEADLINE:g})")
    p.add_argument("--mode", choices=("auto", "peer", "router"), default="auto",
                   help="peer: a mesh of peers; router: the clock routes, agents are clients; auto (default): "
                        f"peer up to {AUTO_PEER_MAX} followers, router beyond")
    p.add_argument("--transport", choices=("unix", "tcp"), default=DEFAULT_TRANSPORT,
                   help="how the local processes talk: unix (Unix-domain sockets, the default on Linux) "
                        "or tcp (loopback ports)")
    add_process_args(p)
    p.add_argument("--faults", type=Path, default=None, metavar="PLAN",
                   help="fault plan (TOML [[fault]] tables: drop, bernoulli, gilbert, delay, crash, freeze), "
                        "instead of the scenario's own; equals poscon simulate --faults PLAN")
    add_agent_loss_arg(p)
    p.add_argument("--link-timeout", type=float, default=None, metavar="S",
                   help="a follower goes on without a neighbour state that has not come S seconds after it "
                        "could use it (recorded as a dropped link; replay with simulate --faults-from)")
    p.add_argument("--spawn", choices=("auto", "exec", "fork"), default="auto",
                   help="how the leader and the followers start: exec (each its own interpreter), fork "
                        "(forked by one process that imported their modules once: start-up 3x shorter "
                        "and memory per follower 2x smaller at N = 100; ps -o comm names each agent), "
                        f"auto (default): exec up to {AUTO_PEER_MAX} followers, fork beyond")
    p.add_argument("--run-id", default=None, help="run id (default: a fresh unique one)")
    p.add_argument("--startup-timeout", type=float, default=STARTUP_TIMEOUT, metavar="S",
                   help=f"seconds to wait for every agent to be present (default {STARTUP_TIMEOUT:g})")
    p.add_argument("--quiet", action="store_true", help="no progress, only the summary")
    add_rerun_args(p)
    return p


def plan_from_args(args: argparse.Namespace) -> RunPlan:
    """The validated plan (``ScenarioError`` names the flag: exit 2 before any process starts)."""
    from poscon.shared.cli.args import planned_steps
    from poscon.coordinator.runtime.clock import ClockOptions
    from poscon.coordinator.runtime.faults import run_plan
    from poscon.shared.model.load import load_scenario

    sc = load_scenario(args.scenario)
    path = Path(args.scenario)
    scenario_arg = str(path.resolve()) if path.is_file() else args.scenario
    from poscon.shared.cli.args import check_link_timeout

    faults = run_plan(sc, args.faults)  # a bad plan names file, fault and field here, before any process
    runtime = RuntimeOptions(run_id=args.run_id or new_run_id(), deadline=float(args.deadline),
                             **process_kwargs(args))
    pacing = ClockOptions(rate=args.rate, startup_timeout=float(args.startup_timeout), on_agent_loss=args.on_agent_loss,
                          **({} if args.window is None else {"window": args.window}))
    out = args.out if args.out is not None else Path("runs") / f"{sc.name}-{runtime.run_id}"
    options_from_args(args, out)  # the --rerun flags are the clock's: checked here first
    transport = args.transport
    if runtime.secure is not None:
        from poscon.coordinator.security.certs import check_run
        from poscon.shared.transport.acl import process_names

        check_run(runtime.secure, process_names(sc))  # every certificate, before any process starts
        transport = "tls"
    mode = args.mode if args.mode != "auto" else ("peer" if sc.N <= AUTO_PEER_MAX else "router")
    delays = faults is not None and faults.has_delays
    check_link_timeout(args.link_timeout, runtime.deadline, delays)
    return RunPlan(scenario_arg=scenario_arg, sc=sc, out=out.resolve(), steps=planned_steps(sc, args.steps),
                   seed=args.seed, pacing=pacing, runtime=runtime, mode=mode, rerun_argv=tuple(rerun_argv(args)),
                   quiet=args.quiet, transport=transport,
                   faults=None if args.faults is None else args.faults.resolve(),
                   delays=delays, fault_plan=faults, link_timeout=args.link_timeout,
                   fork_server=args.spawn == "fork" or (args.spawn == "auto" and sc.N > AUTO_PEER_MAX))


def print_summary(plan: RunPlan, t0: float, rc: int) -> None:
    try:
        s = json.loads((plan.out / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        print(f"poscon run: no summary written (exit {rc}); run directory {plan.out}", file=sys.stderr)
        return
    if s.get("status") == "running":  # the clock's first summary: it never wrote its last one
        print(f"poscon run: the clock ended before it finished its record (killed?): partial record, up to its last "
              f"flush, in {plan.out} (every poscon command reads it as a run directory)", file=sys.stderr)
        return
    rt = s.get("runtime", {})
    step0 = rt.get("step0_wall_time")
    lines = [f"run {plan.run_id}: {plan.sc.name}, {plan.sc.N} followers, {s.get('status', '?')}, "
             f"steps 0..{rt.get('last_complete_step')} of {plan.steps}"]
    if rt.get("steps_per_s"):
        lines.append(f"  speed     {rt['steps_per_s']:.0f} steps/s (window {rt.get('window')}, {rt.get('mode')} mode)")
    if step0:
        lines.append(f"  startup   {step0 - t0:.2f} s from launch to step 0")
    d = (s.get("dropped") or {}).get("total") or {}
    # messages let go at their receivers, by reason: not the plan's link-steps ("faults:" below)
    lines.append("  messages  dropped: " + (", ".join(f"{k} {v}" for k, v in sorted(d.items())) or "none"))
    if "error" in s:
        lines.append(f"  error     {s['error']['message']}")
    if "followers" in s:  # the same table as `poscon simulate`
        from poscon.shared.record.summary import format_summary

        lines += ["", format_summary(s)]
        hint = gains_hint(plan)
        if hint:
            lines.append(hint)
    lines.append(f"\nrun record: {plan.out}")
    print("\n".join(lines))


def gains_hint(plan: RunPlan) -> str | None:
    """The line that says why a run looks failed when its gains violate the hypotheses (the same
    line as ``poscon simulate``'s), from the run's own design.json; None if they do not."""
    from poscon.shared.model.gains import read_design
    from poscon.shared.theory.checks import gains_hint as hint_for

    try:
        design = read_design(plan.out / "design.json", plan.sc)
    except (OSError, ValueError):
        return None
    return hint_for(plan.sc, design)


def drive(launch: Launch) -> int:
    """Start, watch and tear down ``launch`` under SIGINT/SIGTERM; returns the exit code (what
    ``poscon run`` and ``poscon launch`` share)."""
    old = {}

    def on_signal(signum: int, _frame: object) -> None:
        launch.stop_signal = signum

    for s in (signal.SIGINT, signal.SIGTERM):
        old[s] = signal.signal(s, on_signal)
    rc = EXIT_FAILED
    try:
        endpoint = launch.start_clock()
        launch.start_agents(endpoint)
        rc = launch.watch()
        launch.stop_all()
    except KeyboardInterrupt:
        rc = EXIT_INTERRUPTED
    finally:
        if any(p.poll() is None for p in launch.procs.values()):
            launch.stop_all(grace=0.0 if launch.stop_signal is not None else None)
        launch.cleanup()
        for s, h in old.items():
            signal.signal(s, h)
    if launch.stop_signal is not None:
        rc = EXIT_INTERRUPTED
    return rc


def main(argv: Sequence[str] | None = None) -> int:
    t0 = time.time()
    args = run_parser().parse_args(argv)
    plan = plan_from_args(args)
    plan.out.mkdir(parents=True, exist_ok=True)
    from poscon.shared.theory.design import resolve_design  # coordinator side only: scipy lives here
    from poscon.shared.model.gains import write_design
    write_design(resolve_design(plan.sc), plan.out / "design.json")

    launch = Launch(plan)
    launch.t0 = t0
    rc = drive(launch)
    print_summary(plan, t0, rc)
    if rc not in (EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID):
        rc = EXIT_FAILED
    return rc


if __name__ == "__main__":
    sys.exit(main())
