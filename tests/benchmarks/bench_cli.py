"""Benchmark of the command line as a user meets it (a script, not a test): wall times to quote.

    python tests/benchmarks/bench_cli.py                 # 7 runs of each, median
    python tests/benchmarks/bench_cli.py --runs 11 --poscon /other/venv/bin/poscon   # another install
    python tests/benchmarks/bench_cli.py --poscon "env PYTHONPATH=/tmp/old python -m poscon.coordinator.cli"

Each run is a fresh process (interpreter start and imports included, as the user waits for them):
``poscon --help``, ``poscon check paper`` (exit 1: the published gains fail) and ``poscon simulate
paper --steps 10000`` with its six figures, into a temporary directory. Targets (issue 10): 0.2 s,
0.5 s and 1.0 s. Printed per command: median and min wall time, median CPU time of the process and
its children, and the 1-minute load average around the series: the machine is shared, and other
work on it makes wall times longer and the CPU times a better gauge.
"""

from __future__ import annotations

import argparse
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=7, help="runs per command (median reported)")
    ap.add_argument("--poscon", help="the poscon command line to time (default: this environment's poscon)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed runs first (page cache, .pyc files)")
    a = ap.parse_args()
    base = shlex.split(a.poscon) if a.poscon else default_poscon()
    print(f"{' '.join(base)}; {os.cpu_count()} cores; {a.runs} runs each (median, min); CPU = process + children")
    with tempfile.TemporaryDirectory(prefix="bench-cli-") as d:
        tmp = Path(d)
        for label, args, ok, target in COMMANDS:
            cmd = base + args
            for i in range(a.warmup):
                run_once(cmd, ok, tmp, -1 - i)
            load0 = os.getloadavg()[0]
            walls, cpus = zip(*(run_once(cmd, ok, tmp, i) for i in range(a.runs)))
            load1 = os.getloadavg()[0]
            med = statistics.median(walls)
            print(f"{label:<38} {med:6.3f} s  (min {min(walls):.3f}, CPU {statistics.median(cpus):.3f} s; "
                  f"target {target:.1f} s: {'met' if med < target else 'NOT met'}; load {load0:.2f}-{load1:.2f})")


if __name__ == "__main__":
    main()
