#!/usr/bin/env python3
"""The floor under ``bench_scale.py``: N processes exchanging states over zenoh-python with
next to no code of their own (a script, not a test).

    python tests/benchmarks/bench_zenoh_floor.py --ns 20,100 --steps 3000
    python tests/benchmarks/bench_zenoh_floor.py --ns 100 --work bare,laws --transport tcp
    python tests/benchmarks/bench_zenoh_floor.py --ns 100 --work bare --spawn exec,fork --reps 3

Each of N agent processes is a Zenoh client of one router (this script's own session, as the
clock is in ``poscon run --mode router``), hears agents i - 1 and i + 1 (a ring: 2 in-neighbours,
about what the generated scenarios have), and at each step publishes its state (msgpack) as soon as
both neighbours' states of the step are in, plus a 160-float block every 16 steps (a follower's
record rows at W = 64). No clock, no grants, no roll call, no checks: every step is as cheap as
Zenoh and Python make it. ``--work``:

- ``bare``: the state is a list of 3 floats; a step is a dict lookup, msgpack in and out, one put;
- ``laws``: the same, plus poscon's own update laws on a numpy record row (``laws.consensus_term``,
  ``follower_step``, with the block matrices of ``paper-repaired``'s
  largest follower, output feedback): about the numpy work of a real follower step, without its
  bookkeeping, codec checks or record rows. It is no bound: a real run's smaller generated
  followers were seen faster than this (N = 100: 45-48 against 39-42 steps/s); ``bare`` is.

Printed per run: steps/s between T/4 and 3T/4 (timed at the router, on agent 0's states), the
agents' CPU per agent-step and the router's CPU per step over the same steps
(``time.process_time`` of each process at T/4 and 3T/4). A real run (``bench_scale.py``) cannot
be faster than ``bare`` at the same N and with the same ``--spawn``: ``exec`` starts each agent
as its own interpreter, ``fork`` forks them all from one process that imported zenoh and msgpack
once (``poscon run --spawn fork``'s way), so that they share those pages. Every agent is killed
if the script fails or is interrupted (forked ones by their parent-death signal, when their
parent is).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time

SCENARIO = "paper-repaired"
"""Whose follower model and gains ``--work laws`` steps (its largest follower, output feedback)."""
RECORD_EVERY = 16
RECORD_FLOATS = 160


def _config(mode: str, **endpoints: list[str]) -> "object":
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("timestamping/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", "false")
    for section, eps in endpoints.items():
        c.insert_json5(f"{section}/endpoints", json.dumps(eps))
    return c


def agent(i: int, n: int, steps: int, endpoint: str, work: str, design_file: str) -> None:
    """One agent process: the ring step loop, driven by its subscriber callbacks."""
    import msgpack
    import zenoh

    nbrs = ((i - 1) % n, (i + 1) % n)
    s = zenoh.open(_config("client", connect=[endpoint]))
    block = zenoh.CongestionControl.BLOCK
    pub = s.declare_publisher(f"floor/obs/{i}", congestion_control=block)
    rec = s.declare_publisher(f"floor/rec/{i}", congestion_control=block)
    lock, done, go = threading.Lock(), threading.Event(), threading.Event()
    inbox: dict[int, dict[int, object]] = {}
    cpu: dict[int, float] = {}
    marks = (steps // 4, 3 * steps // 4)
    k = 0
    if work == "laws":
        import numpy as np

        from pathlib import Path

        from poscon.shared.model.gains import read_design
        from poscon.shared.model.load import load_scenario
        from poscon.shared.sim import laws

        sc = load_scenario(SCENARIO)
        design = read_design(Path(design_file), sc)  # computed once by the parent: no solver here
        f = max(sc.followers, key=lambda f: f.n)
        g = design.for_follower(f.id)
        fb = laws.FollowerBatch.stack([(f.A, f.B, f.C, g.K1, g.K2, g.K3)], True)
        A0, mu = np.ascontiguousarray(sc.leader.A), float(design.mu)
        row = np.full((1, fb.head + fb.EMIT.shape[1]), 0.5)  # the record row [w | x | eta | y | u]
        state = [row]
        wire = lambda: state[0][0, :fb.n0].tolist()  # noqa: E731
    else:
        state = [[0.5, 0.5, 0.5]]
        wire = lambda: state[0]  # noqa: E731

    def take_steps() -> None:
        nonlocal k
        while len(box := inbox.get(k, ())) == 2:
            del inbox[k]
            if work == "laws":
                row = state[0]
                wv = laws.consensus_term(row[:, :fb.n0], [np.array(box[j])[None] for j in nbrs])
                state[0] = laws.follower_step(fb, A0, mu, row, wv)
            k += 1
            if k in marks:
                cpu[k] = time.process_time()
            if k >= steps:
                done.set()
                return
            pub.put(msgpack.packb((k, wire())))
            if k % RECORD_EVERY == 0:
                rec.put(msgpack.packb((k, [0.0] * RECORD_FLOATS)))

    def on_state(j: int):
        def cb(sample: "zenoh.Sample") -> None:
            step, v = msgpack.unpackb(sample.payload.to_bytes())
            with lock:
                inbox.setdefault(step, {})[j] = v
                take_steps()
        return zenoh.handlers.Callback(cb, indirect=False)

    owned = [s.declare_subscriber(f"floor/obs/{j}", on_state(j)) for j in nbrs]
    owned.append(s.declare_subscriber("floor/go", zenoh.handlers.Callback(lambda _: go.set(), indirect=False)))
    owned += [pub, rec, s.liveliness().declare_token(f"floor/alive/{i}")]
    try:
        if go.wait(300):
            with lock:
                pub.put(msgpack.packb((0, wire())))
            done.wait(1800)
        # one write of one short line: atomic on a pipe that forked agents share
        os.write(1, (json.dumps({"cpu": [cpu.get(m, 0.0) for m in marks]}) + "\n").encode())
        time.sleep(0.5)  # our last states reach the neighbours before we leave
    finally:
        for o in reversed(owned):
            o.undeclare()
        s.close()


def fork_agents(n: int, steps: int, endpoint: str, work: str, design_file: str) -> None:
    """``--spawn fork``: import what the agents use once, then fork the n agents (as ``poscon run
    --spawn fork`` does with its fork server) and wait for them."""
    import gc

    import msgpack  # noqa: F401
    import zenoh  # noqa: F401

    if work == "laws":
        import numpy  # noqa: F401

        import poscon.shared.model.gains  # noqa: F401
        import poscon.shared.model.load  # noqa: F401
        import poscon.shared.sim.laws  # noqa: F401
    gc.collect()
    gc.freeze()
    pids = []
    for i in range(n):
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                import ctypes
                import signal

                ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: killed with its parent
                agent(i, n, steps, endpoint, work, design_file)
                code = 0
            finally:
                os._exit(code)
        pids.append(pid)
    for pid in pids:
        os.waitpid(pid, 0)


def one_run(n: int, steps: int, work: str, transport: str, folder: str, spawn: str = "exec") -> dict[str, float]:
    import zenoh

    if transport == "unix":
        endpoint = f"unixsock-stream/{folder}/router.sock"
    else:
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            endpoint = f"tcp/127.0.0.1:{probe.getsockname()[1]}"
    s = zenoh.open(_config("router", listen=[endpoint]))
    seen: set[str] = set()
    at: dict[int, float] = {}
    marks = (steps // 4, 3 * steps // 4)
    live = s.liveliness().declare_subscriber("floor/alive/*", lambda sm: seen.add(str(sm.key_expr)), history=True)

    def on0(sample: "zenoh.Sample") -> None:
        import msgpack

        step = msgpack.unpackb(sample.payload.to_bytes())[0]
        if step in marks:
            at[step] = time.monotonic()
            if step == marks[0]:
                at[-1] = time.process_time()
            else:
                at[-2] = time.process_time()

    sub0 = s.declare_subscriber("floor/obs/0", on0)
    procs: list[subprocess.Popen] = []
    try:
        design = os.path.join(folder, "design.json")
        if spawn == "fork":  # one process forks them all; each prints its line on the shared pipe
            procs = [subprocess.Popen([sys.executable, __file__, "--fork-agents", str(n), str(steps), endpoint, work,
                                       design], stdout=subprocess.PIPE, text=True)]
        else:
            procs = [subprocess.Popen([sys.executable, __file__, "--agent", str(i), str(n), str(steps), endpoint, work,
                                       design], stdout=subprocess.PIPE, text=True) for i in range(n)]
        end = time.monotonic() + 600
        while len(seen) < n:
            if time.monotonic() > end or any(p.poll() is not None for p in procs):
                raise SystemExit(f"only {len(seen)} of {n} agents came up")
            time.sleep(0.05)
        time.sleep(1.0)  # every subscriber known at the router before the first state
        s.put("floor/go", b"")
        said = [p.communicate(timeout=1800)[0] for p in procs]
        cpus = [json.loads(line)["cpu"] for out in said for line in out.splitlines()[-n:] if line.startswith("{")]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        sub0.undeclare()
        live.undeclare()
        s.close()
        if transport == "unix" and os.path.exists(f"{folder}/router.sock"):
            os.unlink(f"{folder}/router.sock")
    span = marks[1] - marks[0]
    return {"rate": span / (at[marks[1]] - at[marks[0]]),
            "agent_us": statistics.mean(b - a for a, b in cpus) / span * 1e6,
            "router_us": (at[-2] - at[-1]) / span * 1e6}


def main(argv: list[str] | None = None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--agent":
        i, n, steps, endpoint, work, design_file = sys.argv[2:8]
        agent(int(i), int(n), int(steps), endpoint, work, design_file)
        return 0
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--fork-agents":
        n, steps, endpoint, work, design_file = sys.argv[2:7]
        fork_agents(int(n), int(steps), endpoint, work, design_file)
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ns", default="20,100", help="comma-separated agent counts")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--work", default="bare,laws", help="comma-separated: bare, laws")
    ap.add_argument("--transport", choices=("unix", "tcp"), default="unix")
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--spawn", default="exec", help="comma-separated: exec (each agent its own interpreter), "
                    "fork (forked by one process that imported zenoh and msgpack once); interleaved")
    a = ap.parse_args(argv)
    print(f"# zenoh floor  transport={a.transport}  T={a.steps}  python {sys.version.split()[0]}  "
          f"load {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory(prefix="poscon-floor-") as folder:
        if "laws" in a.work.split(","):
            from pathlib import Path

            from poscon.shared.model.gains import write_design
            from poscon.shared.model.load import load_scenario
            from poscon.shared.theory.design import resolve_design

            write_design(resolve_design(load_scenario(SCENARIO)), Path(folder) / "design.json")
        for n in (int(v) for v in a.ns.split(",")):
            for work in a.work.split(","):
                for _ in range(a.reps):
                    for spawn in a.spawn.split(","):
                        r = one_run(n, a.steps, work, a.transport, folder, spawn)
                        print(f"N={n:<4} work={work:<5} spawn={spawn:<4} {r['rate']:7.0f} steps/s   agent CPU "
                              f"{r['agent_us']:5.0f} us per agent-step   router CPU {r['router_us']:6.0f} us per step",
                              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
