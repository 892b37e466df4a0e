#!/usr/bin/env python3
"""Benchmark of the distributed runtime (a script, not a test): steps/s, start-up, follower RSS.

    python tests/benchmarks/bench_runtime.py                 # N = 5 (paper), 20, 50; 3 repetitions
    python tests/benchmarks/bench_runtime.py --ns 5 --windows 1,16,64 --reps 5
    python tests/benchmarks/bench_runtime.py --ns 5 --rerun off,save   # the cost of writing run.rrd
    python tests/benchmarks/bench_runtime.py --helics        # also HELICS peers, same session
    python tests/benchmarks/bench_runtime.py --ns 5,20 --faults 0.3   # a 30 % Bernoulli plan vs none

Each run is ``poscon run SCENARIO --rerun off`` as a user would start it (launcher, clock, leader
and followers as processes, Zenoh peers on loopback); ``--rerun off,save`` runs both, repetitions
interleaved, and prints the rate of each (``save``: the clock also streams ``run.rrd``). Figures:

- steps/s: T / (time from the first grant to the last complete step), from ``summary.json``;
- start-up: from spawning ``poscon run`` to the clock's first grant (step 0), wall clock;
- follower RSS: the largest peak resident set (VmHWM) of any follower, read every 0.5 s; PSS
  (the process's share of shared pages) once per run, a few seconds in;
- load: the 1-minute load average before each run (other work on the machine skews figures);
- ``--faults P``: each run also under a plan dropping every link with probability P at every
  step (``bernoulli``, ``links = "all"``, drawn from the run's seed), repetitions interleaved
  with the fault-free ones, and the faulty rate as a share of the fault-free one (issue 11's
  target: >= 90 % at P = 0.3).

N = 20 and 50 use ``generate_scenario(N, seed=1, extra_edges=0)``: per graph a random spanning
tree (mean degree ~2, like the HELICS ring), two graphs switched every 20 steps. HELICS numbers
come from ``../shared/bench/helics/run.sh`` next to the repository (or ``$HELICS_BENCH``) when
``--helics`` is given.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

TARGETS = {5: 2500, 20: 500, 50: 175}
FAULT_RATE_TARGET = 0.9
"""Steps/s under a 30 % Bernoulli plan, as a share of the fault-free steps/s (issue 11)."""
STARTUP_TARGETS = {5: 3.0, 50: 15.0}
FOLLOWER_PEAK_RSS_TARGET_MB = 70
"""A follower's peak resident set (VmHWM), shared libraries' pages included (tests/test_runtime.py)."""
FOLLOWER_PSS_TARGET_MB = 40
"""A follower's proportional set size, its share of the pages it maps (tests/test_runtime.py). It
depends on how many processes share the libraries' pages: 23-26 MB in a 7-process run among other
runs, 35 MB once with nothing else running (Dec 16), so the bound on the process's own memory is
FOLLOWER_ANON_TARGET_MB."""
FOLLOWER_ANON_TARGET_MB = 30
"""A follower's private anonymous memory (RssAnon): its own heap and stacks, ~21 MB measured."""
DEFAULT_STEPS = {5: 20000, 20: 5000, 50: 2000}
REPO = Path(__file__).resolve().parents[2]
HELICS = Path(os.environ.get("HELICS_BENCH") or REPO.parent / "shared" / "bench" / "helics" / "run.sh")


def scenario_for(n: int, tmp: Path) -> str:
    if n == 5:
        return "paper"
    from poscon.shared.theory.generate import generate_scenario
    from poscon.shared.model.dump import dumps_scenario

    sc = generate_scenario(n, seed=1, extra_edges=0, dwell=20, steps=1000)
    path = tmp / f"bench-{n}.toml"
    path.write_text(dumps_scenario(sc))
    return str(path)


SAMPLE_EVERY = 0.5
"""Seconds between memory samples (VmHWM). PSS is read once per run: reading
/proc/PID/smaps_rollup walks the process's mappings under its mmap lock, which slows the run it
measures when done often."""


def follower_pids(run_id: str) -> list[int]:
    """The follower processes of run ``run_id``: by their command line (``poscon follower ...
    --run-id ID``), or, forked (``--spawn fork``), as the children named ``follower N`` of the
    run's fork server (``poscon.agents.forkserver --run-id ID``)."""
    pids, servers, named = [], set(), []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().split(b"\0")
                comm = (d / "comm").read_text().strip()
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError):
                continue
            if run_id.encode() in cmd and b"follower" in cmd:
                pids.append(int(d.name))
            elif run_id.encode() in cmd and b"poscon.agents.forkserver" in cmd:
                servers.add(int(d.name))
            if comm.startswith("follower "):
                named.append((int(d.name), ppid))
    return pids + [pid for pid, ppid in named if ppid in servers]


