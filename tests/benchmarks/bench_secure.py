#!/usr/bin/env python3
"""Benchmark of ``--secure`` (a script, not a test): steps/s of ``poscon run`` with and without it.

    python tests/benchmarks/bench_secure.py                      # paper, 20000 steps, 3 repetitions
    python tests/benchmarks/bench_secure.py --steps 50000 --reps 5 --variants plain,tcp,secure
    python tests/benchmarks/bench_secure.py --scenario paper-repaired --window 1

Variants, repetitions interleaved (plain, tcp, secure, plain, ...) so that other work on the
machine weighs on each alike:

- ``plain``: ``poscon run S --rerun off`` as a user starts it (Unix sockets by default);
- ``tcp``: the same over loopback TCP (``--transport tcp``): TLS runs over TCP, so secure vs tcp
  is the cost of TLS and the ACL, secure vs plain what a user gives up;
- ``secure``: ``poscon run S --rerun off --secure DIR``, DIR made once by ``poscon certs init DIR
  --scenario S`` (loopback TLS with mutual authentication and the run's access-control list).

Printed per variant: median and min steps/s (``summary.json``: T / time from the first grant to
the last complete step), the 1-minute load average, and for secure its median as a share of
plain's and tcp's (issue 12's target: >= 70 % of plain). Every run has the same seed, and every
run's trajectory.npz is compared with the first plain one for exact equality (issue 12: secure
equals plain bit for bit): a difference, or a run that does not end ok, stops the script, exit 1.

Needs the launcher's ``--secure`` (tls/127.0.0.1 endpoints for every process, identities passed
to the programs); until then the secure variant fails at once with ``poscon run``'s own error.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

TARGET_SHARE = 0.70
"""Secure steps/s as a share of plain steps/s (issue 12)."""
VARIANTS = {"plain": [], "tcp": ["--transport", "tcp"], "secure": ["--secure", "{certs}"]}


def poscon() -> list[str]:
    exe = Path(sys.executable).with_name("poscon")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "poscon.coordinator.cli"]


def run_once(a: argparse.Namespace, variant: str, certs: Path, out: Path) -> float:
    extra = [x.replace("{certs}", str(certs)) for x in VARIANTS[variant]]
    cmd = [*poscon(), "run", a.scenario, "--rerun", "off", "--quiet", "--steps", str(a.steps), "--seed", str(a.seed),
           "--out", str(out), *(["--window", str(a.window)] if a.window else []), *extra]
    p = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=a.timeout)
    try:
        s = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        s = {}
    if p.returncode != 0 or s.get("status") != "ok":
        raise SystemExit(f"{variant}: {' '.join(cmd)}: exit {p.returncode}, status {s.get('status')}:\n"
                         f"{p.stderr[-2000:]}")
    return float(s["runtime"]["steps_per_s"])


def same_trajectory(a: Path, b: Path) -> bool:
    with np.load(a / "trajectory.npz") as x, np.load(b / "trajectory.npz") as y:
        return x.files == y.files and all(np.array_equal(x[k], y[k]) for k in x.files)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--window", type=int, default=None, help="grant window (default: poscon run's)")
    ap.add_argument("--variants", default="plain,tcp,secure", help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds one run may take")
    a = ap.parse_args()
    variants = a.variants.split(",")
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        ap.error(f"unknown variants {sorted(unknown)}")
    rates: dict[str, list[float]] = {v: [] for v in variants}
    loads: dict[str, list[float]] = {v: [] for v in variants}
    print(f"{a.scenario}, {a.steps} steps, seed {a.seed}, {a.reps} repetitions; {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory(prefix="bench-secure-") as d:
        tmp = Path(d)
        certs = tmp / "certs"
        subprocess.run([*poscon(), "certs", "init", str(certs), "--scenario", a.scenario], check=True,
                       stderr=subprocess.DEVNULL)
        reference: Path | None = None
        for rep in range(a.reps):
            for v in variants:
                out = tmp / f"{v}-{rep}"
                loads[v].append(os.getloadavg()[0])
                rates[v].append(run_once(a, v, certs, out))
                if reference is None:
                    reference = out
                elif not same_trajectory(reference, out):
                    print(f"{v} run {rep}: trajectory differs from {reference.name}'s", file=sys.stderr)
                    return 1
                elif out != reference:
                    shutil.rmtree(out)
                print(f"  rep {rep} {v:<7} {rates[v][-1]:8.0f} steps/s (load {loads[v][-1]:.2f})", flush=True)
    med = {v: statistics.median(r) for v, r in rates.items()}
    for v in variants:
        print(f"{v:<7} median {med[v]:8.0f} steps/s  (min {min(rates[v]):.0f}; load {statistics.median(loads[v]):.2f})")
    print("every trajectory equal to the first run's (exact)")
    if "secure" in med:
        for base in ("plain", "tcp"):
            if base in med:
                share = med["secure"] / med[base]
                print(f"secure / {base}: {share:.0%}" + (f" (target >= {TARGET_SHARE:.0%}: "
                      f"{'met' if share >= TARGET_SHARE else 'NOT met'})" if base == "plain" else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
