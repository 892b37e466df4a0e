"""Benchmark of the Rerun sink (a script, not a test): prints the figures to quote.

    python tests/benchmarks/bench_rerun.py                 # paper example, 20,000 steps
    python tests/benchmarks/bench_rerun.py --server        # also stream to a real `rerun --serve-grpc`

1. ``log_block`` alone, one step per call (a recorder with one new step per wake), in a tight loop,
   for ``--rerun off`` / ``save`` (/ ``save`` + ``connect``): the cost per call (median, p99, max),
   the loop's steps/s, the time ``close`` takes to drain, and the CPU the sink's background threads
   spend per step (process CPU minus the caller's).
2. A clock-like loop: the paper's closed loop stepped in process (``simulator.Stepper``: emit,
   advance, each follower's row packed into the record as it arrives, and ``log_block`` of the new
   step), as fast as it goes, with the sink off and on. The ratio is the share of the step rate
   kept with ``--rerun save`` at a rate ten times a distributed run's.
3. ``log_block`` paced at 2,500 steps/s (the runtime's target rate): the process CPU per step that
   ``--rerun save`` adds, next to the 800 us of CPU per step that 2 cores give a run at that rate.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from poscon.coordinator.viz.options import RerunOptions
from poscon.coordinator.viz.replay import RecordRows, record_rows
from poscon.coordinator.viz.sink import RerunSink
from poscon.shared.model.load import load_scenario
from poscon.shared.model.seeded import switching_signal
from poscon.shared.record.rows import NO_INPUT, Shapes
from poscon.shared.sim.simulator import Stepper, simulate
from poscon.shared.theory.design import resolve_design

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # run as a script from anywhere: tests/ importable
from tests.rerun_support import rerun_server  # noqa: E402

Step = tuple[int, np.ndarray, np.ndarray, dict[int, np.ndarray]]
"""The log_block arguments of one step: first, sigma (1,), x0 (1, n0), rows {fid: (1, width)}."""


def one_step_calls(rec: RecordRows) -> list[Step]:
    """One log_block call per step, as views of the record (what a recorder passes)."""
    return [(k, rec.sigma[k:k + 1], rec.x0[k:k + 1], {f: r[k:k + 1] for f, r in rec.rows.items()})
            for k in range(len(rec.sigma))]


def sink_for(mode: str, sc, d, tmp: Path, url: str | None) -> RerunSink:
    if mode == "off":
        return RerunSink(RerunOptions(modes=("off",)), sc, d, {})
    if mode == "save":
        return RerunSink(RerunOptions(modes=("save",), save_path=tmp / "bench.rrd"), sc, d, {})
    return RerunSink(RerunOptions(modes=("save", "connect"), save_path=tmp / "bench2.rrd", url=url), sc, d, {})


def tight_loop(mode: str, sc, d, inputs: list[Step], tmp: Path, url: str | None) -> None:
    sink = sink_for(mode, sc, d, tmp, url)
    sink.ready(30)  # channel start-up (blueprint, connect) out of the timed loop, as after a roll call
    times = np.empty(len(inputs))
    cpu0, th0, t0 = time.process_time(), time.thread_time(), time.perf_counter()
    for j, (k, sigma, x0, rows) in enumerate(inputs):
        a = time.perf_counter()
        sink.log_block(k, sigma, x0, rows)
        times[j] = time.perf_counter() - a
    loop = time.perf_counter() - t0
    t1 = time.perf_counter()
    sink.close()
    closing = time.perf_counter() - t1
    cpu, main_cpu = time.process_time() - cpu0, time.thread_time() - th0
    n = len(inputs)
    us = times * 1e6
    print(f"  {mode:<13} log_block median {np.median(us):5.1f} us  p99 {np.percentile(us, 99):6.1f} us  "
          f"max {us.max():7.1f} us | loop {n / loop:9,.0f} steps/s | close {closing:5.2f} s | "
          f"background CPU {max(0.0, cpu - main_cpu) / n * 1e6:5.1f} us/step | {sink.stats()['channels']}")


def clock_like(mode: str, sc, d, T: int, tmp: Path, url: str | None) -> float:
    """Steps/s of the in-process closed loop feeding the sink the way a clock's recorder does:
    each follower's row (``Shapes.row_parts``, as a follower packs it) stored in the record, then
    ``log_block`` of the completed step with views of the record."""
    st = Stepper(sc, d)
    shapes = Shapes.of(sc)
    sig = np.append(switching_signal(sc, T), -1)
    sink = sink_for(mode, sc, d, tmp, url)
    sink.ready(30)
    pos = {fid: (gi, j) for gi, g in enumerate(st.groups) for j, fid in enumerate(g.ids)}
    row = {fid: r for r, fid in enumerate(st.order)}
    x0 = np.empty((T + 1, shapes.n0))
    rows = {fid: np.empty((T + 1, shapes.row_width(fid))) for fid in shapes.followers}
    no_u = {fid: np.full(m, NO_INPUT) for fid, (_, m) in shapes.followers.items()}
    t0 = time.perf_counter()
    for k in range(T + 1):
        st.emit()
        x0[k] = st.x0[0]
        for fid, (gi, j) in pos.items():
            np.concatenate(shapes.row_parts(st.w[row[fid]], st.x[gi][j], st.eta[gi][j], st.y[gi][j],
                                            st.u[gi][j] if k < T else no_u[fid]), out=rows[fid][k])
        sink.log_block(k, sig[k:k + 1], x0[k:k + 1], {fid: r[k:k + 1] for fid, r in rows.items()})
        if k < T:
            st.advance(int(sig[k]))
    rate = (T + 1) / (time.perf_counter() - t0)
    sink.close()
    return rate


def thread_cpu() -> dict[tuple[str, str], float]:
    """CPU seconds of every thread of this process, by (tid, name) (Linux /proc; {} elsewhere)."""
    out = {}
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for t in tids:
        try:
            st = Path(f"/proc/self/task/{t}/stat").read_text()
        except OSError:
            continue
        name = st[st.index("(") + 1: st.rindex(")")]
        f = st[st.rindex(")") + 2:].split()
        out[(t, name)] = (int(f[11]) + int(f[12])) / tick
    return out


def paced(mode: str, sc, d, inputs: list[Step], rate: float, tmp: Path, url: str | None) -> tuple[float, float, float, str]:
    """log_block of one step at ``rate`` steps/s (the clock's pace): process CPU us/step, achieved steps/s,
    worst lateness of a step against its schedule (ms), and the CPU per step of each busy thread."""
    sink = sink_for(mode, sc, d, tmp, url)
    sink.ready(30)
    tick = threading.Event()
    th0 = thread_cpu()
    cpu0, t0 = time.process_time(), time.monotonic()
    late = 0.0
    for j, (k, sigma, x0, rows) in enumerate(inputs):
        due = t0 + j / rate
        now = time.monotonic()
        if due > now:
            tick.wait(due - now)
        else:
            late = max(late, now - due)
        sink.log_block(k, sigma, x0, rows)
    wall = time.monotonic() - t0
    th = thread_cpu()
    cpu = time.process_time() - cpu0
    sink.close()
    n = len(inputs)
    busy = sorted(((v - th0.get(key, 0.0)) / n * 1e6, key[1]) for key, v in th.items())
    per_thread = ", ".join(f"{name} {us:.1f}" for us, name in reversed(busy) if us >= 0.5)
    return cpu / n * 1e6, n / wall, late * 1e3, per_thread


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--server", action="store_true", help="also stream to a real rerun gRPC server")
    ap.add_argument("--reps", type=int, default=3, help="clock-like loop: best of REPS")
    ap.add_argument("--paced-seconds", type=float, default=4.0, help="length of the paced run")
    a = ap.parse_args()

    sc = load_scenario("paper")
    d = resolve_design(sc)
    traj = simulate(sc, d, steps=a.steps)
    inputs = one_step_calls(record_rows(traj, Shapes.of(sc)))
    with tempfile.TemporaryDirectory() as td, contextlib.ExitStack() as stack:
        tmp = Path(td)
        url = stack.enter_context(rerun_server(tmp))[0] if a.server else None
        modes = ["off", "save"] + (["save+connect"] if a.server else [])
        import rerun  # noqa: F401  -- import cost outside the timed loops (the sink imports it in a thread)

        print(f"paper example ({sc.N} followers), {a.steps:,} steps")
        print("1. log_block of one step in a tight loop")
        for m in modes:
            tight_loop(m, sc, d, inputs, tmp, url)
        print("2. clock-like loop (in-process closed loop + rows into the record + log_block), best of "
              f"{a.reps}")
        base = None
        for m in modes:
            rate = max(clock_like(m, sc, d, a.steps, tmp, url) for _ in range(a.reps))
            base = rate if m == "off" else base
            print(f"  {m:<13} {rate:9,.0f} steps/s  ({rate / base:.1%} of off)")
        n = min(len(inputs), int(a.paced_seconds * 2500))
        print(f"3. log_block paced at 2,500 steps/s for {n:,} steps: process CPU per step "
              "(sink threads and rerun's native threads included; the 2-core budget at 2,500 steps/s is "
              "800 us/step)")
        for m in modes:
            cpu, rate, late, per_thread = paced(m, sc, d, inputs[:n], 2500.0, tmp, url)
            print(f"  {m:<13} {cpu:6.1f} us CPU/step  {rate:7,.0f} steps/s achieved  worst lateness "
                  f"{late:5.1f} ms  | us/step by thread: {per_thread}")
        print("  (the caller's thread is 'python' with the largest share: the paced loop's own waits are in it)")

if __name__ == "__main__":
    main()
