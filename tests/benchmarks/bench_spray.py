"""Benchmark: 10^5 garbage messages sprayed at a running, unsecured run (issue 12 acceptance).

    python tests/benchmarks/bench_spray.py [-n 100000] [--rate 400] [--steps 20000] [--shm on|off|both]

Per configuration (Zenoh shared memory on -- today's default -- or off, the proposed fix W6): an
earlier run is captured for replays, a paced run of paper-repaired is started with ``poscon run
--transport tcp``, and ``tests.spray`` sends n messages over every key once it passes step 300.
Printed: how long the spray took, the run's exit, exactness against ``poscon simulate``, whether
summary.json's drop counts equal what was sent (``test_spray.check_counts``), and per process
VmRSS, RssAnon and RssShmem before and after the spray (MB) with the 5 MB bound. Figures measured
while other work shares the machine are marked "under load" by whoever quotes them.
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from poscon.shared.model.load import load_scenario  # noqa: E402
from poscon.shared.transport.options import RuntimeOptions  # noqa: E402
from poscon.shared.transport.zenoh_bus import open_bus  # noqa: E402
from tests import spray  # noqa: E402
from tests.test_runtime import assert_exact, summary  # noqa: E402
from tests.test_spray import SCENARIO, SHM_OFF, SHM_ON, WAIT, capture_earlier_run, check_counts, finish, start_run  # noqa: E402


def one(tmp: Path, n: int, rate: int, steps: int, shm: bool) -> bool:
    sc = load_scenario(SCENARIO)
    replays = capture_earlier_run(tmp, sc)
    run_id = "B" + uuid.uuid4().hex[:10]
    p, out = start_run(tmp, run_id, steps, rate, *(SHM_ON if shm else SHM_OFF))
    try:
        ep = spray.clock_endpoint(run_id, WAIT)
        with open_bus(RuntimeOptions(connect=(ep,), run_id=run_id)) as bus:
            spray.wait_present(bus, sc, run_id, WAIT)
            progress = spray.Progress(bus, sc, run_id)
            progress.wait(300, WAIT)
            pids = spray.run_pids(run_id)
            before = {w: spray.memory_kb(pid) for w, pid in pids.items()}
            tally = spray.spray(bus, spray.Context(sc, run_id, steps, random.Random(11), replays), n)
            k = progress.first
            progress.wait(k + rate // 2, WAIT)
            after = {w: spray.memory_kb(pid) for w, pid in pids.items()}
        rc, err = finish(p, run_id)
    finally:
        if p.poll() is None:
            p.kill()
    print(f"\n== shared memory {'on (Zenoh default)' if shm else 'off (poscon default)'}: {sum(tally.sent.values())} messages in "
          f"{tally.seconds:.2f} s ({sum(tally.sent.values()) / tally.seconds:,.0f}/s), spray ended at step {k}")
    ok = rc == 0
    print(f"exit {rc}" + ("" if ok else f": {err[-400:]}"))
    if ok:
        s = summary(out)
        try:
            assert_exact(out, sc)
            print("trajectory equals poscon simulate: yes")
        except AssertionError as e:
            ok = False
            print(f"trajectory equals poscon simulate: NO ({str(e)[:200]})")
        try:
            check_counts(s["dropped"]["by_agent"], tally)
            print("drop counts equal what was sent: yes ("
                  f"{sum(s['dropped']['total'].values())} counted for {sum(tally.sent.values())} sent)")
        except AssertionError as e:
            ok = False
            print(f"drop counts equal what was sent: NO {e}")
    print(f"{'process':12} {'VmRSS MB':>18} {'RssAnon MB':>18} {'RssShmem MB':>18}  growth <= 5 MB")
    for w in sorted(after):
        b, a = before[w], after[w]
        cells = [f"{b[f] / 1024:7.1f} -> {a[f] / 1024:7.1f}" for f in ("VmRSS", "RssAnon", "RssShmem")]
        grew = (a["VmRSS"] - b["VmRSS"]) / 1024
        ok &= grew <= 5
        print(f"{w:12} {cells[0]:>18} {cells[1]:>18} {cells[2]:>18}  {grew:+.1f} {'ok' if grew <= 5 else 'NO'}")
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-n", type=int, default=100_000)
    ap.add_argument("--rate", type=int, default=400, help="the run's steps per second (lock-step)")
    ap.add_argument("--steps", type=int, default=20_000, help="T: long enough to outlast the spray")
    ap.add_argument("--shm", choices=("on", "off", "both"), default="both")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-spray-") as d:
        results = [one(Path(d), a.n, a.rate, a.steps, shm) for shm in
                   {"on": (True,), "off": (False,), "both": (True, False)}[a.shm]]
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
