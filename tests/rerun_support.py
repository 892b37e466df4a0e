"""What the Rerun tests share: a real ``rerun --serve-grpc`` server, reading a recording back, and
the comparison of a recording with the trajectory it was fed.

Copied signals are compared bit for bit (Rerun stores ``Scalars`` as float64), and so are the
derived ones: the sink computes y0, e_i, ||w~_i|| and min x_i with ``record.derived``, the
functions the trajectory's own y0 and e_i come from.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from poscon.coordinator.viz.replay import record_rows
from poscon.coordinator.viz.sink import RerunSink
from poscon.shared.model.scenario import Scenario
from poscon.shared.record import derived
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.rows import Shapes
from poscon.shared.record.trajectory import Trajectory


def rerun_binary() -> str:
    """The rerun executable itself: ``venv/bin/rerun`` is a Python wrapper that runs it as a child,
    so killing the wrapper would leave the server running."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun")
    return str(exe if exe.exists() else Path(sys.executable).with_name("rerun"))


RERUN = rerun_binary()
SERVER_DEADLINE = 30.0
"""Seconds to wait for the server to come up or to have written what was streamed."""
QUICK = 0.25
"""Slowest acceptable log_block of one step (s): never a wait for an output; the margin is for a
loaded CI machine, where the GIL or the scheduler can hold any thread this long."""
QUICK_MEDIAN = 50e-6
"""Median log_block of one step (s): a few copies into a preallocated block."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def threading_wait(seconds: float) -> None:
    """A bounded pause inside a polling loop (the condition is re-checked after it)."""
    threading.Event().wait(seconds)


def wait_port(port: int, proc: subprocess.Popen, deadline: float) -> None:
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"rerun server exited with {proc.returncode}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            threading_wait(0.02)
    raise TimeoutError(f"rerun server not listening on {port}")


@contextlib.contextmanager
def rerun_server(tmp_path: Path, port: int | None = None) -> Iterator[tuple[str, Path, subprocess.Popen]]:
    """``rerun --serve-grpc --port P --save FILE`` on a free port; killed and reaped on exit."""
    port = free_port() if port is None else port
    out = tmp_path / f"server-{port}.rrd"
    err = open(tmp_path / f"server-{port}.log", "wb")
    proc = subprocess.Popen([RERUN, "--serve-grpc", "--port", str(port), "--save", str(out)],
                            stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        wait_port(port, proc, time.monotonic() + SERVER_DEADLINE)
        yield f"rerun+http://127.0.0.1:{port}/proxy", out, proc
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # its own session: nothing else is in the group
        proc.wait(timeout=10)
        err.close()


def chunks_of(path: Path) -> list[Any]:
    """Every chunk of a recording; works on a file without footer (a server's --save output)."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return list(RrdReader(str(path)).stream().to_chunks())


def read_recording(path: Path) -> dict[str, dict[str, list[tuple[int, Any]]]]:
    """{entity: {component: [(step, value), ...] sorted by step}} of the non-static data."""
    out: dict[str, dict[str, list[tuple[int, Any]]]] = defaultdict(lambda: defaultdict(list))
    for c in chunks_of(path):
        if c.is_static or "step" not in c.timeline_names:
            continue
        rb = c.to_record_batch()
        steps = rb.column("step").to_pylist()
        for name in rb.schema.names:
            if ":" not in name:
                continue
            for s, v in zip(steps, rb.column(name).to_pylist()):
                out[c.entity_path][name].append((s, v))
    for comps in out.values():
        for rows in comps.values():
            rows.sort(key=lambda r: r[0])
    return out


def static_entities(path: Path) -> set[str]:
    return {c.entity_path for c in chunks_of(path) if c.is_static}


def scalars(rec: dict, entity: str) -> tuple[np.ndarray, np.ndarray]:
    rows = rec[f"/{entity}"]["Scalars:scalars"]
    return np.array([s for s, _ in rows]), np.array([v for _, v in rows], dtype=np.float64)


def wait_for_rows(path: Path, entity: str, rows: int, deadline: float) -> dict:
    """Poll the server's file until ``entity`` has ``rows`` rows (or the deadline passes)."""
    rec: dict = {}
    while time.monotonic() < deadline:
        if path.exists():
            try:
                rec = read_recording(path)
            except Exception:  # a chunk half written: read again
                rec = {}
            if len(rec.get(f"/{entity}", {}).get("Scalars:scalars", [])) >= rows:
                return rec
        threading_wait(0.1)
    raise TimeoutError(f"{path}: {entity} did not reach {rows} rows")


def verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)


