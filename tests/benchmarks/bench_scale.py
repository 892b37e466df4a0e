#!/usr/bin/env python3
"""Benchmark at scale (a script, not a test): N = 100 follower processes in router mode on one machine.

    python tests/benchmarks/bench_scale.py                    # N = 100, T = 2000, 1 run
    python tests/benchmarks/bench_scale.py --ns 50,100 --reps 3 --helics
    python tests/benchmarks/bench_scale.py --routers clock,process --reps 2   # interleaved
    python tests/benchmarks/bench_scale.py --routers clock,clock-fork --reps 3  # exec against fork server

Each run is started as a user would start it, with ``--rerun off``: ``--routers clock`` (the
default) is ``poscon run SCENARIO --mode router --spawn exec`` (the clock routes; ``--transport`` unix, the
default, or tcp); ``clock-fork`` the same with ``--spawn fork`` (the agents forked by one
preloaded process); ``process`` is ``poscon launch`` of a one-host placement with ``router =
"process"`` (a router process of its own; a placement's links are TCP). With several, the
repetitions are interleaved. Figures, against issue 13's targets:

- step 0: seconds from spawning ``poscon run`` to the clock's first grant (target < 20 s);
- steps/s: T / (first grant to last complete step), from ``summary.json`` (target >= 100);
- follower PSS: the largest proportional set size of any follower (``/proc/PID/smaps_rollup``),
  sampled once, at the end of the run (once ``T - margin`` steps are done: walking the page tables
  slows the run it measures, so once only; target <= 30 MB);
- follower cost: CPU time (user + system, all threads) and voluntary context switches (the
  wake-ups: each is a block and a wake-up of one of its threads) of all followers between the
  progress lines at T/4 and 3T/4, per follower and step (``/proc/PID/task/*/stat`` and
  ``status``: no page walk). 2 cores / (N x CPU per follower-step) bounds the rate;
- load: the 1-minute load average before each run (figures under load are not the machine's).

``--helics`` also runs ``../shared/bench/helics/run.sh --ns N --cores tcp`` (its venv is made on
first use) for the same N, in the same session, with ``--helics-steps`` steps (fewer than poscon's:
HELICS did 3.3-11 steps/s at N = 100 on these machines) within ``--helics-timeout`` seconds.
Scenarios: ``generate_scenario(N, seed=1, extra_edges=0)`` as in bench_runtime.py (per graph a
random spanning tree, like HELICS' ring).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from tests.benchmarks.bench_runtime import HELICS, follower_pids, pss, scenario_for  # noqa: E402

STEP0_TARGET_S = 20.0
RATE_TARGET = 100.0
PSS_TARGET_MB = 30.0


def _progress(stream, state: dict) -> None:
    """Follow ``step K/T`` lines on the launcher's stderr (non-tty: one every 2 s)."""
    for line in stream:
        if line.startswith("step "):
            state["k"] = int(line.split()[1].split("/")[0])
        else:
            state.setdefault("err", []).append(line.rstrip())


PLACEMENT = """scenario = "{scenario}"
steps = {steps}
out = "{out}"
run_id = "{run_id}"
[topology]
mode = "router"
router = "process"
port = {port}
[hosts.here]
address = "127.0.0.1"
[agents]
clock = "here"
leader = "here"
spread = ["here"]
"""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_argv(router: str, scenario: str, steps: int, out: Path, run_id: str, transport: str) -> list[str]:
    """The command line of one run with ``router`` (clock: ``poscon run``; clock-fork: ``poscon
    run --spawn fork``; process: ``poscon launch``); ``clock...:PATH=VALUE`` adds ``--zenoh-set
    PATH=VALUE`` (to compare a Zenoh setting, interleaved)."""
    cli = [sys.executable, "-m", "poscon.coordinator.cli"]
    router, _, setting = router.partition(":")
    if router in ("clock", "clock-fork"):
        return cli + ["run", scenario, "--steps", str(steps), "--out", str(out), "--run-id", run_id, "--rerun", "off",
                      "--mode", "router", "--transport", transport, "--spawn", "fork" if router == "clock-fork" else "exec",
                      *(["--zenoh-set", setting] if setting else [])]
    placement = out.parent / f"{run_id}.toml"
    placement.write_text(PLACEMENT.format(scenario=scenario, steps=steps, out=out, run_id=run_id, port=_free_port()))
    return cli + ["launch", str(placement), "--rerun", "off"]


