"""coordinator/rerun_sink.py against a real Rerun gRPC server (``rerun --serve-grpc --save FILE``).

What a recording holds is read back with ``rerun.chunk.RrdReader`` and compared with the
trajectory it was fed: copied signals bit for bit (Rerun stores ``Scalars`` as float64), derived
ones (e_i, ||w~_i||) to ``DERIVED_RTOL``; graph rows exactly at the switching steps.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from poscon.coordinator.viz.sink import (LIVE_CLOSE_TIMEOUT, RerunOptions, RerunSink, add_rerun_args,
                                           options_from_args, rerun_argv)
from poscon.shared.errors import ScenarioError
from poscon.shared.record.trajectory import POSITIVITY_TOL, Trajectory
from poscon.shared.model.scenario import Scenario

from .conftest import hand_design

pytest.importorskip("rerun")



def rerun_binary() -> str:
    """The rerun executable itself: ``venv/bin/rerun`` is a Python wrapper that runs it as a child,
    so killing the wrapper would leave the server running."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun")
    return str(exe if exe.exists() else Path(sys.executable).with_name("rerun"))


RERUN = rerun_binary()
DERIVED_RTOL = 1e-12
"""y0 = C0 x0, e_i = y_i - y0 and ||x0 - w_i|| recomputed by the sink (with einsum) may differ
from the trajectory's (BLAS matmul) in the last bits of the sums, never more."""
SERVER_DEADLINE = 30.0
"""Seconds to wait for the server to come up or to have written what was streamed."""
QUICK = 0.25
"""Slowest acceptable log_step (s): never a wait for an output; the margin is for a loaded CI
machine, where the GIL or the scheduler can hold any thread this long. Typical: 5 us."""
QUICK_MEDIAN = 50e-6
"""Median log_step (s): the paper example measures ~5 us."""
"""Seconds to wait for the server to come up or to have written what was streamed."""


# ----------------------------------------------------------------------------------------------
# Helpers (test_replay.py uses them too)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def threading_wait(seconds: float) -> None:
    """A bounded pause inside a polling loop (the condition is re-checked after it)."""
    import threading

    threading.Event().wait(seconds)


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


def read_recording(path: Path) -> dict[str, dict[str, list[tuple[int, Any]]]]:
    """{entity: {component: [(step, value), ...] sorted by step}} of the non-static data.

    Works on a file without footer (a server's --save output) as well.
    """
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list[tuple[int, Any]]]] = defaultdict(lambda: defaultdict(list))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = RrdReader(str(path)).stream().to_chunks()
    for c in chunks:
        if c.is_static or "step" not in c.timeline_names:
            continue
        rb = c.to_record_batch()
        steps = rb.column("step").to_pylist()
        for name in rb.schema.names:
            if ":" not in name:
                continue
            vals = rb.column(name).to_pylist()
            for s, v in zip(steps, vals):
                out[c.entity_path][name].append((s, v))
    for comps in out.values():
        for rows in comps.values():
            rows.sort(key=lambda r: r[0])
    return out


def static_entities(path: Path) -> set[str]:
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {c.entity_path for c in RrdReader(str(path)).stream().to_chunks() if c.is_static}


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


def feed(sink: RerunSink, traj: Trajectory, start: int = 0, stop: int | None = None) -> list[float]:
    """Call log_step for steps start..stop-1 of traj; returns each call's duration in seconds."""
    from poscon.coordinator.viz.replay import step_inputs

    inputs = step_inputs(traj)[start:stop]
    times = []
    for k, sigma, x0, d in inputs:
        t = time.perf_counter()
        sink.log_step(k, sigma, x0, d)
        times.append(time.perf_counter() - t)
    return times


