"""``poscon launch PLACEMENT.toml``: one distributed run over the hosts of a placement file.

1. parses the placement and places every process (``placement``), loads the scenario and the
   fault plan, builds the same ``RunPlan`` as ``poscon run``;
2. probes every host (``hosts.probe``: its command prefix runs, its address is its own, poscon
   imports there) -- any problem is exit 2, nothing started;
3. writes the run's inputs (scenario, design, fault plan) to ``OUT/launch/``, copies them to each
   remote host's work directory and checks, on every host through its prefix, that it reads the
   same bytes (sha256);
4. starts the router process if any, the clock on its host listening on the placement's address
   and port, then the leader and the followers on theirs with ``--connect``/``--listen``;
5. shows the progress and the summary of ``poscon run`` (its ``Launch.watch``, ``print_summary``),
   copies the run directory back from a remote clock host, and tears everything down on success,
   error and Ctrl-C: the process group of the local commands (``ip netns exec`` runs in it), and
   every remote process by its pid.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
import sys
import time
from importlib import resources
from pathlib import Path
from typing import IO

from poscon.coordinator.launch import hosts as hostops
from poscon.coordinator.launch.placement import Host, Placement, assign, peer_ports
from poscon.coordinator.runtime.launcher import Launch, RunPlan, new_run_id
from poscon.shared.cli.exits import EXIT_FAILED, EXIT_INTERRUPTED
from poscon.shared.errors import RunError, ScenarioError
from poscon.shared.model.graphs import link_partners
from poscon.shared.model.scenario import agent_name
from poscon.shared.transport.options import RuntimeOptions

INPUTS = "launch"
"""The folder of the run directory that holds the inputs every host reads."""
RUN_KEYS_RUNTIME = {"deadline": float, "sched": str, "pin_threads": bool, "zenoh_set": list}
RUN_KEYS_PACING = {"window": int, "rate": float, "startup_timeout": float, "on_agent_loss": str}
RUN_KEYS_AGENTS = {"link_timeout": float}


def _run_options(pl: Placement, run_id: str) -> tuple[RuntimeOptions, object, dict]:
    """The ``[run]`` table as the runtime's own records (their checks, named after the file)."""
    from argparse import Namespace

    from poscon.coordinator.runtime.clock import ClockOptions
    from poscon.shared.cli.args import process_kwargs

    rt: dict = {}
    pace: dict = {}
    agents: dict = {}
    try:
        for key, value in pl.run.items():
            kind = RUN_KEYS_RUNTIME.get(key) or RUN_KEYS_PACING.get(key) or RUN_KEYS_AGENTS[key]
            if kind is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
                raise ScenarioError(key, f"must be {kind.__name__}, found {value!r}")
            (pace if key in RUN_KEYS_PACING else agents if key in RUN_KEYS_AGENTS else rt)[key] = value
        knobs = process_kwargs(Namespace(sched=rt.pop("sched", "batch"), pin_threads="on" if rt.pop("pin_threads", True)
                                         else "off", zenoh_set=[str(v) for v in rt.pop("zenoh_set", [])], secure=None))
        runtime = RuntimeOptions(run_id=run_id, **rt, **knobs)
        from poscon.shared.cli.args import check_link_timeout
        check_link_timeout(agents.get("link_timeout"), runtime.deadline, False)
        return runtime, ClockOptions(**pace), agents
    except ScenarioError as e:
        raise ScenarioError(f"{pl.source}: run: {e.where.lstrip('-').replace('-', '_')}", e.problem) from None


def plan_placement(pl: Placement, *, out: Path | None, run_id: str | None, rerun_argv: tuple[str, ...],
                   quiet: bool) -> tuple[RunPlan, dict[str, str]]:
    """The run plan of a placement and where each process goes (``ScenarioError``: exit 2)."""
    from poscon.shared.cli.args import planned_steps
    from poscon.coordinator.runtime.faults import run_plan
    from poscon.shared.model.load import load_scenario

    try:
        sc = load_scenario(pl.scenario)
        steps = planned_steps(sc, pl.steps)
    except ScenarioError as e:  # named after the placement too: the user edits that file
        raise ScenarioError(f"{pl.source}: {'steps' if e.where == '--steps' else 'scenario'}", str(e)) from None
    where = assign(pl, sc.ids)
    faults = run_plan(sc, pl.faults)
    runtime, pacing, agents = _run_options(pl, run_id or pl.run_id or new_run_id())
    if agents.get("link_timeout") is not None and faults is not None and faults.has_delays:
        raise ScenarioError(f"{pl.source}: run: link_timeout", "is not supported with a fault plan that delays links")
    out = out or pl.out or Path("runs") / f"{sc.name}-{runtime.run_id}"
    mode = "router" if pl.topology.mode == "router" else "peer"
    plan = RunPlan(scenario_arg=str((out / INPUTS / "scenario.toml").resolve()), sc=sc, out=out.resolve(),
                   steps=steps, seed=pl.seed, pacing=pacing, runtime=runtime, mode=mode,
                   rerun_argv=rerun_argv, quiet=quiet, transport="tcp",
                   faults=(out / INPUTS / "faults.toml").resolve() if pl.faults else None,
                   delays=faults is not None and faults.has_delays, fault_plan=faults,
                   link_timeout=agents.get("link_timeout"))
    return plan, where


