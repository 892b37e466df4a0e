"""Benchmark of the reference simulator (a script, not a test): prints figures to quote.

    python tests/benchmarks/bench_simulator.py            # paper 10^4 steps, 10^4 followers

Targets (issue 3): the paper example, 10,000 steps in <= 0.5 s; a generated scenario with 10,000
followers of mixed sizes >= 5e6 follower-steps/s; memory bounded (run_stats keeps O(N)). Under a
30 % Bernoulli fault plan (issue 11) the same runs again, the realization drawn beforehand (timed
apart): the faulty path builds each step's neighbour table from the drop mask.
"""

from __future__ import annotations

import argparse
import resource
import time

from poscon.shared.model.fault_realization import realize
from poscon.shared.model.faults import parse_faults
from poscon.shared.model.seeded import switching_signal
from poscon.shared.theory.design import resolve_design
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.model.load import load_scenario
from poscon.shared.sim.simulator import run_stats, simulate


def best_of(fn, reps: int) -> float:
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--followers", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=1000)
    a = ap.parse_args()

    sc = load_scenario("paper")
    d = resolve_design(sc)
    t = best_of(lambda: simulate(sc, d, steps=10_000), a.reps)
    print(f"paper, 10,000 steps, full record: {t:.3f} s (best of {a.reps}; target <= 0.5 s)")
    t = best_of(lambda: run_stats(sc, d, steps=10_000), a.reps)
    print(f"paper, 10,000 steps, run_stats:   {t:.3f} s")

    t0 = time.perf_counter()
    big = generate_scenario(a.followers, seed=7, sizes=(1, 2, 3, 4))
    t1 = time.perf_counter()
    bd = resolve_design(big)
    t2 = time.perf_counter()
    sizes = sorted({f.n for f in big.followers})
    print(f"generated {big.N} followers (sizes {sizes}, {len(big.graphs)} graphs): generate {t1 - t0:.2f} s, "
          f"design {t2 - t1:.2f} s")
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t = best_of(lambda: run_stats(big, bd, steps=a.steps), max(1, a.reps // 2))
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rate = big.N * a.steps / t
    print(f"{big.N} followers x {a.steps} steps (run_stats): {t:.3f} s = {rate / 1e6:.1f}e6 follower-steps/s "
          f"(target >= 5e6); peak RSS {rss1:.0f} MB (before {rss0:.0f} MB)")
    t = best_of(lambda: simulate(big, bd, steps=200), 1)
    rss2 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{big.N} followers x 200 steps (full record): {t:.3f} s = {big.N * 200 / t / 1e6:.1f}e6 follower-steps/s; "
          f"peak RSS {rss2:.0f} MB")

    bernoulli = [{"kind": "bernoulli", "links": "all", "p": 0.3}]
    real = realize(parse_faults(bernoulli, "bench", sc), sc, switching_signal(sc, 10_000))
    t = best_of(lambda: simulate(sc, d, steps=10_000, faults=real), a.reps)
    print(f"paper, 10,000 steps, 30 % Bernoulli drops, full record: {t:.3f} s")
    t0 = time.perf_counter()
    real = realize(parse_faults(bernoulli, "bench", big), big, switching_signal(big, a.steps))
    t1 = time.perf_counter()
    t = best_of(lambda: run_stats(big, bd, steps=a.steps, faults=real), max(1, a.reps // 2))
    print(f"{big.N} followers x {a.steps} steps, 30 % Bernoulli drops (run_stats): {t:.3f} s = "
          f"{big.N * a.steps / t / 1e6:.1f}e6 follower-steps/s (realization drawn in {t1 - t0:.2f} s, "
          f"{len(real.drops)} drops)")


if __name__ == "__main__":
    main()