def assert_matches(rec: dict, sc: Scenario, traj: Trajectory) -> None:
    """Every step of every follower in the recording, equal to the trajectory's arrays."""
    T = traj.steps
    ks = np.arange(T + 1)
    for name, arr in (("leader/x0", traj.x0), ("leader/y0", traj.y0.reshape(T + 1, -1))):
        s, v = scalars(rec, name)
        np.testing.assert_array_equal(s, ks)
        np.testing.assert_allclose(v, arr, rtol=DERIVED_RTOL, atol=0)
    for fid, f in traj.followers.items():
        b = f"followers/{fid}"
        for comp, arr in (("x", f.x), ("w", f.w), ("y", f.y.reshape(T + 1, -1)),
                          ("eta", f.eta), ("u", f.u.reshape(T, -1))):
            if arr is None:
                assert f"/{b}/{comp}" not in rec
                continue
            s, v = scalars(rec, f"{b}/{comp}")
            np.testing.assert_array_equal(s, ks[: len(arr)], err_msg=f"{b}/{comp} steps")
            np.testing.assert_array_equal(v, arr, err_msg=f"{b}/{comp} values")
        s, v = scalars(rec, f"{b}/e")
        np.testing.assert_array_equal(s, ks)
        np.testing.assert_allclose(v, f.e.reshape(T + 1, -1), rtol=DERIVED_RTOL, atol=1e-15)
        s, v = scalars(rec, f"{b}/observer_error")
        np.testing.assert_allclose(v[:, 0], np.linalg.norm(traj.x0 - f.w, axis=1), rtol=DERIVED_RTOL)
        s, v = scalars(rec, f"{b}/min_x")
        np.testing.assert_array_equal(v[:, 0], f.x.min(axis=1))
        # negative-entry markers exactly where some entry of x, w or eta is below -POSITIVITY_TOL
        parts = [f.x, f.w] + ([f.eta] if f.eta is not None else [])
        lows = np.concatenate(parts, axis=1).min(axis=1)
        want = np.flatnonzero(lows < -POSITIVITY_TOL)
        got = scalars(rec, f"{b}/negative") if f"/{b}/negative" in rec else (np.array([], int), np.zeros((0, 1)))
        np.testing.assert_array_equal(got[0], want)
        np.testing.assert_array_equal(got[1].reshape(-1), lows[want])
    assert_graph(rec, sc, traj)


def expected_arcs(sc: Scenario, p: int) -> set[tuple[str, str]]:
    g = sc.graphs[p]
    return {(str(a), str(b)) for a, b in g.arcs} | {("0", str(i)) for i in g.leader}


def assert_graph(rec: dict, sc: Scenario, traj: Trajectory) -> None:
    """Graph rows exactly at the steps where sigma changes, holding the arcs of that graph."""
    sig = np.asarray(traj.sigma)
    switch = [0] + [k for k in range(1, len(sig)) if sig[k] != sig[k - 1]]
    rows = rec["/graph"]["GraphEdges:edges"]
    assert [s for s, _ in rows] == switch
    for s, edges in rows:
        got = {(e["first"], e["second"]) if isinstance(e, dict) else tuple(e) for e in edges}
        assert got == expected_arcs(sc, int(sig[s])), f"step {s}"


@pytest.fixture(scope="module")
def run(paper: Scenario) -> tuple[Scenario, Any, Trajectory]:
    from poscon.shared.sim.simulator import simulate

    design = hand_design(paper, 0.3)
    return paper, design, simulate(paper, design)


# ----------------------------------------------------------------------------------------------
# Live stream into a real server


def test_live_stream_and_saved_file_hold_every_step(run, tmp_path):
    sc, design, traj = run
    T = traj.steps
    with rerun_server(tmp_path) as (url, server_file, _):
        opts = RerunOptions(modes=("connect", "save"), url=url, save_path=tmp_path / "run.rrd")
        sink = RerunSink(opts, sc, design, {"run_id": "test-live", "checks": {"lemma1": "ok"}})
        times = feed(sink, traj)
        sink.close()
        assert sink.stats()["channels"]["connect"]["failed"] is None
        live = wait_for_rows(server_file, "followers/5/observer_error", T + 1,
                             time.monotonic() + SERVER_DEADLINE)
    assert_matches(live, sc, traj)
    v = verify(tmp_path / "run.rrd")
    assert v.returncode == 0, v.stdout + v.stderr
    saved = read_recording(tmp_path / "run.rrd")
    assert_matches(saved, sc, traj)
    assert {"/run/info", "/graph", "/followers/2/negative"} <= static_entities(tmp_path / "run.rrd")
    from rerun.chunk import RrdReader

    assert len(RrdReader(str(tmp_path / "run.rrd")).blueprints()) == 1
    assert float(np.median(times)) < QUICK_MEDIAN, f"median log_step {np.median(times) * 1e6:.1f} us"