def probe_hosts(pl: Placement, where: dict[str, str]) -> None:
    """Every host that runs something answers, owns its address and can listen where it must:
    the clock's (or the router process's) port, and a mesh's agent ports (``peer_ports``)."""
    listens: dict[str, dict[int, str]] = {name: {} for name in dict.fromkeys(where.values())}
    hub = "router" if "router" in where else "clock"
    listens[where[hub]][pl.topology.port] = hub
    ids = [int(name.split()[1]) for name in where if name.startswith("follower ")]
    for agent, port in peer_ports(pl, ids).items():
        listens[where[agent]][port] = agent
    for name, ports in listens.items():
        hostops.probe(pl.source, pl.hosts[name], ports)


def scenario_text(spec: str) -> bytes:
    """The bytes every host loads: the scenario file, or the built-in's own TOML."""
    path = Path(spec)
    if path.is_file():
        return path.read_bytes()
    return resources.files("poscon.shared.model.builtin").joinpath(f"{spec}.toml").read_bytes()


def stage_inputs(pl: Placement, plan: RunPlan) -> dict[str, Path]:
    """Write the run's inputs to OUT/launch/ (the design computed here unless given)."""
    from poscon.shared.model.gains import read_design, write_design

    folder = plan.out / INPUTS
    folder.mkdir(parents=True, exist_ok=True)
    files = {"scenario": folder / "scenario.toml", "design": folder / "design.json"}
    files["scenario"].write_bytes(scenario_text(pl.scenario))
    if pl.design is not None:
        read_design(pl.design, plan.sc)  # a design for another scenario ends here, named
        shutil.copyfile(pl.design, files["design"])
    else:
        from poscon.shared.theory.design import resolve_design  # coordinator side only: scipy lives here
        write_design(resolve_design(plan.sc), files["design"])
    shutil.copyfile(files["design"], plan.out / "design.json")  # where `poscon run` has it (the clock rewrites it)
    if pl.faults is not None:
        files["faults"] = folder / "faults.toml"
        shutil.copyfile(pl.faults, files["faults"])
    shutil.copyfile(pl.source, folder / "placement.toml")
    return files