def peak_rss(pid: int) -> float | None:
    """VmHWM (peak resident set) in MB; None once the process is exiting. Cheap: no page walk.
    RSS counts whatever pages of the shared libraries happen to be mapped (page-cache state)."""
    try:
        st = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    return next((int(x.split()[1]) / 1024 for x in st.splitlines() if x.startswith("VmHWM:")), None)


def pss(pid: int) -> float | None:
    """Proportional set size in MB (the process's share of shared pages); walks the page tables."""
    try:
        return sum(int(x.split()[1]) for x in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()
                   if x.startswith("Pss:")) / 1024
    except OSError:
        return None


def bernoulli_plan(p: float, tmp: Path) -> Path:
    """A plan losing every link with probability p at every step, for any scenario."""
    path = tmp / f"bernoulli-{p:g}.toml"
    path.write_text(f'[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = {p!r}\n')
    return path


def one_run(scenario: str, steps: int, window: int | None, mode: str, tmp: Path, transport: str | None = None,
            rerun: str = "off", faults: Path | None = None) -> dict:
    run_id = "B" + uuid.uuid4().hex[:10]
    out = tmp / run_id
    argv = [sys.executable, "-m", "poscon.coordinator.cli", "run", scenario, "--steps", str(steps), "--out", str(out),
            "--run-id", run_id, "--rerun", rerun, "--quiet", "--mode", mode]
    if faults is not None:
        argv += ["--faults", str(faults)]
    if window is not None:
        argv += ["--window", str(window)]
    if transport is not None:
        argv += ["--transport", transport]
    load = os.getloadavg()[0]
    t0 = time.time()
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rss = pss_max = 0.0
    samples = 0
    while p.poll() is None:
        pids = follower_pids(run_id)
        rss = max([rss, *(v for v in map(peak_rss, pids) if v is not None)])
        samples += bool(pids)
        if samples == 4:  # PSS once, a few seconds in
            pss_max = max([0.0, *(v for v in map(pss, pids) if v is not None)])
        try:
            p.wait(timeout=SAMPLE_EVERY)
        except subprocess.TimeoutExpired:
            pass
    stdout, stderr = p.communicate()
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return {"ok": False, "error": stderr.strip()[-300:] or stdout[-300:]}
    rt = s["runtime"]
    return {"ok": p.returncode == 0 and s.get("status") == "ok", "steps_per_s": rt.get("steps_per_s"),
            "startup_s": (rt["step0_wall_time"] - t0) if rt.get("step0_wall_time") else None,
            "roll_call_s": rt.get("roll_call_s"), "rss_mb": rss, "pss_mb": pss_max, "load": load, "window": rt.get("window"),
            "mode": rt.get("mode"), "transport": transport or "default", "rerun": rerun,
            "faults": faults is not None, "link_dropped": (s["dropped"]["total"] or {}).get("link_dropped", 0),
            "error": (s.get("error") or {}).get("message") or (stderr.strip()[-300:] if p.returncode else None)}


def run_helics(ns: list[int], reps: int) -> str:
    if not HELICS.is_file():
        return f"HELICS benchmark not found at {HELICS}"
    cmd = ["bash", str(HELICS), "--ns", ",".join(map(str, ns)), "--cores", "tcp", "--reps", str(reps)]
    cp = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    lines = [ln for ln in cp.stdout.splitlines() if ln.startswith("helics ")]
    return "\n".join(lines) if lines else (cp.stdout[-500:] + cp.stderr[-500:])


