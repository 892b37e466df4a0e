"""Benchmark of the command line as a user meets it (a script, not a test): wall times to quote.

    python tests/benchmarks/bench_cli.py                 # 7 runs of each, median
    python tests/benchmarks/bench_cli.py --runs 11 --poscon /other/venv/bin/poscon   # another install
    python tests/benchmarks/bench_cli.py --poscon "env PYTHONPATH=/tmp/old python -m poscon.coordinator.cli"
    python tests/benchmarks/bench_cli.py --against "env PYTHONPATH=/tmp/old python -m poscon.coordinator.cli"
    python tests/benchmarks/bench_cli.py --only simulate --phases [--phases-pythonpath /tmp/old]

Each run is a fresh process (interpreter start and imports included, as the user waits for them):
``poscon --help``, ``poscon check paper`` (exit 1: the published gains fail) and ``poscon simulate
paper --steps 10000`` with its six figures, into a temporary directory. Targets (issue 10): 0.2 s,
0.5 s and 1.0 s. Printed per command: median and min wall time, median CPU time of the process and
its children, and the 1-minute load average around the series: the machine is shared, and other
work on it makes wall times longer and the CPU times a better gauge.

``--against CMD`` times another command line (an older tree, say) run by run alternately with this
one, so that both see the same load. ``--phases`` prints where the time of ``simulate paper
--steps 10000`` goes, as CPU seconds per phase in a fresh process (median of the runs): imports,
scenario and design, the loop, the run directory, matplotlib's import, the figures;
``--phases-pythonpath DIR`` measures the tree at DIR the same way (the packages as installed there).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMANDS = (
    ("poscon --help", ["--help"], (0,), 0.2),
    ("poscon check paper", ["check", "paper"], (1,), 0.5),
    ("poscon simulate paper --steps 10000", ["simulate", "paper", "--steps", "10000", "--out", "{out}"], (0,), 1.0),
)

PHASES = r"""
import json, sys, time
T = time.process_time
t = [T()]
import numpy
t.append(T())
import poscon
from poscon import _inputs
from poscon._trajectory import Trajectory
from poscon.shared.record.rundir import write_run_dir
from poscon.shared.sim.simulator import simulate
t.append(T())
sc = poscon.load("paper")
d = _inputs.run_design(None, sc)
t.append(T())
rec = simulate(sc, d, steps=10000)
t.append(T())
traj = Trajectory.of(rec, scenario=sc.with_changes(steps=10000), design=d)
write_run_dir(sys.argv[1], traj.scenario, d, traj, extra_summary={"kind": "simulate"})
t.append(T())
try:  # as the command imports it
    from poscon.coordinator.viz.figures import import_for_files
except ImportError:  # an older tree
    import matplotlib.figure, matplotlib.backends.backend_agg
else:
    import_for_files()