class PlacedLaunch(Launch):
    """``Launch`` with every process started on its placed host through the host's prefix."""

    def __init__(self, plan: RunPlan, pl: Placement, where: dict[str, str], files: dict[str, Path]) -> None:
        super().__init__(plan)
        self.pl, self.where, self.files = pl, where, files
        self.ports = peer_ports(pl, plan.sc.ids) if plan.mode != "router" else {}
        """Mesh: agent name -> the port it listens on (empty: free ports)."""
        self.partners = link_partners(plan.sc) if self.ports else {}
        """Mesh with fixed ports: agent id -> the agents it exchanges states with in some graph."""
        self.started_remote: set[str] = set()
        """Remote hosts on which some process was started (their pid files)."""

    # -- where things are on each host ----------------------------------------------------------

    def workdir(self, host: Host) -> str:
        return host.workdir or f"/tmp/poscon-launch-{self.plan.run_id}"

    def path_on(self, host: Host, key: str) -> str:
        local = self.files[key]
        return f"{self.workdir(host)}/{local.name}" if host.remote else str(local)

    def pid_dir(self, host: Host) -> str:
        return f"{self.workdir(host)}/pids"

    def out_on(self, host: Host) -> str:
        return f"{self.workdir(host)}/run" if host.remote else str(self.plan.out)

    def distribute(self) -> None:
        """Copy the inputs to the remote hosts; check every host reads the same bytes."""
        for name in dict.fromkeys(self.where.values()):
            host = self.pl.hosts[name]
            if host.remote:
                hostops.clear_pids(host, self.pid_dir(host))
            for key, local in self.files.items():
                if host.remote:
                    hostops.put_file(self.pl.source, host, local, self.path_on(host, key))
                hostops.check_same(self.pl.source, host, local, self.path_on(host, key))

    # -- start ----------------------------------------------------------------------------------

    def _spawn(self, name: str, argv: list[str], stdout: int | IO = subprocess.DEVNULL) -> subprocess.Popen:
        host = self.pl.hosts[self.where[name]]
        module = "poscon.coordinator.launch.router" if name == "router" else "poscon.coordinator.cli"
        pidfile = f"{self.pid_dir(host)}/{name.replace(' ', '-')}.pid"
        self.py = hostops.spawn_argv(host, [hostops.python_of(host), "-m", module, *argv], pidfile)
        if host.remote:
            self.started_remote.add(host.name)
        return super()._spawn(name, [], stdout)

    def _await_listening(self, name: str, endpoint: str, listens: bool = True) -> str:
        """The endpoint process ``name`` listens on (``endpoint``, a port 0 resolved to the one it
        reports) once it says so; ``listens=False``: a client (the clock behind a router process),
        whose line says nothing of an endpoint."""
        p = self.procs[name]
        line = self._listening_line(p)
        if line is not None:
            bound = bound_endpoint(endpoint, line.split()[1:]) if listens else endpoint
            if bound is None:
                raise RunError(f"the {name} on host {self.where[name]!r} did not report the port it bound for "
                               f"{endpoint} (it listens on {' '.join(line.split()[1:]) or '-'})", agent=name, step=-1)
            return bound
        if self.stop_signal is not None:
            raise KeyboardInterrupt
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        raise RunError(f"the {name} did not start on host {self.where[name]!r} listening on {endpoint} "
                       f"({'exit ' + str(p.returncode) if p.returncode is not None else 'no answer'}; "
                       "see its message above)", agent=name, step=-1)

    def start_clock(self) -> str:
        self.distribute()
        pl, top = self.plan, self.pl.topology
        clock_host = self.pl.hosts[self.where["clock"]]
        if "router" in self.where:
            endpoint = self.pl.hosts[top.router_host].endpoint(top.port)
            router = dataclasses.replace(pl.runtime, listen=(endpoint,), mode="router")
            self._spawn("router", router.argv(), stdout=subprocess.PIPE)
            endpoint = self._await_listening("router", endpoint)
            network = {"connect": (endpoint,), "mode": "client"}
        else:
            endpoint = clock_host.endpoint(top.port)
            network = {"listen": (endpoint,), "mode": pl.mode}
        faults = ["--faults", self.path_on(clock_host, "faults")] if "faults" in self.files else []
        self._spawn("clock", ["clock", self.path_on(clock_host, "scenario"), "--design",
                              self.path_on(clock_host, "design"), "--out", self.out_on(clock_host), "--progress",
                              *pl.pacing.argv(), *faults, *self._common(**network), *pl.rerun_argv],
                    stdout=subprocess.PIPE)
        return self._await_listening("clock", endpoint, listens="router" not in self.where)

    def _net(self, name: str) -> list[str]:
        """The network flags of agent ``name`` (``leader``, ``follower I``, or launcher.py's
        ``followerI[-K]`` tag of a restart) on its host."""
        m = re.match(r"follower ?(\d+)", name)
        agent = f"follower {m.group(1)}" if m else name
        if self.plan.mode == "router":
            return self._common(connect=(self.endpoint,), mode="client")
        # a peer listens where the others reach it (no relaying since Zenoh 1.9); with fixed
        # ports it also dials its partners of lower id: Zenoh redials those after a cut
        port = self.ports.get(agent, 0)
        dial = ()
        if port:
            me = int(m.group(1)) if m else 0
            dial = tuple(self._endpoint_of(agent_name(j))
                         for j in self.partners[me] if j < me)
        return self._common(connect=(self.endpoint, *dial), mode="peer",
                            listen=(self.pl.hosts[self.where[agent]].endpoint(port),))

    def _endpoint_of(self, agent: str) -> str:
        """Where agent ``agent`` listens in a mesh with fixed ports."""
        return self.pl.hosts[self.where[agent]].endpoint(self.ports[agent])

    def scenario_for(self, name: str) -> str:
        """The scenario copy on the host of process ``name``."""
        return self.path_on(self.pl.hosts[self.where[name]], "scenario")

    def design_for(self, name: str) -> str:
        return self.path_on(self.pl.hosts[self.where[name]], "design")

    # -- end ------------------------------------------------------------------------------------

    def stop_all(self, grace: float | None = None) -> None:
        super().stop_all(grace)
        self._stop_remote()

    def cleanup(self) -> None:  # every way out of a run passes here: what a remote host still runs goes
        super().cleanup()
        self._stop_remote()

    def _stop_remote(self) -> None:
        """SIGTERM, then SIGKILL, what still runs on a remote host (by pid), then its pid files."""
        remote = [self.pl.hosts[h] for h in sorted(self.started_remote)]
        for sig, wait in (("TERM", 3.0), ("KILL", 2.0)):
            alive = [h for h in remote if hostops.remote_alive(h, self.pid_dir(h))]
            if not alive:
                break
            for h in alive:
                hostops.kill_pids(h, self.pid_dir(h), sig)
            end = time.monotonic() + wait
            while time.monotonic() < end and any(hostops.remote_alive(h, self.pid_dir(h)) for h in alive):
                time.sleep(0.2)  # polling another host's process table: nothing to wait on
        for h in remote:
            if not hostops.remote_alive(h, self.pid_dir(h)):
                hostops.clear_pids(h, self.pid_dir(h))
        self.started_remote.clear()

    def _interrupt(self) -> int:
        host = self.pl.hosts[self.where["clock"]]
        clock = self.procs.get("clock")
        if not host.remote or clock is None or clock.poll() is not None:
            return super()._interrupt()
        # the local process is only the remote shell's client: signal the clock itself, there
        hostops.kill_pids(host, self.pid_dir(host), "TERM", only="clock")
        try:
            clock.wait(timeout=self.plan.deadline + 3.0)  # it sends End and writes the partial record
        except subprocess.TimeoutExpired:
            pass
        self.stop_all()
        return EXIT_INTERRUPTED

    def watch(self) -> int:
        rc = super().watch()
        if self.stop_signal is None:
            self.report_dead()
        return rc

    def report_dead(self) -> None:
        """Name every agent that had already ended silently (a signal, an unusual exit code) when
        the run ended, and its host; exit code 1 is an agent's own, explained, failure."""
        for name, p in self.procs.items():
            if name != "clock" and p.poll() not in (None, 0, EXIT_FAILED):
                how = f"signal {-p.returncode}" if p.returncode < 0 else f"exit code {p.returncode}"
                print(f"poscon launch: {name} on host {self.where[name]!r} ended with {how}", file=sys.stderr)

    def name_hosts(self) -> None:
        """After a failed run: where each agent its error names was placed (host, address, prefix)."""
        try:
            message = json.loads((self.plan.out / "summary.json").read_text(encoding="utf-8"))["error"]["message"]
        except (OSError, ValueError, KeyError, TypeError):
            return
        for name, host in self.where.items():
            if re.search(rf"\b{re.escape(name)}\b", message):
                h = self.pl.hosts[host]
                print(f"poscon launch: {name} was placed on host {host!r} ({h.address}, "
                      f"{' '.join(h.run) or 'this machine'})", file=sys.stderr)

    def gather(self) -> None:
        """The run directory at the launcher: already there unless the clock's host is remote."""
        host = self.pl.hosts[self.where["clock"]]
        if host.remote:
            hostops.gather(host, self.out_on(host), self.plan.out)