def feed(sink: RerunSink, traj: Trajectory, sc: Scenario, start: int = 0, stop: int | None = None,
         batch: int = 1) -> list[float]:
    """log_block steps start..stop-1 of traj, ``batch`` steps per call (as a recorder does), with
    the scenario's row layout and the fault record of each call's steps; returns each call's
    duration in seconds."""
    rec = record_rows(traj, Shapes.of(sc))
    stop = len(rec.sigma) if stop is None else stop
    times = []
    for a in range(start, stop, batch):
        b = min(stop, a + batch)
        rows = {fid: r[a:b] for fid, r in rec.rows.items()}
        faults = None if rec.faults is None else rec.faults.block(a, b)
        t = time.perf_counter()
        sink.log_block(a, rec.sigma[a:b], rec.x0[a:b], rows, faults)
        times.append(time.perf_counter() - t)
    return times


def absent_rows(traj: Trajectory) -> dict[int, np.ndarray]:
    """follower id -> (T+1,) bool: the steps the sink does not log for it, those of its absences
    [start, stop) in the fault record, and step T too if it never came back."""
    T = traj.steps
    out: dict[int, np.ndarray] = {}
    if traj.faults is None:
        return out
    for i, start, stop in np.asarray(traj.faults["fault_absent"]).tolist():
        m = out.setdefault(i, np.zeros(T + 1, dtype=bool))
        m[start:stop] = True
        if stop == T:
            m[T] = True
    return out


def assert_matches(rec: dict, sc: Scenario, traj: Trajectory) -> None:
    """Every step of every follower in the recording, equal to the trajectory's arrays (an absent
    follower's steps not logged at all), and the graph rows of ``assert_graph``."""
    T = traj.steps
    ks = np.arange(T + 1)
    absent = absent_rows(traj)
    for name, arr in (("leader/x0", traj.x0), ("leader/y0", traj.y0.reshape(T + 1, -1))):
        s, v = scalars(rec, name)
        np.testing.assert_array_equal(s, ks)
        np.testing.assert_array_equal(v, arr, err_msg=name)
    for fid, f in traj.followers.items():
        b = f"followers/{fid}"
        shown = ~absent.get(fid, np.zeros(T + 1, dtype=bool))
        for comp, arr in (("x", f.x), ("w", f.w), ("y", f.y.reshape(T + 1, -1)), ("e", f.e.reshape(T + 1, -1)),
                          ("eta", f.eta), ("u", f.u.reshape(T, -1))):
            if arr is None:
                assert f"/{b}/{comp}" not in rec
                continue
            s, v = scalars(rec, f"{b}/{comp}")
            at = shown[: len(arr)]
            np.testing.assert_array_equal(s, ks[: len(arr)][at], err_msg=f"{b}/{comp} steps")
            np.testing.assert_array_equal(v, arr[at], err_msg=f"{b}/{comp} values")
        s, v = scalars(rec, f"{b}/observer_error")
        np.testing.assert_array_equal(s, ks[shown])
        np.testing.assert_array_equal(v[:, 0], derived.observer_error(traj.x0, f.w)[shown])
        s, v = scalars(rec, f"{b}/min_x")
        np.testing.assert_array_equal(s, ks[shown])
        np.testing.assert_array_equal(v[:, 0], f.x.min(axis=1)[shown])
        # negative-entry markers exactly where some entry of x, w or eta is below -POSITIVITY_TOL
        parts = [f.x, f.w] + ([f.eta] if f.eta is not None else [])
        lows = np.concatenate(parts, axis=1).min(axis=1)
        want = np.flatnonzero((lows < -POSITIVITY_TOL) & shown)
        got = scalars(rec, f"{b}/negative") if f"/{b}/negative" in rec else (np.array([], int), np.zeros((0, 1)))
        np.testing.assert_array_equal(got[0], want)
        np.testing.assert_array_equal(got[1].reshape(-1), lows[want])
    assert_graph(rec, sc, traj)