t.append(T())
from poscon.coordinator.viz.figures import write_figures
write_figures(traj, sys.argv[1] + "/figures", title=sc.name)
t.append(T())
print(json.dumps([b - a for a, b in zip(t, t[1:])]))
"""
PHASE_NAMES = ("numpy import", "poscon imports", "load + design", "loop (10000 steps)", "run directory",
               "matplotlib import", "six figures")


def default_poscon() -> list[str]:
    exe = Path(sys.executable).with_name("poscon")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("poscon")
    return [found] if found else [sys.executable, "-m", "poscon.coordinator.cli"]


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_once(cmd: list[str], ok: tuple[int, ...], tmp: Path, n: int) -> tuple[float, float]:
    out = tmp / f"run{n}"
    args = [a.replace("{out}", str(out)) for a in cmd]
    c0 = children_cpu()
    t0 = time.perf_counter()
    p = subprocess.run(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=300)
    wall = time.perf_counter() - t0
    if p.returncode not in ok:
        raise SystemExit(f"{' '.join(args)}: exit {p.returncode} (expected {ok}):\n{p.stderr[-2000:]}")
    shutil.rmtree(out, ignore_errors=True)
    return wall, children_cpu() - c0


def line(label: str, walls: list[float], cpus: list[float], target: float, load: tuple[float, float]) -> str:
    med = statistics.median(walls)
    return (f"{label:<44} {med:6.3f} s  (min {min(walls):.3f}, CPU {statistics.median(cpus):.3f} s; "
            f"target {target:.1f} s: {'met' if med < target else 'NOT met'}; load {load[0]:.2f}-{load[1]:.2f})")


def phases(runs: int, tmp: Path, pythonpath: str | None) -> list[float]:
    """Median CPU seconds per phase (``PHASE_NAMES``) over ``runs`` fresh processes."""
    env = dict(os.environ, **({"PYTHONPATH": pythonpath} if pythonpath else {}))
    rows = []
    for i in range(runs):
        out = tmp / f"phases{i}"
        p = subprocess.run([sys.executable, "-c", PHASES, str(out)], capture_output=True, text=True, timeout=300,
                           env=env)
        if p.returncode != 0:
            raise SystemExit(f"phases: exit {p.returncode}:\n{p.stderr[-2000:]}")
        rows.append(json.loads(p.stdout.splitlines()[-1]))
        shutil.rmtree(out, ignore_errors=True)
    return [statistics.median(col) for col in zip(*rows)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=7, help="runs per command (median reported)")
    ap.add_argument("--poscon", help="the poscon command line to time (default: this environment's poscon)")
    ap.add_argument("--against", metavar="CMD", help="another poscon command line, timed alternately with it")
    ap.add_argument("--only", choices=["help", "check", "simulate"], help="time only this command")
    ap.add_argument("--warmup", type=int, default=1, help="untimed runs first (page cache, .pyc files)")
    ap.add_argument("--phases", action="store_true", help="also print where simulate's time goes (CPU per phase)")
    ap.add_argument("--phases-pythonpath", metavar="DIR", help="and the same for the packages at DIR")
    a = ap.parse_args()
    bases = {"this": shlex.split(a.poscon) if a.poscon else default_poscon()}
    if a.against:
        bases["against"] = shlex.split(a.against)
    for name, base in bases.items():
        print(f"{name}: {' '.join(base)}")
    print(f"{os.cpu_count()} cores; {a.runs} runs each (median, min); CPU = process + children")
    with tempfile.TemporaryDirectory(prefix="bench-cli-") as d:
        tmp = Path(d)
        for label, args, ok, target in COMMANDS:
            if a.only and not label.startswith(f"poscon {a.only}") and not (a.only == "help" and "--help" in label):
                continue
            cmds = {name: base + args for name, base in bases.items()}
            for i in range(a.warmup):
                for cmd in cmds.values():
                    run_once(cmd, ok, tmp, -1 - i)
            load0 = os.getloadavg()[0]
            times: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name in cmds}
            for i in range(a.runs):  # alternately: both series see the same load
                for name, cmd in cmds.items():
                    w, c = run_once(cmd, ok, tmp, i)
                    times[name][0].append(w)
                    times[name][1].append(c)
            load = (load0, os.getloadavg()[0])
            for name, (walls, cpus) in times.items():
                print(line(label if len(cmds) == 1 else f"{label} [{name}]", walls, cpus, target, load))
        if a.phases or a.phases_pythonpath:
            trees = {"this": None} | ({"at " + a.phases_pythonpath: a.phases_pythonpath} if a.phases_pythonpath else {})
            results = {}
            load0 = os.getloadavg()[0]
            for i in range(a.runs):  # alternately, one process each
                for name, pp in trees.items():
                    results.setdefault(name, []).append(phases(1, tmp, pp))
            load = (load0, os.getloadavg()[0])
            print(f"\nsimulate paper --steps 10000, CPU s per phase (median of {a.runs}; "
                  f"load {load[0]:.2f}-{load[1]:.2f}; interpreter start not included)")
            print(f"{'phase':<22}" + "".join(f"{name:>18}" for name in trees))
            meds = {name: [statistics.median(c) for c in zip(*rows)] for name, rows in results.items()}
            for j, ph in enumerate(PHASE_NAMES):
                print(f"{ph:<22}" + "".join(f"{meds[name][j]:18.3f}" for name in trees))
            print(f"{'total':<22}" + "".join(f"{sum(meds[name]):18.3f}" for name in trees))


if __name__ == "__main__":
    main()
