"""Clock process of a distributed run: ``poscon clock SCENARIO [--rate HZ] [--out DIR] [--window W]``.

The clock keeps time and membership, nothing else (the math is in ``shared.laws``, run by the
agents; the viewer is ``rerun_sink``). What it guarantees:

- **Roll call.** No step is granted before every agent (leader and each follower) holds its
  liveliness token *and* has sent Ready, i.e. has declared its subscribers and sees the token of
  every agent it exchanges with. Nothing is sent to a subscriber that is not yet known.
- **Grants.** The clock grants "publish your state of every step <= upto" with
  ``upto <= last complete step + W``, and a grant carries sigma(k) of every step it opens, so
  topology is decided per step by the clock. Step k is *complete* when the clock holds the state
  of every agent for k. Each follower computes step k+1 from exactly the neighbour states of step
  k (it waits for them), so the values are those of strict lock-step for any W; W only bounds how
  far the fastest agent may run ahead of the slowest (<= W steps) and hides latency. ``W = 1`` is
  strict lock-step: nobody publishes step k+1 before everyone has published step k. ``--rate HZ``
  implies W = 1 and grants step k no earlier than k / HZ seconds after step 0.
- **Deadline.** If the lowest incomplete step is not complete ``--deadline`` seconds after the
  previous one completed (or an agent's token disappears), the run is aborted: the clock sends
  End naming the agent and the step, every agent exits, and the record up to the last complete
  step is written (``summary.json`` says ``"status": "aborted"`` and why).
- **Record.** On success or abort, the run directory holds what ``poscon simulate`` writes, plus
  ``summary.json`` ``"dropped"`` (per agent, per reason) and ``"runtime"`` figures.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from poscon.shared.cli.options import RuntimeOptions, add_runtime_args, runtime_options
from poscon.shared.cli.exits import EXIT_INTERRUPTED, EXIT_OK
from poscon.shared.errors import ProtocolError, RunError, ScenarioError
from poscon.shared.model.gains import Design, read_design
from poscon.shared.wire import codec, keys
from poscon.shared.record.rows import Shapes
from poscon.shared.wire.messages import DROP_REASONS, MAX_WINDOW, End, Grant
from poscon.shared.record.trajectory import TrajectoryBuilder, write_run_dir
from poscon.shared.model.scenario import Scenario, load_scenario, switching_signal
from poscon.shared.transport.base import Bus
from poscon.shared.transport.process import SignalStop, prepare_runtime_process, quiet_gc
from poscon.shared.transport.zenoh_bus import open_bus

DEFAULT_WINDOW = 64
"""Measured choice (deploy/RUNTIME.md): on 2 cores the rate rises up to W = 32-64, flat beyond."""
STARTUP_TIMEOUT = 60.0


def agent_name(a: int) -> str:
    return "leader" if a == keys.LEADER_ID else f"follower {a}"


class Clock:
    """Roll call, grants, step completion, deadline, record. Callbacks run under ``self.lock``."""

    def __init__(self, sc: Scenario, bus: Bus, run_id: str, T: int, seed: int | None, *, deadline: float,
                 window: int, rate: float | None, startup_timeout: float = STARTUP_TIMEOUT,
                 sink: Any = None, progress: bool = False) -> None:
        self.sc, self.bus, self.run_id, self.T, self.seed = sc, bus, run_id, T, seed
        self.deadline, self.rate, self.startup_timeout = deadline, rate, startup_timeout
        self.window = 1 if rate is not None else window
        self.half = max(1, self.window // 2)
        self.sink, self.progress = sink, progress
        self.shapes = Shapes.of(sc)
        self.agents: tuple[int, ...] = (keys.LEADER_ID, *sc.ids)
        self.col = {a: c for c, a in enumerate(self.agents)}
        self.sigma = switching_signal(sc, T, seed)
        self.builder = TrajectoryBuilder(sc, T)
        self.got = np.zeros((T + 1, len(self.agents)), dtype=bool)
        self.count = np.zeros(T + 1, dtype=np.int64)
        self.full = len(self.agents)
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.present: set[int] = set()
        self.ready: set[int] = set()
        self.reports: dict[int, dict[str, int]] = {}
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.started = False
        self.upto = -1
        self.last_complete = -1
        self.done = False
        self.error: RunError | None = None
        self.t_open = time.monotonic()
        self.t_start: float | None = None
        self.t_start_wall: float | None = None
        self.t_done: float | None = None
        self.last_progress = self.t_open
        self.grants_sent = 0
        self.t_grant = self.t_open
        bus.on_error = self._callback_error

    # -- wiring --------------------------------------------------------------------------------

    def start(self) -> None:
        rid = self.run_id
        self.grant_pub = self.bus.publisher(keys.grant(rid))
        self.end_pub = self.bus.publisher(keys.end(rid))
        self.bus.subscribe(keys.leader(rid), self._on_leader)
        for a in self.sc.ids:
            self.bus.subscribe(keys.record(rid, a), self._make_on_record(a))
        self.bus.subscribe_keyed(keys.ready_sub(rid), self._on_ready)
        self.bus.subscribe_keyed(keys.report_sub(rid), self._on_report)
        self.bus.token(keys.alive_clock(rid))
        self.bus.watch(keys.alive_sub(rid), self._on_alive)

    def _callback_error(self, e: BaseException) -> None:
        self._abort(f"internal error in the clock: {e!r}", None)

    def _abort(self, message: str, agent: str | None) -> None:
        if self.error is None and not self.done:
            self.error = RunError(message, agent=agent, step=self.last_complete + 1)
        self.wake.set()

    # -- roll call -----------------------------------------------------------------------------

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            who = keys.parse_alive(self.run_id, key)
        except ProtocolError:
            return
        if who is None or who not in self.col:
            return
        with self.lock:
            if alive:
                self.present.add(who)
                self._maybe_start()
            else:
                self.present.discard(who)
                if not self.done:
                    s = self.last_complete + 1
                    when = f"at step {s}" if self.started else "during the roll call"
                    self._abort(f"{agent_name(who)} left the run {when} (liveliness token deleted: "
                                "the process ended or is unreachable)", agent_name(who))

    def _count_drop(self, e: ProtocolError) -> None:
        """A message that does not belong: counted by reason, never raised (callbacks swallow errors)."""
        with self.lock:
            self.dropped[e.reason] = self.dropped.get(e.reason, 0) + 1

    def _on_ready(self, key: str, payload: bytes) -> None:
        try:
            a = keys.parse_agent_key(self.run_id, "ready", key)
            codec.decode_ready(payload, self.run_id, sender=a)
        except ProtocolError as e:
            self._count_drop(e)
            return
        with self.lock:
            if a in self.col:
                self.ready.add(a)
                self._maybe_start()

    def _maybe_start(self) -> None:
        if self.started or self.error is not None:
            return
        if len(self.ready) == self.full and len(self.present) == self.full:
            self.started = True
            self.t_start = self.last_progress = time.monotonic()
            self.t_start_wall = time.time()
            self._grant()

    # -- steps ---------------------------------------------------------------------------------

    def _grant(self, again: bool = False) -> None:
        """Open steps up to last_complete + W (W = 1 under --rate). Caller holds the lock.

        ``again``: repeat the current grant even if it opens nothing new (the heartbeat that tells
        waiting agents the clock is alive, e.g. between slow ``--rate`` steps)."""
        upto = min(self.T, self.last_complete + self.window)
        if self.rate is not None and again:
            upto = self.upto
        if upto <= self.upto and self.grants_sent and not again:
            return
        self.t_grant = time.monotonic()
        first = self.last_complete + 1
        last_sigma = min(upto, self.T - 1)
        sig = tuple(int(p) for p in self.sigma[first:last_sigma + 1])
        for s in range(max(first, self.upto + 1), last_sigma + 1):
            self.builder.set_sigma(s, int(self.sigma[s]))
        self.upto = upto
        self.grants_sent += 1
        self.grant_pub.put(codec.encode(Grant(run_id=self.run_id, upto=upto, first=first, sigma=sig,
                                              window=self.window)))

    def _take(self, a: int, s: int) -> bool:
        c = self.col[a]
        if self.error is not None:
            return False  # aborted: the record stops where the run failed
        if s > self.upto:
            self.dropped["wrong_step"] += 1  # beyond every grant: a protocol violation
            return False
        if s <= self.last_complete or self.got[s, c]:
            self.dropped["duplicate"] += 1
            return False
        self.got[s, c] = True
        self.count[s] += 1
        return True

    def _make_on_record(self, fid: int):
        shapes, rid, b = self.shapes, self.run_id, self.builder
        sw, sx, se, sy, su = shapes.row_slices(fid)

        def on_record(payload: bytes) -> None:
            try:
                m = codec.decode_record_block(payload, shapes, rid, sender=fid)
            except ProtocolError as e:
                self._count_drop(e)
                return
            with self.lock:
                keep = [i for i, s in enumerate(m.steps) if self._take(fid, s)]
                if keep:
                    rows = m.rows if len(keep) == len(m.rows) else m.rows[keep]
                    b.set_rows(fid, m.first + np.asarray(keep, dtype=np.int64), x=rows[:, sx], w=rows[:, sw],
                               y=rows[:, sy], u=rows[:, su], eta=None if se is None else rows[:, se])
                s = self.last_complete + 1
                if s <= self.T and self.count[s] == self.full:
                    self._completed()

        return on_record

    def _on_leader(self, payload: bytes) -> None:
        try:
            blk = codec.decode_leader_block(payload, self.shapes, self.run_id)
        except ProtocolError as e:
            self._count_drop(e)
            return
        with self.lock:
            for s, row in zip(blk.steps, blk.x0):
                if self._take(keys.LEADER_ID, s):
                    self.builder.set_leader(s, row)
            s = self.last_complete + 1
            if s <= self.T and self.count[s] == self.full:
                self._completed()

    def _completed(self) -> None:
        """Advance last_complete over every complete step; grant or finish. Caller holds the lock."""
        k = self.last_complete
        while k < self.T and self.count[k + 1] == self.full:
            k += 1
        self.last_complete = k
        self.last_progress = time.monotonic()
        if k == self.T:
            self.done = True
            self.t_done = self.last_progress
            self.wake.set()
            return
        if self.rate is not None:
            self.wake.set()  # the main thread paces the grants
        elif self.last_complete + self.window - self.upto >= self.half:
            self._grant()
        if self.sink is not None:
            self.wake.set()

    def _on_report(self, key: str, payload: bytes) -> None:
        try:
            a = keys.parse_agent_key(self.run_id, "report", key)
            r = codec.decode_report(payload, self.run_id, sender=a)
        except ProtocolError as e:
            self._count_drop(e)
            return
        with self.lock:
            if a in self.col:
                self.reports[a] = r.dropped
        self.wake.set()

    # -- main thread ---------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Drive the run to its end; raise RunError on abort (after End has been sent)."""
        logged = -1
        last_print = 0.0
        while True:
            timeout = 0.25 if self.started else 0.5
            if self.rate is not None and self.started:
                due = self.t_start + (self.upto + 1) / self.rate
                timeout = max(0.0, min(timeout, due - time.monotonic()))
            self.wake.wait(timeout)
            self.wake.clear()
            now = time.monotonic()
            if stop.is_set():
                self._abort("the clock was interrupted", "clock")
            with self.lock:
                if self.error is None and not self.done:
                    if not self.started and now - self.t_open > self.startup_timeout:
                        absent = [a for a in self.agents if a not in self.present]
                        unready = [a for a in self.agents if a in self.present and a not in self.ready]
                        parts = ([f"{', '.join(agent_name(a) for a in absent)} not present"] if absent else []) + (
                            [f"{', '.join(agent_name(a) for a in unready)} present but not ready (not linked to "
                             "every peer: check that each one listens on an endpoint the others can reach)"]
                            if unready else [])
                        self._abort(f"roll call incomplete after {self.startup_timeout:g} s: " + "; ".join(parts),
                                    agent_name((absent + unready)[0]))
                    elif (self.started and self.last_complete < self.upto
                          and now - self.last_progress > self.deadline):
                        s = self.last_complete + 1
                        missing = [a for a in self.agents if not self.got[s, self.col[a]]]
                        names = ", ".join(agent_name(a) for a in missing)
                        self._abort(f"step {s} did not complete within {self.deadline:g} s: "
                                    f"no state from {names}", agent_name(missing[0]) if missing else None)
                    elif (self.rate is not None and self.started and self.last_complete == self.upto
                          and now >= self.t_start + (self.upto + 1) / self.rate):
                        self._grant()
                        self.last_progress = now
                    elif self.started and now - self.t_grant > self.deadline / 2:
                        self._grant(again=True)
                done, error, lc = self.done, self.error, self.last_complete
            if self.sink is not None and lc > logged:
                for k in range(logged + 1, lc + 1):
                    self._log_step(k)
                logged = lc
            if self.progress and (done or now - last_print > 0.2) and self.started:
                print(f"progress {lc} {self.T}", flush=True)
                last_print = now
            if done or error is not None:
                break
        self._finish()

    def _log_step(self, k: int) -> None:
        b = self.builder
        fol = {f.id: {"x": b.x[f.id][k], "w": b.w[f.id][k], "y": b.y[f.id][k],
                      "eta": None if b.eta is None else b.eta[f.id][k],
                      "u": b.u[f.id][k] if k < self.T else None} for f in self.sc.followers}
        try:
            self.sink.log_step(k, int(self.sigma[k]) if k < self.T else None, b.x0[k], fol)
        except Exception:  # noqa: BLE001 -- the sink must never fail a run
            self.sink = None

    def _finish(self) -> None:
        """Send End, collect the agents' reports (bounded), and leave the rest to ``write``."""
        with self.lock:
            err = self.error
            end = End(run_id=self.run_id, ok=err is None, step=self.last_complete,
                      agent=None if err is None else err.agent,
                      message="done" if err is None else str(err))
            # Every agent present at End reports before it leaves; its token's DELETE (a
            # declaration, sent at a higher priority than data) can overtake that report, so
            # an agent that leaves after End is still waited for (bounded below).
            expected = set(self.present)
        self.end_pub.put(codec.encode(end))
        limit = time.monotonic() + min(self.deadline, 2.0)
        while time.monotonic() < limit:
            with self.lock:
                waiting = [a for a in expected if a not in self.reports]
            if not waiting:
                break
            self.wake.wait(max(0.0, limit - time.monotonic()))
            self.wake.clear()

    def summary_extra(self, opts: RuntimeOptions) -> dict[str, Any]:
        run_s = (self.t_done - self.t_start) if (self.t_done and self.t_start) else None
        dropped = {"clock": {k: v for k, v in self.dropped.items() if v}}
        for a in self.agents:
            dropped[agent_name(a)] = dict(self.reports.get(a, {})) if a in self.reports else None
        totals: dict[str, int] = {}
        for d in dropped.values():
            for k, v in (d or {}).items():
                totals[k] = totals.get(k, 0) + v
        extra: dict[str, Any] = {
            "status": "ok" if self.error is None else "aborted",
            "dropped": {"total": totals, "by_agent": dropped},
            "runtime": {
                "run_id": self.run_id, "agents": len(self.agents), "window": self.window,
                "rate": self.rate, "deadline": self.deadline, "mode": opts.mode or "peer",
                "transport": opts.listen[0].split("/")[0] if opts.listen else None, "sched": opts.sched,
                "last_complete_step": self.last_complete, "grants": self.grants_sent,
                "roll_call_s": None if self.t_start is None else self.t_start - self.t_open,
                "step0_wall_time": self.t_start_wall,
                "run_s": run_s,
                "steps_per_s": (self.T / run_s) if run_s else None,
            },
        }
        if self.error is not None:
            extra["error"] = {"message": str(self.error), "agent": self.error.agent, "step": self.error.step}
        return extra

    def write(self, out: Path, design: Design, opts: RuntimeOptions, rerun: dict[str, Any] | None = None) -> None:
        """The run record up to the last complete step; ``rerun``: the sink's ``stats()`` for
        summary.json (after ``close()``)."""
        import json
        extra = self.summary_extra(opts)
        if rerun is not None:
            extra["rerun"] = rerun
        K = self.last_complete
        if K >= 0:
            traj = self.builder.build(upto=K)
            write_run_dir(out, self.sc, design, traj, extra_summary=extra, seed=self.seed, planned_steps=self.T)
        else:
            out.mkdir(parents=True, exist_ok=True)
            (out / "summary.json").write_text(json.dumps({"scenario": self.sc.name, "steps": 0,
                                                          "planned_steps": self.T, "complete": False, **extra},
                                                         indent=2) + "\n", encoding="utf-8")