def test_killed_server_does_not_disturb_the_caller(run, tmp_path):
    sc, design, _ = run
    from poscon.shared.sim.simulator import simulate

    traj = simulate(sc, design, steps=3000)
    half = 1500
    with rerun_server(tmp_path) as (url, server_file, proc):
        opts = RerunOptions(modes=("connect", "save"), url=url, save_path=tmp_path / "run.rrd")
        sink = RerunSink(opts, sc, design, {})
        feed(sink, traj, 0, half)
        # the stream is live: the server has written some of it
        wait_for_rows(server_file, "leader/x0", 1, time.monotonic() + SERVER_DEADLINE)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        times = feed(sink, traj, half)
        t = time.monotonic()
        sink.close()
        closing = time.monotonic() - t
    assert max(times) < QUICK, f"slowest log_step after the kill: {max(times) * 1e3:.1f} ms"
    assert float(np.median(times)) < QUICK_MEDIAN
    assert closing < LIVE_CLOSE_TIMEOUT + 5
    # the file channel did not notice
    assert verify(tmp_path / "run.rrd").returncode == 0
    assert_matches(read_recording(tmp_path / "run.rrd"), sc, traj)


def test_absent_viewer_costs_nothing_but_a_warning(run, tmp_path, caplog):
    sc, design, traj = run
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    with caplog.at_level(logging.WARNING, logger="poscon.rerun"):
        sink = RerunSink(RerunOptions(modes=("connect", "save"), url=url, save_path=tmp_path / "run.rrd"),
                         sc, design, {})
        times = feed(sink, traj)
        t = time.monotonic()
        sink.close()
        closing = time.monotonic() - t
    assert max(times) < QUICK and closing < 2.0
    assert sum("no Rerun viewer is listening" in r.getMessage() for r in caplog.records) == 1
    st = sink.stats()["channels"]
    assert st["connect"]["unsent_steps"] == traj.steps + 1 and st["connect"]["failed"] is None
    assert_matches(read_recording(tmp_path / "run.rrd"), sc, traj)


