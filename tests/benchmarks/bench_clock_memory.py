#!/usr/bin/env python3
"""Benchmark of the clock's memory against the length of a run (a script, not a test).

    python tests/benchmarks/bench_clock_memory.py                    # T = 10^4, 10^5, 10^6, N = 5 (paper)
    python tests/benchmarks/bench_clock_memory.py --steps 10000,100000
    python tests/benchmarks/bench_clock_memory.py --recorder         # the recorder alone (fast)

Each run is ``poscon run paper --steps T --rerun off`` as a user starts it (launcher, clock, leader
and five followers as processes). The figure is the clock process's peak resident set
(ru_maxrss), which the clock measures after it has written its run directory and puts into
``summary.json`` (``runtime.max_rss_mb``): the end of the run (trajectory.npz and summary.json
written from the streamed record) included. Issue 11's target: flat within +-10 MB of the
T = 10^4 figure up to T = 10^6.

``--recorder``: the recorder alone (``runtime.recorder.Recorder`` streaming to a run directory,
fed the rows of T steps in blocks of 16 and told of each completed block, then ``write``), one
child process per T, which prints its peak resident set and its resident set before the first
step: what the record itself costs, without the clock's switching signal (int64 per step, kept
by ``clock.Clock``) or the transport.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

FLAT_MB = 10.0
"""Issue 11: the clock's peak memory stays within this of its T = 10^4 figure up to T = 10^6."""
DEFAULT_STEPS = (10_000, 100_000, 1_000_000)

RECORDER_CHILD = r"""
import json, resource, sys, tempfile
from pathlib import Path
import numpy as np
from poscon.coordinator.runtime.recorder import Recorder
from poscon.shared.model.load import load_scenario
from poscon.shared.model.seeded import switching_signal
from poscon.shared.record.rows import Shapes
from poscon.shared.theory.design import resolve_design

T = int(sys.argv[1])
sc = load_scenario("paper")
design = resolve_design(sc)
shapes = Shapes.of(sc)
B = 16
rng = np.random.default_rng(0)
rows = {fid: rng.random((B, shapes.row_width(fid))) for fid in sc.ids}
x0 = rng.random((B, shapes.n0))
graphs = np.zeros(B, dtype=np.int64)
def rss_mb():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS")) / 1024
with tempfile.TemporaryDirectory() as d:
    rec = Recorder(sc, T, out=Path(d) / "run", design=design)
    before = rss_mb()
    for first in range(0, T + 1, B):
        n = min(B, T + 1 - first)
        rec.granted(first, graphs[:max(0, min(n, T - first))])
        rec.add_leader(first, x0[:n])
        for fid in sc.ids:
            rec.add_rows(fid, first, rows[fid][:n])
        rec.completed(first + n - 1)
    rec.write(Path(d) / "run", design, {"status": "ok"}, last_complete=T, seed=None)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"T": T, "before_mb": before, "peak_mb": peak}))
"""


def load() -> float:
    return os.getloadavg()[0]


def run_clock(T: int, tmp: Path, window: int | None) -> dict:
    out = tmp / f"run-{T}"
    run_id = "M" + uuid.uuid4().hex[:10]
    argv = [sys.executable, "-m", "poscon.coordinator.cli", "run", "paper", "--steps", str(T), "--out", str(out),
            "--run-id", run_id, "--rerun", "off", "--quiet", *(["--window", str(window)] if window else [])]
    p = subprocess.run(argv, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"poscon run --steps {T} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    s = json.loads((out / "summary.json").read_text())
    rt = s["runtime"]
    return {"T": T, "peak_mb": rt["max_rss_mb"], "steps_per_s": rt.get("steps_per_s"),
            "npz_mb": (out / "trajectory.npz").stat().st_size / 2**20}


def run_recorder(T: int) -> dict:
    p = subprocess.run([sys.executable, "-c", RECORDER_CHILD, str(T)], capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"the recorder child failed at T = {T}:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", default=",".join(map(str, DEFAULT_STEPS)), help="comma-separated T values")
    ap.add_argument("--window", type=int, default=None, help="grant window (default: the clock's)")
    ap.add_argument("--recorder", action="store_true", help="the recorder alone, in a child process per T")
    args = ap.parse_args(argv)
    steps = [int(v) for v in args.steps.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for T in steps:
            la = load()
            r = run_recorder(T) if args.recorder else run_clock(T, Path(d), args.window)
            r["load"] = la
            rows.append(r)
            if args.recorder:
                print(f"T = {T:>8}: recorder process peak RSS {r['peak_mb']:7.1f} MB "
                      f"(before the first step {r['before_mb']:.1f} MB)  load {la:.1f}", flush=True)
            else:
                sps = f"{r['steps_per_s']:.0f} steps/s" if r["steps_per_s"] else "-"
                print(f"T = {T:>8}: clock peak RSS {r['peak_mb']:7.1f} MB  ({sps}, trajectory.npz "
                      f"{r['npz_mb']:.1f} MB)  load {la:.1f}", flush=True)
    base = rows[0]["peak_mb"]
    worst = max(abs(r["peak_mb"] - base) for r in rows)
    verdict = "flat" if worst <= FLAT_MB else "NOT flat"
    print(f"largest difference from T = {rows[0]['T']}: {worst:.1f} MB ({verdict}: target +-{FLAT_MB:g} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