_TICK = os.sysconf("SC_CLK_TCK")


def cost_sample(pids: list[int]) -> tuple[float, int]:
    """(CPU seconds, voluntary context switches) of the processes ``pids``, summed over their threads."""
    cpu, woken = 0, 0
    for pid in pids:
        try:
            for t in Path(f"/proc/{pid}/task").iterdir():
                f = (t / "stat").read_text().rsplit(")", 1)[1].split()
                cpu += int(f[11]) + int(f[12])  # utime, stime
                woken += next(int(ln.split()[1]) for ln in (t / "status").read_text().splitlines()
                              if ln.startswith("voluntary_ctxt_switches"))
        except (OSError, StopIteration):
            pass  # a thread or process that just ended
    return cpu / _TICK, woken


def one_run(scenario: str, steps: int, tmp: Path, router: str = "clock", transport: str = "unix") -> dict:
    run_id = "S" + uuid.uuid4().hex[:10]
    out = tmp / run_id
    argv = run_argv(router, scenario, steps, out, run_id, transport)
    load = os.getloadavg()[0]
    t0 = time.time()
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    state: dict = {"k": -1}
    reader = threading.Thread(target=_progress, args=(p.stderr, state), daemon=True)
    reader.start()
    pss_max = None
    marks: list[tuple[int, int, float, int]] = []
    """(step, followers, CPU s, wake-ups) at the progress lines past T/4 and 3T/4."""
    # the progress lines come every 2 s: sample once the last such interval has begun
    margin = max(1, steps // 10)
    while p.poll() is None:
        if len(marks) < 2 and state["k"] >= (1 + 2 * len(marks)) * steps // 4:
            pids = follower_pids(run_id)
            marks.append((state["k"], len(pids), *cost_sample(pids)))
        if pss_max is None and state["k"] >= steps - margin:
            pids = follower_pids(run_id)
            values = [v for v in map(pss, pids) if v is not None]
            pss_max = max(values) if values else None
        try:
            p.wait(timeout=0.2)
        except subprocess.TimeoutExpired:
            pass
    stdout = p.stdout.read()
    reader.join(timeout=5)
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return {"ok": False, "error": "\n".join(state.get("err", []))[-300:] or stdout[-300:]}
    rt = s["runtime"]
    ok = p.returncode == 0 and s.get("status") == "ok"
    # a failed run: the summary's error, and what the launcher said (which process failed first)
    said = "" if ok else "\n    ".join(["", *[ln for ln in state.get("err", []) if ln.strip()][-12:]])
    cost = {}
    if len(marks) == 2 and marks[1][0] > marks[0][0] and marks[0][1]:
        fs = (marks[1][0] - marks[0][0]) * marks[0][1]  # follower-steps between the marks
        cost = {"cpu_us": 1e6 * (marks[1][2] - marks[0][2]) / fs, "wakeups": (marks[1][3] - marks[0][3]) / fs}
    return {"ok": ok, "steps_per_s": rt.get("steps_per_s"), **cost,
            "step0_s": (rt["step0_wall_time"] - t0) if rt.get("step0_wall_time") else None,
            "roll_call_s": rt.get("roll_call_s"), "pss_mb": pss_max, "load": load,
            "error": f"{(s.get('error') or {}).get('message')}{said}"}


def helics(n: int, steps: int, timeout: float) -> str:
    if not HELICS.is_file():
        return f"HELICS benchmark not found at {HELICS}"
    cmd = ["bash", str(HELICS), "--ns", str(n), "--cores", "tcp", "--reps", "1", "--steps", str(steps),
           "--timeout", repr(timeout)]
    load = os.getloadavg()[0]
    cp = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout + 600)
    lines = [ln for ln in cp.stdout.splitlines() if ln.startswith("helics ")]
    return "\n".join(lines) + f"  (load before: {load:.1f})" if lines else (cp.stdout[-500:] + cp.stderr[-500:])