def test_absent_viewer_does_not_hold_the_process_at_exit(tmp_path):
    """rerun keeps a never-connected gRPC sink trying for 5 s at interpreter exit; the sink never
    opens one while nobody listens, so a run without its viewer ends at once."""
    code = (
        "import sys, time\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from tests.conftest import hand_design\n"
        "from tests.test_rerun_sink import feed\n"
        "from poscon.coordinator.viz.sink import RerunOptions, RerunSink\n"
        "from poscon.shared.model.scenario import load_scenario\n"
        "from poscon.shared.sim.simulator import simulate\n"
        "sc = load_scenario('paper'); d = hand_design(sc, 0.3)\n"
        "s = RerunSink(RerunOptions(modes=('connect', 'save'), url=sys.argv[2], save_path=sys.argv[3]), sc, d, {})\n"
        "assert s.ready(30)\n"
        "feed(s, simulate(sc, d)); s.close()\n"
        "print(time.monotonic(), flush=True)\n"
    )
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    root = str(Path(__file__).resolve().parents[1])
    p = subprocess.Popen([sys.executable, "-c", code, root, url, str(tmp_path / "run.rrd")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = p.communicate(timeout=60)
    exited = time.monotonic()
    assert p.returncode == 0, err
    assert exited - float(out.split()[-1]) < 2.0, "the process lingered after close()"


def test_viewer_started_mid_run_gets_the_rest(run, tmp_path, monkeypatch):
    from poscon.coordinator.viz import sink as rerun_sink

    monkeypatch.setattr(rerun_sink, "ATTACH_PROBE_INTERVAL", 0.0)  # probe at every block
    sc, design, traj = run
    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    sink = RerunSink(RerunOptions(modes=("connect",), url=url, block_steps=10), sc, design, {})
    feed(sink, traj, 0, 100)
    deadline = time.monotonic() + SERVER_DEADLINE
    while sink.stats()["channels"]["connect"]["unsent_steps"] < 100 and time.monotonic() < deadline:
        threading_wait(0.02)
    assert sink.stats()["channels"]["connect"]["unsent_steps"] == 100
    with rerun_server(tmp_path, port=port) as (_, server_file, _):
        feed(sink, traj, 100)
        sink.close()
        live = wait_for_rows(server_file, "followers/1/x", traj.steps + 1 - 100, time.monotonic() + SERVER_DEADLINE)
    s, v = scalars(live, "followers/1/x")
    np.testing.assert_array_equal(s, np.arange(100, traj.steps + 1))
    np.testing.assert_array_equal(v, traj.followers[1].x[100:])
    assert [k for k, _ in live["/graph"]["GraphEdges:edges"]][0] == 100  # the graph at once


# ----------------------------------------------------------------------------------------------
# Without a server: file only


def test_dropped_links_are_drawn_apart_and_restored(run, tmp_path):
    sc, design, traj = run
    sink = RerunSink(RerunOptions(modes=("save",), save_path=tmp_path / "run.rrd"), sc, design, {})
    inputs = __import__("poscon.coordinator.viz.replay", fromlist=["step_inputs"]).step_inputs(traj)
    for k, sigma, x0, d in inputs:
        if k == 25:
            sink.mark_link(25, 2, 3, "dropped")
        if k == 30:
            sink.mark_link(30, 2, 3, "ok")
        sink.log_step(k, sigma, x0, d)
    sink.mark_link(31, 1, 2, "bogus")  # ignored with a warning, never raised
    sink.close()
    rec = read_recording(tmp_path / "run.rrd")
    edges = {s: {(e["first"], e["second"]) for e in v} for s, v in rec["/graph"]["GraphEdges:edges"]}
    p = int(traj.sigma[25])
    assert ("2", "3") in expected_arcs(sc, p)
    assert edges[25] == expected_arcs(sc, p) - {("2", "3")}
    assert edges[30] == expected_arcs(sc, p)
    dropped = {s: {(e["first"], e["second"]) for e in v} for s, v in rec["/graph/dropped"]["GraphEdges:edges"]}
    assert dropped[25] == {("2", "3")} and dropped[30] == set()
    texts = [t[0] for _, t in rec["/events"]["TextLog:text"]]
    assert any("link 2 → 3 dropped" in t for t in texts) and any("link 2 → 3 ok" in t for t in texts)


def test_negative_entries_become_events_and_markers(run, tmp_path):
    sc, design, traj = run
    f3 = traj.followers[3]
    x = f3.x.copy()
    x[7, 1] = -0.5
    followers = dict(traj.followers)
    followers[3] = type(f3)(x=x, w=f3.w, y=f3.y, e=f3.e, u=f3.u, eta=f3.eta)
    bad = Trajectory(k=traj.k, sigma=traj.sigma, x0=traj.x0, y0=traj.y0, followers=followers,
                     graph_names=traj.graph_names, controller=traj.controller)
    sink = RerunSink(RerunOptions(modes=("save",), save_path=tmp_path / "run.rrd"), sc, design, {})
    feed(sink, bad)
    sink.close()
    rec = read_recording(tmp_path / "run.rrd")
    assert_matches(rec, sc, bad)  # markers exactly at the negative steps, this one included
    s, v = scalars(rec, "followers/3/negative")
    assert 7 in s.tolist() and v[s.tolist().index(7), 0] <= -0.5
    lines = {s: t[0] for s, t in rec["/events"]["TextLog:text"]}
    levels = {s: t[0] for s, t in rec["/events"]["TextLog:level"]}
    assert "follower 3" in lines[7] and "x3[2] = -5.000e-01" in lines[7] and levels[7] == "WARN"


def test_run_info_holds_the_metadata(run, tmp_path):
    from rerun.chunk import RrdReader

    sc, design, traj = run
    report = {"ok": False, "checks": [
        {"id": "gains.closed_loop_nonnegative", "agent": 3, "graph": None, "passed": False, "value": -0.4,
         "detail": "min entry of A + B K1 = -0.4"},
        {"id": "graph.leader_reachable", "agent": None, "graph": "G1", "passed": True, "value": None, "detail": ""}]}
    sink = RerunSink(RerunOptions(modes=("save",), save_path=tmp_path / "run.rrd"), sc, design,
                     {"run_id": "r-1", "checks": report})
    feed(sink, traj, 0, 3)
    sink.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = [c for c in RrdReader(str(tmp_path / "run.rrd")).stream().to_chunks()
                  if c.entity_path == "/run/info" and c.is_static]
    text = chunks[0].to_record_batch().column("TextDocument:text").to_pylist()[0][0]
    assert "# paper" in text and "N = 5" in text and "mu = 0.3" in text and "run_id: r-1" in text
    assert "checks: FAILED, 1 of 2 passed" in text
    assert "gains.closed_loop_nonnegative follower 3 (value -0.4): min entry of A + B K1 = -0.4" in text


def test_bad_steps_are_counted_not_raised(run, tmp_path):
    sc, design, traj = run
    sink = RerunSink(RerunOptions(modes=("save",), save_path=tmp_path / "run.rrd"), sc, design, {})
    sink.log_step(0, 0, np.zeros(7), {})  # wrong leader size, no followers
    sink.log_step(1, 0, traj.x0[1], {1: {"x": [1.0]}})
    sink.close()
    sink.close()  # idempotent
    sink.log_step(2, 0, traj.x0[2], {})  # after close: ignored
    assert sink.stats()["bad_steps"] == 2
    assert verify(tmp_path / "run.rrd").returncode == 0


def test_a_slow_output_drops_and_counts_never_blocks(run, tmp_path, monkeypatch):
    """An output that cannot keep up (here: 50 ms per block) loses blocks, counted; the caller
    does not wait for it."""
    from poscon.coordinator.viz import sink as rerun_sink

    sc, design, traj = run
    real = rerun_sink._Channel._send_block

    def slow(self, rec, b):
        threading_wait(0.05)
        real(self, rec, b)

    monkeypatch.setattr(rerun_sink._Channel, "_send_block", slow)
    opts = RerunOptions(modes=("save",), save_path=tmp_path / "run.rrd", block_steps=1, max_pending=4)
    sink = RerunSink(opts, sc, design, {})
    times = feed(sink, traj)
    sink.close()
    st = sink.stats()["channels"]["save"]
    assert st["dropped_steps"] > 0 and st["sent_steps"] + st["dropped_steps"] == traj.steps + 1
    assert max(times) < QUICK
    assert verify(tmp_path / "run.rrd").returncode == 0


def test_a_bad_graph_index_costs_only_its_graph_row(run, tmp_path, caplog):
    sc, design, traj = run
    from poscon.coordinator.viz.replay import step_inputs

    sink = RerunSink(RerunOptions(modes=("save",), save_path=tmp_path / "run.rrd", block_steps=50), sc, design, {})
    with caplog.at_level(logging.WARNING, logger="poscon.rerun"):
        for k, sigma, x0, d in step_inputs(traj):
            sink.log_step(k, 7 if k == 60 else sigma, x0, d)
        sink.close()
    assert sink.stats()["channels"]["save"] == {"sent_steps": traj.steps + 1, "dropped_steps": 0, "failed_steps": 0,
                                                 "unsent_steps": 0, "failed": None, "lost": None}
    rec = read_recording(tmp_path / "run.rrd")
    assert len(rec["/followers/1/x"]["Scalars:scalars"]) == traj.steps + 1
    assert 60 not in [s for s, _ in rec["/graph"]["GraphEdges:edges"]]
    assert any("graph index 7 at step 60" in r.getMessage() for r in caplog.records)


def test_unwritable_save_path_disables_that_channel_only(run, tmp_path, caplog):
    sc, design, traj = run
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with caplog.at_level(logging.WARNING, logger="poscon.rerun"):
        sink = RerunSink(RerunOptions(modes=("save",), save_path=blocker / "run.rrd"), sc, design, {})
        times = feed(sink, traj)
        sink.close()
    assert max(times) < QUICK
    assert sink.stats()["channels"]["save"]["failed"]
    assert any("save" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("block", [1, 19, 20, 21, 2048])
def test_block_boundaries_do_not_change_the_recording(run, tmp_path, block):
    """However the steps are cut into blocks (a switch on a boundary, one step per block), the
    recording is the same: every row, and graph rows only where sigma changes."""
    sc, design, traj = run
    opts = RerunOptions(modes=("save",), save_path=tmp_path / "run.rrd", block_steps=block, max_pending=1000)
    sink = RerunSink(opts, sc, design, {})
    feed(sink, traj)
    sink.close()
    assert_matches(read_recording(tmp_path / "run.rrd"), sc, traj)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sigma=st.lists(st.integers(0, 1), min_size=1, max_size=60), block=st.integers(1, 16))
def test_graph_rows_exactly_at_switches(run, tmp_path, sigma, block):
    sc, design, traj = run
    T = len(sigma)
    cut = Trajectory(k=traj.k[: T + 1], sigma=np.array(sigma), x0=traj.x0[: T + 1], y0=traj.y0[: T + 1],
                     followers={i: type(f)(x=f.x[: T + 1], w=f.w[: T + 1], y=f.y[: T + 1], e=f.e[: T + 1],
                                           u=f.u[:T], eta=f.eta[: T + 1]) for i, f in traj.followers.items()},
                     graph_names=traj.graph_names, controller=traj.controller)
    path = tmp_path / f"g-{T}-{block}-{abs(hash(tuple(sigma)))}.rrd"
    sink = RerunSink(RerunOptions(modes=("save",), save_path=path, block_steps=block, max_pending=1000),
                     sc, design, {})
    feed(sink, cut)
    sink.close()
    assert_graph(read_recording(path), sc, cut)


def test_serve_web_hosts_the_viewer_and_the_data(run):
    import urllib.request

    sc, design, traj = run
    web, grpc = free_port(), free_port()
    sink = RerunSink(RerunOptions(modes=("serve-web",), web_port=web, grpc_port=grpc), sc, design, {})
    assert sink.ready(SERVER_DEADLINE)
    feed(sink, traj)
    sink.close()
    assert sink.stats()["channels"]["serve-web"]["failed"] is None
    assert f":{web}/?url=rerun%2Bhttp%3A%2F%2F" in sink.web_url and f"%3A{grpc}%2Fproxy" in sink.web_url
    page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read().decode()
    assert "<html" in page.lower()
    socket.create_connection(("127.0.0.1", grpc), timeout=2).close()  # still serving after close


def test_spawn_without_a_display_says_so(run, monkeypatch, caplog):
    sc, design, traj = run
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux-only")
    with caplog.at_level(logging.WARNING, logger="poscon.rerun"):
        sink = RerunSink(RerunOptions(modes=("spawn",), spawn_port=free_port()), sc, design, {})
        assert sink.ready(SERVER_DEADLINE)
        feed(sink, traj)
        sink.close()
    assert "no display" in sink.stats()["channels"]["spawn"]["failed"]
    assert any("serve-web" in r.getMessage() for r in caplog.records)


# ----------------------------------------------------------------------------------------------
# Options and imports


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    p.add_argument("scenario", nargs="?")
    add_rerun_args(p)
    return p.parse_args(argv)


def test_options_from_flags(tmp_path):
    o = options_from_args(parse(["paper"]), tmp_path)
    assert o.modes == ("save",) and o.save_path == tmp_path / "run.rrd" and o.enabled
    o = options_from_args(parse(["paper", "--rerun", "connect", "rerun+http://127.0.0.1:5/proxy",
                                 "--rerun", "save"]), tmp_path)
    assert o.modes == ("connect", "save") and o.url == "rerun+http://127.0.0.1:5/proxy"
    o = options_from_args(parse(["--rerun", "connect"]), None)
    assert o.modes == ("connect",) and o.url == "rerun+http://127.0.0.1:9876/proxy" and o.save_path is None
    o = options_from_args(parse(["--rerun-url", "rerun+http://h:1/proxy"]), tmp_path)
    assert o.modes == ("save", "connect") and o.url == "rerun+http://h:1/proxy"
    assert not options_from_args(parse(["--rerun", "off"]), tmp_path).enabled
    with pytest.raises(ScenarioError, match="off"):
        options_from_args(parse(["--rerun", "off", "--rerun", "save"]), tmp_path)
    with pytest.raises(ScenarioError, match="run directory"):
        options_from_args(parse(["--rerun", "save"]), None)
    with pytest.raises(SystemExit):
        parse(["--rerun", "connect", "paper"])  # a positional swallowed: a clear usage error
    with pytest.raises(SystemExit):
        parse(["--rerun", "bogus"])
    with pytest.raises(ScenarioError, match="rerun-url"):
        RerunOptions(modes=("connect",), url="http://x:1/")
    with pytest.raises(ScenarioError, match="twice"):
        RerunOptions(modes=("save", "save"), save_path=tmp_path / "a.rrd")
    with pytest.raises(TypeError):
        RerunOptions(("save",))  # keyword-only


@pytest.mark.parametrize("argv", [[], ["--rerun", "off"], ["--rerun", "connect", "rerun+http://h:1/proxy", "--rerun", "save"],
                                  ["--rerun", "serve-web", "--rerun-web-port", "8000", "--rerun-grpc-port", "8001"],
                                  ["--rerun-url", "rerun+http://h:2/proxy"]])
def test_flags_pass_on_unchanged(argv, tmp_path):
    """A launcher forwards rerun_argv(args) to the clock: the clock ends up with the same options."""
    a = parse(["paper", *argv])
    b = parse(["paper", *rerun_argv(a)])
    assert options_from_args(a, tmp_path) == options_from_args(b, tmp_path)


def test_off_and_module_import_load_no_rerun():
    code = (
        "import sys, argparse\n"
        "from poscon.coordinator.viz.sink import RerunSink, add_rerun_args, options_from_args\n"
        "from poscon.shared.model.scenario import load_scenario\n"
        "p = argparse.ArgumentParser(); add_rerun_args(p)\n"
        "o = options_from_args(p.parse_args(['--rerun', 'off']), None)\n"
        "s = RerunSink(o, load_scenario('paper'), None, {})\n"
        "s.log_step(0, 0, [1, 2, 3], {}); s.mark_link(0, 1, 2, 'dropped'); s.close()\n"
        "assert not [m for m in sys.modules if m.split('.')[0] in ('rerun', 'rerun_bindings')], 'rerun imported'\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


# ----------------------------------------------------------------------------------------------
# End to end: the distributed runtime streams live (needs coordinator/launcher.py)


def poscon_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "poscon.coordinator.cli", *args]


def assert_live_and_saved_match(live, out, sc, traj) -> None:
    """What the live server received and the run's own run.rrd (verified) both equal the record."""
    assert_matches(live, sc, traj)
    v = verify(out / "run.rrd")
    assert v.returncode == 0, v.stdout + v.stderr
    assert_matches(read_recording(out / "run.rrd"), sc, traj)


@pytest.mark.slow
def test_poscon_clock_streams_live_and_saves(tmp_path):
    """The clock of a real distributed run (leader and 5 followers as processes over Zenoh on
    loopback) streams into a real server; live stream and run.rrd equal trajectory.npz."""
    pytest.importorskip("poscon.coordinator.runtime.clock", reason="the clock is not present yet")
    pytest.importorskip("poscon.agents.follower", reason="the agents are not present yet")
    from poscon.shared.record.trajectory import read_run_dir

    out, port = tmp_path / "run", free_port()
    run_id = f"rerun{port}"
    procs: list[subprocess.Popen] = []
    with rerun_server(tmp_path) as (url, server_file, _):
        try:
            clock = subprocess.Popen(poscon_cmd("clock", "paper", "--out", str(out), "--listen", f"tcp/127.0.0.1:{port}",
                                                "--run-id", run_id, "--rerun", "connect", url, "--rerun", "save"),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            procs.append(clock)
            net = ["--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0", "--run-id", run_id]
            procs.append(subprocess.Popen(poscon_cmd("leader", "paper", *net),
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            for i in range(1, 6):
                procs.append(subprocess.Popen(poscon_cmd("follower", "paper", "--id", str(i), *net),
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            _, err = clock.communicate(timeout=120)
            assert clock.returncode == 0, err[-3000:]
            for p in procs[1:]:
                p.wait(timeout=30)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                p.wait(timeout=10)
        sc, _, traj = read_run_dir(out)
        live = wait_for_rows(server_file, "followers/5/observer_error", traj.steps + 1,
                             time.monotonic() + SERVER_DEADLINE)
    assert_live_and_saved_match(live, out, sc, traj)


@pytest.mark.slow
def test_poscon_run_streams_live_and_saves(tmp_path):
    pytest.importorskip("poscon.coordinator.runtime.launcher", reason="poscon run (launcher) not present yet")
    from poscon.shared.record.trajectory import read_run_dir

    out = tmp_path / "run"
    with rerun_server(tmp_path) as (url, server_file, _):
        p = subprocess.run(poscon_cmd("run", "paper", "--out", str(out), "--rerun", "connect", url, "--rerun", "save"),
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stdout + p.stderr
        sc, _, traj = read_run_dir(out)
        live = wait_for_rows(server_file, "followers/5/observer_error", traj.steps + 1,
                             time.monotonic() + SERVER_DEADLINE)
    assert_live_and_saved_match(live, out, sc, traj)