def expected_arcs(sc: Scenario, p: int) -> set[tuple[str, str]]:
    g = sc.graphs[p]
    return {(str(a), str(b)) for a, b in g.arcs} | {("0", str(i)) for i in g.leader}


def edge_rows(rec: dict, entity: str = "/graph") -> dict[int, set[tuple[str, str]]]:
    return {s: {(e["first"], e["second"]) if isinstance(e, dict) else tuple(e) for e in v}
            for s, v in rec[entity]["GraphEdges:edges"]}


def node_rows(rec: dict) -> dict[int, tuple[set[str], set[tuple[str, str]], set[str]]]:
    """The graph's nodes by step: (the agents' node ids, the arcs marked unused, from their
    marks' node ids "j→i", the followers marked absent, from their labels "i absent")."""
    labels = dict(rec["/graph"]["GraphNodes:labels"])
    out = {}
    for s, ids in rec["/graph"]["GraphNodes:node_ids"]:
        arcs = {tuple(n.split("→")) for n in ids if "→" in n}
        gone = {lab.split()[0] for lab in labels[s] if lab.endswith(" absent")}
        out[s] = ({n for n in ids if "→" not in n}, arcs, gone)
    return out


def overlay_rows(rec: dict) -> dict[int, tuple[set[tuple[str, str]], set[str]]]:
    """What the graph marks by step: (the arcs marked unused, the followers marked absent)."""
    return {s: (arcs, gone) for s, (_, arcs, gone) in node_rows(rec).items()}


def expected_graph(sc: Scenario, traj: Trajectory) -> dict[int, tuple[set, set, set]]:
    """The graph rows a recording of traj must hold: step -> (arcs drawn, arcs marked unused,
    followers marked absent), at step 0 and wherever sigma, the links not used (the fault
    record's effective graph) or the absent followers change."""
    from poscon.shared.model.fault_realization import realization_from_arrays

    sig = np.asarray(traj.sigma)
    real = None if traj.faults is None else realization_from_arrays(traj.faults, sc, sig)
    rows: dict[int, tuple[set, set, set]] = {}
    last = None
    for k in range(len(sig)):
        unused = set() if real is None else {(str(j), str(i)) for j, i in real.dropped(k).tolist()}
        gone = set() if real is None else {str(i) for i in real.absent_at(k).tolist()}
        key = (int(sig[k]), frozenset(unused), frozenset(gone))
        if key != last:
            marked = {a for a in unused if not set(a) & gone}
            rows[k] = (expected_arcs(sc, int(sig[k])) - unused, marked, gone)
            last = key
    return rows


def assert_graph(rec: dict, sc: Scenario, traj: Trajectory) -> None:
    """Graph rows exactly where sigma or the effective graph changes, holding the arcs in use and
    the nodes: every agent, a mark per unused arc (those of absent followers aside) and the
    absent followers, nothing marked where nothing is unused."""
    want = expected_graph(sc, traj)
    assert [s for s, _ in rec["/graph"]["GraphEdges:edges"]] == list(want)
    for s, got in edge_rows(rec).items():
        assert got == want[s][0], f"step {s}"
    nodes = node_rows(rec)
    assert list(nodes) == list(want)
    agents = {"0", *map(str, sc.ids)}
    for s, (ids, arcs, gone) in nodes.items():
        assert ids == agents and (arcs, gone) == want[s][1:], f"graph nodes at step {s}"


def assert_live_and_saved_match(live: dict, out: Path, sc: Scenario, traj: Trajectory) -> None:
    """What the live server received and the run's own run.rrd (verified) both equal the record."""
    assert_matches(live, sc, traj)
    v = verify(out / "run.rrd")
    assert v.returncode == 0, v.stdout + v.stderr
    assert_matches(read_recording(out / "run.rrd"), sc, traj)