def report(n: int, w: int | None, transport: str | None, rerun: str, steps: int, runs: list[dict],
           faults: str = "") -> float | None:
    """Print one variant's line; returns its median steps/s (None: every run failed)."""
    ok = [r for r in runs if r["ok"]]
    if not ok:
        print(f"N={n} W={w} {faults}: failed: {runs[-1].get('error')}", flush=True)
        return None
    rate = [r["steps_per_s"] for r in ok]
    start = [r["startup_s"] for r in ok]
    target = TARGETS.get(n)
    st = STARTUP_TARGETS.get(n)
    print(f"N={n:<3} {ok[0]['mode']:<6} {transport or '':<4} rerun={rerun:<4} {faults or 'no faults':<11} "
          f"W={ok[0]['window']:<3} T={steps:<6} "
          f"steps/s median {statistics.median(rate):7.0f} "
          f"[{', '.join(f'{v:.0f}' for v in rate)}]"
          + (f" (target {target})" if target else "")
          + f"  start-up median {statistics.median(start):.2f} s" + (f" (target {st:g})" if st else "")
          + f"  follower peak RSS max {max(r['rss_mb'] for r in ok):.0f} MB (target {FOLLOWER_PEAK_RSS_TARGET_MB}), "
          f"PSS max {max(r['pss_mb'] for r in ok):.0f} MB (target {FOLLOWER_PSS_TARGET_MB})"
          + "  load " + ", ".join(f"{r['load']:.1f}" for r in ok) + f"  ok {len(ok)}/{len(runs)}"
          + (f"  link_dropped {ok[0]['link_dropped']}" if faults else ""), flush=True)
    return statistics.median(rate)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ns", default="5,20,50", help="follower counts (5 = the paper example)")
    ap.add_argument("--windows", default="", help="grant windows to try, e.g. 1,16,64 (default: the clock's)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--steps", type=int, default=None, help="T (default: 20000 / 5000 / 2000 for N = 5 / 20 / 50)")
    ap.add_argument("--mode", choices=("auto", "peer", "router"), default="auto")
    ap.add_argument("--transports", default="", help="local transports to compare, e.g. unix,tcp "
                    "(repetitions interleaved; default: poscon run's)")
    ap.add_argument("--rerun", default="off", help="Rerun modes to compare, e.g. off,save (repetitions "
                    "interleaved; default off)")
    ap.add_argument("--faults", type=float, default=None, metavar="P",
                    help="also run each case under a Bernoulli plan losing every link with probability P "
                         "(e.g. 0.3), interleaved, and print its rate as a share of the fault-free one")
    ap.add_argument("--helics", action="store_true", help="also run the HELICS peer benchmark (tcp core)")
    ap.add_argument("--json", type=Path, default=None, help="write every run's figures here")
    a = ap.parse_args(argv)
    ns = [int(x) for x in a.ns.split(",")]
    windows = [int(x) for x in a.windows.split(",")] if a.windows else [None]
    transports = a.transports.split(",") if a.transports else [None]
    reruns = a.rerun.split(",")
    fault_modes = [False, True] if a.faults is not None else [False]
    variants = [(t, r, f) for f in fault_modes for r in reruns for t in transports]
    print(f"# poscon runtime benchmark  cpus={os.cpu_count()}  python {sys.version.split()[0]}  "
          f"ZENOH_RUNTIME={os.environ.get('ZENOH_RUNTIME', '(poscon default)')}", flush=True)
    results = []
    with tempfile.TemporaryDirectory(prefix="poscon-bench-") as td:
        tmp = Path(td)
        plan = bernoulli_plan(a.faults, tmp) if a.faults is not None else None
        label = f"faults {100 * a.faults:g} %" if a.faults is not None else ""
        for n in ns:
            scen = scenario_for(n, tmp)
            steps = a.steps or DEFAULT_STEPS.get(n, 2000)
            for w in windows:
                # repetitions interleaved across variants: a slow phase of the host hits each alike
                by_variant: dict = {v: [] for v in variants}
                for _ in range(a.reps):
                    for t, r, f in variants:
                        by_variant[(t, r, f)].append(one_run(scen, steps, w, a.mode, tmp, t, r, plan if f else None))
                medians = {}
                for (t, r, f), runs in by_variant.items():
                    results += [dict(x, N=n, steps=steps) for x in runs]
                    medians[(t, r, f)] = report(n, w, t, r, steps, runs, label if f else "")
                for t, r, f in variants:
                    if not f:
                        continue
                    base, faulty = medians[(t, r, False)], medians[(t, r, True)]
                    if base and faulty:
                        print(f"N={n:<3} W={w or 'default'} {label}: {faulty:.0f} steps/s = "
                              f"{100 * faulty / base:.0f} % of the fault-free {base:.0f} steps/s "
                              f"(target >= {100 * FAULT_RATE_TARGET:.0f} %)", flush=True)
        if a.helics:
            print(run_helics(ns, max(1, min(a.reps, 3))), flush=True)
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
