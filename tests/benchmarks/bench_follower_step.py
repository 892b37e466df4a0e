#!/usr/bin/env python3
"""Python cost of one follower step, in-process (a script, not a test): no Zenoh, no kernel.

    python tests/benchmarks/bench_follower_step.py            # every follower of the paper
    python tests/benchmarks/bench_follower_step.py --scenario paper-repaired --steps 50000

A real ``FollowerAgent`` on a stand-in bus (``tests/stub_bus.py``, keeping nothing) gets, for every step, the grants and the neighbour
payloads it would receive (pre-encoded, as Zenoh would hand them over), and the time per step of
its callbacks is measured: decode, bookkeeping, the ``laws`` calls, encode. What is left of a
step's CPU in a real run is Zenoh, the kernel and cold caches (deploy/RUNTIME.md). Also a handy
gauge of how fast the host is right now, next to ``bench_runtime.py``'s figures.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from poscon.agents.follower import FollowerAgent
from poscon.shared.theory.design import resolve_design
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import Grant, LeaderBlock
from poscon.shared.model.load import load_scenario
from poscon.shared.model.seeded import switching_signal

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from tests.stub_bus import StubBus  # noqa: E402

RUN_ID = "bench"
WINDOW = 64


def one_run(sc, design, fid: int, T: int) -> float:
    """Microseconds per step of follower ``fid`` over T steps."""
    sig = switching_signal(sc, T, None)
    bus = StubBus(keep=False)
    a = FollowerAgent(sc, design.for_follower(fid), design.mu, fid, bus, RUN_ID, T, None, 2.0)
    a.start()
    w = np.linspace(0.1, 0.9, sc.leader.n)
    inbox = [[(bus.subs[keys.observer(RUN_ID, j, int(sig[k]))], codec.encode_observer_state(RUN_ID, j, k, w))
              for j, _ in a.need[int(sig[k])]] for k in range(T)]
    grants = {f: codec.encode(Grant(run_id=RUN_ID, upto=min(T, f + WINDOW), first=f,
                                    sigma=tuple(int(p) for p in sig[f:min(T, f + WINDOW + 1)]), window=WINDOW))
              for f in range(0, T, WINDOW)}
    lead_cb = bus.subs.get(keys.leader(RUN_ID))
    leads = {f: codec.encode(LeaderBlock(run_id=RUN_ID, first=f, x0=np.ones((S, sc.leader.n)),
                                         y0=np.ones((S, sc.leader.C.shape[0]))))
             for f in range(0, T, WINDOW) for S in [min(WINDOW, T + 1 - f)]} if lead_cb else {}
    on_grant = bus.subs[keys.grant(RUN_ID)]
    t0 = time.perf_counter()
    for k in range(T):
        if k in grants:
            on_grant(grants[k])
            if lead_cb:
                lead_cb(leads[k])
        for fn, payload in inbox[k]:
            fn(payload)
    dt = time.perf_counter() - t0
    if a.k != T:
        raise SystemExit(f"follower {fid} stopped at step {a.k} of {T}")
    return dt / T * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--reps", type=int, default=5)
    a = ap.parse_args(argv)
    sc = load_scenario(a.scenario)
    design = resolve_design(sc)
    print(f"# follower step in-process  scenario={sc.name}  controller={sc.controller}  T={a.steps}  "
          f"python {sys.version.split()[0]}  numpy {np.__version__}")
    for f in sc.followers:
        runs = sorted(one_run(sc, design, f.id, a.steps) for _ in range(a.reps))
        print(f"follower {f.id:<3} n={f.n}  {statistics.median(runs):5.1f} us/step median of {a.reps} "
              f"(min {runs[0]:.1f}, max {runs[-1]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