# -- command line --------------------------------------------------------------------------------


def _positive_int(s: str) -> int:
    v = int(s)
    if not 1 <= v <= MAX_WINDOW:
        raise argparse.ArgumentTypeError(f"must be in 1..{MAX_WINDOW}")
    return v


def _add_rerun(p: argparse.ArgumentParser) -> bool:
    """--rerun flags from rerun_sink when it is installed (it imports rerun lazily); else a stand-in."""
    try:
        from poscon.coordinator.viz.sink import add_rerun_args
    except ImportError:
        p.add_argument("--rerun", action="append", default=None,
                       choices=("save", "connect", "spawn", "serve-web", "off"),
                       help="Rerun output (rerun_sink not installed: only 'off' works)")
        p.add_argument("--rerun-url", default=None)
        return False
    add_rerun_args(p)
    return True


def clock_parser(prog: str = "poscon clock") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="The clock of a distributed run: roll call, "
                                "grants, deadline, run record.")
    p.add_argument("scenario", help="scenario file or built-in name")
    p.add_argument("--design", type=Path, default=None, help="design.json (default: compute it)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default: runs/<scenario>-<run id>)")
    p.add_argument("--steps", type=int, default=None, help="T (default: the scenario's)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ", help="pace steps in real time (implies --window 1)")
    p.add_argument("--window", type=_positive_int, default=DEFAULT_WINDOW,
                   help=f"grant window W (1 = strict lock-step; default {DEFAULT_WINDOW})")
    p.add_argument("--startup-timeout", type=float, default=STARTUP_TIMEOUT, metavar="S",
                   help=f"seconds to wait for every agent (default {STARTUP_TIMEOUT:g})")
    p.add_argument("--progress", action="store_true", help="print 'progress K T' lines on stdout")
    add_runtime_args(p)
    _add_rerun(p)
    return p