def bound_endpoint(endpoint: str, locators: list[str]) -> str | None:
    """``endpoint`` with a port 0 replaced by the port of the first of ``locators`` (what the
    process reported: ``listening ...``) of the same protocol; None if there is none. Any other
    endpoint is what the process was told (the address may be a name the locators resolve)."""
    if not endpoint.endswith(":0"):
        return endpoint
    proto = endpoint.split("/", 1)[0] + "/"
    for loc in locators:
        port = loc.rsplit(":", 1)[-1]
        if loc.startswith(proto) and port.isdigit() and int(port) > 0:
            return endpoint[:-1] + port
    return None


def finish(launch: PlacedLaunch, rc: int) -> int:
    """After the run: its directory gathered here, and a failed run's agents located."""
    try:
        launch.gather()
    except RunError as e:
        print(f"poscon launch: {e}", file=sys.stderr)
        rc = rc or EXIT_FAILED
    if rc != 0:
        launch.name_hosts()
    return rc


def describe(plan: RunPlan, pl: Placement, where: dict[str, str]) -> str:
    """One line per host: what runs there (``--check`` and the start of a run print it)."""
    by_host: dict[str, list[str]] = {}
    order = sorted(where, key=lambda n: (n.startswith("follower"), int(n.split()[1]) if n.startswith("follower") else 0))
    for name in order:
        host = where[name]
        by_host.setdefault(host, []).append(name.replace("follower ", ""))
    top = pl.topology
    head = (f"placement {pl.source}: {plan.sc.name}, {plan.sc.N} followers, {plan.steps} steps, {top.mode}"
            + (f" (router: {top.router} on {top.router_host if top.router == 'process' else pl.clock})"
               if top.mode == "router" else "") + f", port {top.port}"
            + (f", agents on ports {top.peer_port}..{top.peer_port + max(plan.sc.ids)}" if top.mode == "mesh"
               and top.peer_port else "") + f", run {plan.run_id}")
    lines = [head]
    for host, names in by_host.items():
        h = pl.hosts[host]
        lines.append(f"  {host:<10} {h.address:<16} {' '.join(h.run) or '(this machine)'}: "
                     + ", ".join(names))
    return "\n".join(lines)