def report(n: int, steps: int, runs: list[dict], router: str = "clock") -> None:
    ok = [r for r in runs if r["ok"]]
    if not ok:
        print(f"N={n} router {router}: failed: {runs[-1].get('error')}", flush=True)
        return
    med = statistics.median
    rate = [r["steps_per_s"] for r in ok]
    step0 = [r["step0_s"] for r in ok]
    pss_v = [r["pss_mb"] for r in ok if r["pss_mb"] is not None]
    cpu, woken = [r["cpu_us"] for r in ok if "cpu_us" in r], [r["wakeups"] for r in ok if "wakeups" in r]
    print(f"N={n:<3} router {router} T={steps}  step 0 median {med(step0):.1f} s [{', '.join(f'{v:.1f}' for v in step0)}] "
          f"(target < {STEP0_TARGET_S:g})  steps/s median {med(rate):.0f} [{', '.join(f'{v:.0f}' for v in rate)}] "
          f"(target >= {RATE_TARGET:g})  follower PSS max "
          + (f"{max(pss_v):.1f} MB" if pss_v else "not sampled") + f" (target <= {PSS_TARGET_MB:g})"
          + (f"  per follower-step: CPU {', '.join(f'{v:.0f}' for v in cpu)} us, wake-ups "
             f"{', '.join(f'{v:.2f}' for v in woken)}" if cpu else "")
          + f"  load {', '.join(format(r['load'], '.1f') for r in ok)}  ok {len(ok)}/{len(runs)}", flush=True)
    for r in runs:
        if not r["ok"]:
            print(f"  failed run: {r.get('error')}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ns", default="100", help="follower counts (default 100)")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--routers", default="clock", help="clock (poscon run --mode router), clock-fork (the same "
                    "with --spawn fork), process (poscon launch, router = \"process\"), or several, "
                    "comma-separated: interleaved (default clock); clock[-fork]:PATH=VALUE adds --zenoh-set PATH=VALUE")
    ap.add_argument("--transport", choices=("unix", "tcp"), default="unix", help="links of the clock-router runs")
    ap.add_argument("--helics", action="store_true", help="also run HELICS (tcp core) at the same N")
    ap.add_argument("--helics-steps", type=int, default=300)
    ap.add_argument("--helics-timeout", type=float, default=900.0, help="seconds one HELICS run may take (its "
                    "own default, 180, is too short for N = 100 on a slow host: 3.3 steps/s seen)")
    ap.add_argument("--json", type=Path, default=None, help="write every run's figures here")
    a = ap.parse_args(argv)
    print(f"# poscon scale benchmark  cpus={os.cpu_count()}  python {sys.version.split()[0]}", flush=True)
    results = []
    with tempfile.TemporaryDirectory(prefix="poscon-bench-scale-") as td:
        tmp = Path(td)
        for n in (int(x) for x in a.ns.split(",")):
            scen = scenario_for(n, tmp)
            routers = a.routers.split(",")
            runs: dict[str, list[dict]] = {r: [] for r in routers}
            for _ in range(a.reps):
                for r in routers:
                    runs[r].append(one_run(scen, a.steps, tmp, r, a.transport))
            for r in routers:
                results += [dict(x, N=n, steps=a.steps, router=r) for x in runs[r]]
                report(n, a.steps, runs[r], r)
            if a.helics:
                print(helics(n, a.helics_steps, a.helics_timeout), flush=True)
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