def open_sink(args: argparse.Namespace, out: Path, sc: Scenario, design: Design, metadata: dict) -> Any:
    """A RerunSink unless ``--rerun off`` (rerun itself is imported by the sink's threads only).

    The sink's metadata gets ``"checks"``: the scenario checks of ``sc`` with ``design``
    (``run_checks``, ~0.1 s, computed only when a Rerun output is active)."""
    try:
        from poscon.coordinator.viz.sink import RerunSink, options_from_args
    except ImportError:
        return None
    opts = options_from_args(args, out)
    if not opts.enabled:
        return None
    from poscon.shared.theory.checks import run_checks  # coordinator side only, and only for the viewer
    return RerunSink(opts, sc, design, {**metadata, "checks": run_checks(sc, design).to_json()})


def default_out(sc: Scenario, run_id: str) -> Path:
    return Path("runs") / f"{sc.name}-{run_id}"


def main(argv: Sequence[str] | None = None) -> int:
    args = clock_parser().parse_args(argv)
    opts = runtime_options(args)
    prepare_runtime_process(opts)  # before zenoh and Rerun start threads: they inherit the policy
    sc = load_scenario(args.scenario)
    T = sc.steps if args.steps is None else args.steps
    if T < 1:
        raise ScenarioError("--steps", f"must be >= 1, found {T}")
    if args.rate is not None and not (math.isfinite(args.rate) and args.rate > 0):
        raise ScenarioError("--rate", f"must be a positive number of steps per second, found {args.rate}")
    if args.design is not None:
        design = read_design(args.design, sc)
    else:
        from poscon.shared.theory.design import resolve_design
        design = resolve_design(sc)
    out = args.out if args.out is not None else default_out(sc, opts.run_id)
    sink = open_sink(args, out, sc, design, {"scenario": sc.name, "N": sc.N, "mu": design.mu,
                                              "controller": sc.controller, "run_id": opts.run_id, "steps": T})
    stop = threading.Event()
    try:
        with SignalStop(stop) as sig:
            with open_bus(opts) as bus:
                print(f"listening {' '.join(opts.listen) or '-'}", flush=True)
                if sink is not None:
                    # the agents start now: Rerun's start-up (import, connect) overlaps theirs, not step 0
                    sink.ready(2.0)
                clock = Clock(sc, bus, opts.run_id, T, args.seed, deadline=opts.deadline, window=args.window,
                              rate=args.rate, startup_timeout=args.startup_timeout, sink=sink,
                              progress=args.progress)
                sig.also_wake(clock.wake)
                clock.start()
                quiet_gc()
                clock.run(stop)
            # the session is closed: agents see the clock leave only after End and their reports
            rerun_stats = None
            if sink is not None:
                sink.close()  # never raises; its counters go into summary.json
                rerun_stats = sink.stats()
            clock.write(out, design, opts, rerun=rerun_stats)
    finally:
        if sink is not None:
            try:
                sink.close()
            except Exception:  # noqa: BLE001
                pass
    if clock.error is not None:
        if stop.is_set():
            print(f"poscon clock: interrupted at step {clock.last_complete + 1}; partial record in {out}",
                  file=sys.stderr)
            return EXIT_INTERRUPTED
        raise RunError(f"{clock.error} (record up to step {clock.last_complete} in {out})",
                       agent=clock.error.agent, step=clock.error.step)
    print(f"done {out}", flush=True)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
