"""coordinator/viz/sink.py against a real Rerun gRPC server (``rerun --serve-grpc --save FILE``).

What a recording holds is read back with ``rerun.chunk.RrdReader`` and compared with the
trajectory it was fed (``rerun_support.assert_matches``): every value bit for bit, graph rows
exactly at the switching steps.
"""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from poscon.coordinator.viz.options import RerunOptions
from poscon.coordinator.viz.replay import record_rows
from poscon.coordinator.viz.sink import LIVE_CLOSE_TIMEOUT, RerunSink
from poscon.shared.model.scenario import Scenario
from poscon.shared.record.rows import Shapes
from poscon.shared.record.trajectory import Trajectory

from .conftest import hand_design
from .rerun_support import (QUICK, QUICK_MEDIAN, SERVER_DEADLINE, assert_graph, assert_live_and_saved_match,
                            assert_matches, edge_rows, expected_arcs, feed, free_port, overlay_rows, read_recording,
                            rerun_server, scalars, static_entities, threading_wait, verify, wait_for_rows)


@pytest.fixture(scope="module")
def run(paper: Scenario) -> tuple[Scenario, Any, Trajectory]:
    from poscon.shared.sim.simulator import simulate

    design = hand_design(paper, 0.3)
    return paper, design, simulate(paper, design)


def save_sink(sc: Scenario, design: Any, path: Path, **kw: Any) -> RerunSink:
    return RerunSink(RerunOptions(modes=("save",), save_path=path, **kw), sc, design, {})


def with_follower(traj: Trajectory, fid: int, **arrays: np.ndarray) -> Trajectory:
    """traj with some arrays of follower ``fid`` replaced."""
    f = traj.followers[fid]
    followers = dict(traj.followers)
    followers[fid] = type(f)(**{**{n: getattr(f, n) for n in ("x", "w", "y", "e", "u", "eta")}, **arrays})
    return Trajectory(k=traj.k, sigma=traj.sigma, x0=traj.x0, y0=traj.y0, followers=followers,
                      graph_names=traj.graph_names, controller=traj.controller)


# ----------------------------------------------------------------------------------------------
# Live stream into a real server


def test_live_stream_and_saved_file_hold_every_step(run, tmp_path):
    sc, design, traj = run
    T = traj.steps
    with rerun_server(tmp_path) as (url, server_file, _):
        opts = RerunOptions(modes=("connect", "save"), url=url, save_path=tmp_path / "run.rrd")
        sink = RerunSink(opts, sc, design, {"run_id": "test-live", "checks": {"lemma1": "ok"}})
        times = feed(sink, traj, sc)
        sink.close()
        assert sink.stats()["channels"]["connect"]["failed"] is None
        assert sink.failures() == []
        live = wait_for_rows(server_file, "followers/5/observer_error", T + 1,
                             time.monotonic() + SERVER_DEADLINE)
    assert_live_and_saved_match(live, tmp_path, sc, traj)
    assert {"/run/info", "/graph", "/followers/2/negative"} <= static_entities(tmp_path / "run.rrd")
    from rerun.chunk import RrdReader

    assert len(RrdReader(str(tmp_path / "run.rrd")).blueprints()) == 1
    assert float(np.median(times)) < QUICK_MEDIAN, f"median log_block {np.median(times) * 1e6:.1f} us"


def test_killed_server_does_not_disturb_the_caller(run, tmp_path):
    sc, design, _ = run
    from poscon.shared.sim.simulator import simulate

    traj = simulate(sc, design, steps=3000)
    half = 1500
    with rerun_server(tmp_path) as (url, server_file, proc):
        opts = RerunOptions(modes=("connect", "save"), url=url, save_path=tmp_path / "run.rrd")
        sink = RerunSink(opts, sc, design, {})
        feed(sink, traj, sc, 0, half)
        # the stream is live: the server has written some of it
        wait_for_rows(server_file, "leader/x0", 1, time.monotonic() + SERVER_DEADLINE)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        times = feed(sink, traj, sc, half)
        t = time.monotonic()
        sink.close()
        closing = time.monotonic() - t
    assert max(times) < QUICK, f"slowest log_block after the kill: {max(times) * 1e3:.1f} ms"
    assert float(np.median(times)) < QUICK_MEDIAN
    assert closing < LIVE_CLOSE_TIMEOUT + 5
    # the file channel did not notice, and a vanished viewer is no failure of the run
    assert sink.failures() == []
    assert verify(tmp_path / "run.rrd").returncode == 0
    assert_matches(read_recording(tmp_path / "run.rrd"), sc, traj)


def test_absent_viewer_costs_nothing_but_a_warning(run, tmp_path, caplog):
    sc, design, traj = run
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    with caplog.at_level(logging.WARNING, logger="poscon.rerun"):
        sink = RerunSink(RerunOptions(modes=("connect", "save"), url=url, save_path=tmp_path / "run.rrd"),
                         sc, design, {})
        times = feed(sink, traj, sc)
        t = time.monotonic()
        sink.close()
        closing = time.monotonic() - t
    assert max(times) < QUICK and closing < 2.0
    assert sum("no Rerun viewer is listening" in r.getMessage() for r in caplog.records) == 1
    st = sink.stats()["channels"]
    assert st["connect"]["unsent_steps"] == traj.steps + 1 and st["connect"]["failed"] is None
    assert sink.failures() == []
    assert_matches(read_recording(tmp_path / "run.rrd"), sc, traj)


def test_absent_viewer_does_not_hold_the_process_at_exit(tmp_path):
    """rerun keeps a never-connected gRPC sink trying for 5 s at interpreter exit; the sink never
    opens one while nobody listens, so a run without its viewer ends at once."""
    code = (
        "import sys, time\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from tests.conftest import hand_design\n"
        "from tests.rerun_support import feed\n"
        "from poscon.coordinator.viz.options import RerunOptions\n"
        "from poscon.coordinator.viz.sink import RerunSink\n"
        "from poscon.shared.model.load import load_scenario\n"
        "from poscon.shared.sim.simulator import simulate\n"
        "sc = load_scenario('paper'); d = hand_design(sc, 0.3)\n"
        "s = RerunSink(RerunOptions(modes=('connect', 'save'), url=sys.argv[2], save_path=sys.argv[3]), sc, d, {})\n"
        "assert s.ready(30)\n"
        "feed(s, simulate(sc, d), sc); s.close()\n"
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
    from poscon.coordinator.viz import channel

    monkeypatch.setattr(channel, "ATTACH_PROBE_INTERVAL", 0.0)  # probe at every block
    sc, design, traj = run
    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    sink = RerunSink(RerunOptions(modes=("connect",), url=url, block_steps=10), sc, design, {})
    feed(sink, traj, sc, 0, 100)
    deadline = time.monotonic() + SERVER_DEADLINE
    while sink.stats()["channels"]["connect"]["unsent_steps"] < 100 and time.monotonic() < deadline:
        threading_wait(0.02)
    assert sink.stats()["channels"]["connect"]["unsent_steps"] == 100
    with rerun_server(tmp_path, port=port) as (_, server_file, _):
        feed(sink, traj, sc, 100)
        sink.close()
        live = wait_for_rows(server_file, "followers/1/x", traj.steps + 1 - 100, time.monotonic() + SERVER_DEADLINE)
    s, v = scalars(live, "followers/1/x")
    np.testing.assert_array_equal(s, np.arange(100, traj.steps + 1))
    np.testing.assert_array_equal(v, traj.followers[1].x[100:])
    assert [k for k, _ in live["/graph"]["GraphEdges:edges"]][0] == 100  # the graph at once


def test_serve_web_hosts_the_viewer_and_the_data(run):
    import socket
    import urllib.request

    sc, design, traj = run
    web, grpc = free_port(), free_port()
    sink = RerunSink(RerunOptions(modes=("serve-web",), web_port=web, grpc_port=grpc), sc, design, {})
    assert sink.ready(SERVER_DEADLINE)
    feed(sink, traj, sc)
    sink.close()
    assert sink.stats()["channels"]["serve-web"]["failed"] is None and sink.failures() == []
    assert f":{web}/?url=rerun%2Bhttp%3A%2F%2F" in sink.web_url and f"%3A{grpc}%2Fproxy" in sink.web_url
    page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read().decode()
    assert "<html" in page.lower()
    socket.create_connection(("127.0.0.1", grpc), timeout=2).close()  # still serving after close


@pytest.mark.skipif(not sys.platform.startswith("linux"),
                    reason="only on Linux does a process have no display once DISPLAY and WAYLAND_DISPLAY are unset")
def test_spawn_without_a_display_says_so(run, monkeypatch, caplog):
    sc, design, traj = run
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with caplog.at_level(logging.WARNING, logger="poscon.rerun"):
        sink = RerunSink(RerunOptions(modes=("spawn",), spawn_port=free_port()), sc, design, {})
        assert sink.ready(SERVER_DEADLINE)
        feed(sink, traj, sc)
        sink.close()
    assert "no display" in sink.stats()["channels"]["spawn"]["failed"]
    assert any("serve-web" in r.getMessage() for r in caplog.records)
    assert sink.failures() == []  # a live view: a warning, not the run's failure


# ----------------------------------------------------------------------------------------------
# Without a server: file only


def test_dropped_links_are_drawn_apart_and_restored(run, tmp_path):
    sc, design, traj = run
    sink = save_sink(sc, design, tmp_path / "run.rrd")
    rec = record_rows(traj, Shapes.of(sc))
    for k in range(traj.steps + 1):
        if k == 25:
            sink.mark_link(25, 2, 3, "dropped")
        if k == 30:
            sink.mark_link(30, 2, 3, "ok")
        sink.log_block(k, rec.sigma[k:k + 1], rec.x0[k:k + 1], {f: r[k:k + 1] for f, r in rec.rows.items()})
    sink.mark_link(31, 1, 2, "bogus")  # ignored with a warning, never raised
    sink.close()
    out = read_recording(tmp_path / "run.rrd")
    edges = edge_rows(out)
    p = int(traj.sigma[25])
    assert ("2", "3") in expected_arcs(sc, p)
    assert edges[25] == expected_arcs(sc, p) - {("2", "3")}
    assert edges[30] == expected_arcs(sc, p)
    dropped = overlay_rows(out)
    assert dropped[25] == ({("2", "3")}, set()) and dropped[30] == (set(), set())
    lines = [(k, t[0]) for k, t in out["/events"]["TextLog:text"]]
    assert (25, "step 25: link 2 → 3 dropped") in lines and (30, "step 30: link 2 → 3 restored") in lines


def test_negative_entries_become_events_and_markers(run, tmp_path):
    sc, design, traj = run
    x = traj.followers[3].x.copy()
    x[7, 1] = -0.5
    bad = with_follower(traj, 3, x=x)
    sink = save_sink(sc, design, tmp_path / "run.rrd")
    feed(sink, bad, sc)
    sink.close()
    rec = read_recording(tmp_path / "run.rrd")
    assert_matches(rec, sc, bad)  # markers exactly at the negative steps, this one included
    s, v = scalars(rec, "followers/3/negative")
    assert 7 in s.tolist() and v[s.tolist().index(7), 0] <= -0.5
    lines = {s: t[0] for s, t in rec["/events"]["TextLog:text"]}
    levels = {s: t[0] for s, t in rec["/events"]["TextLog:level"]}
    assert "follower 3" in lines[7] and "x3[2] = -5.000e-01" in lines[7] and levels[7] == "WARN"


def test_run_info_holds_the_metadata(run, tmp_path):
    from .rerun_support import chunks_of

    sc, design, traj = run
    report = {"ok": False, "checks": [
        {"id": "gains.closed_loop_nonnegative", "agent": 3, "graph": None, "passed": False, "value": -0.4,
         "detail": "min entry of A + B K1 = -0.4"},
        {"id": "graph.leader_reachable", "agent": None, "graph": "G1", "passed": True, "value": None, "detail": ""}]}
    sink = RerunSink(RerunOptions(modes=("save",), save_path=tmp_path / "run.rrd"), sc, design,
                     {"run_id": "r-1", "checks": report})
    feed(sink, traj, sc, 0, 3)
    sink.close()
    chunks = [c for c in chunks_of(tmp_path / "run.rrd") if c.entity_path == "/run/info" and c.is_static]
    text = chunks[0].to_record_batch().column("TextDocument:text").to_pylist()[0][0]
    assert "# paper" in text and "N = 5" in text and "mu = 0.3" in text and "run_id: r-1" in text
    assert "checks: FAILED, 1 of 2 passed" in text
    assert "gains.closed_loop_nonnegative follower 3 (value -0.4): min entry of A + B K1 = -0.4" in text


def test_bad_steps_are_counted_not_raised(run, tmp_path):
    sc, design, traj = run
    rec = record_rows(traj, Shapes.of(sc))
    rows0 = {f: r[:1] for f, r in rec.rows.items()}
    sink = save_sink(sc, design, tmp_path / "run.rrd")
    sink.log_block(0, [0], np.zeros((1, 7)), rows0)  # wrong leader size
    sink.log_block(1, [0], rec.x0[1:2], {1: np.ones((1, 1))})  # followers missing, wrong width
    # one row for two steps: numpy would broadcast it; the sink refuses
    sink.log_block(2, [0, 0], rec.x0[2:4], {f: r[2:3] for f, r in rec.rows.items()})
    sink.close()
    sink.close()  # idempotent
    sink.log_block(4, [0], rec.x0[4:5], rows0)  # after close: ignored
    assert sink.stats()["bad_steps"] == 4 and sink.stats()["steps"] == 0
    assert verify(tmp_path / "run.rrd").returncode == 0
    assert len(sink.failures()) == 1 and "4 steps not recorded" in sink.failures()[0]


def test_the_sink_keeps_copies_not_the_callers_arrays(run, tmp_path):
    """The recorder may pass views of its record and reuse them: what was passed is what is sent."""
    sc, design, traj = run
    rec = record_rows(traj, Shapes.of(sc))
    x0, rows = rec.x0.copy(), {f: r.copy() for f, r in rec.rows.items()}
    sink = save_sink(sc, design, tmp_path / "run.rrd")
    for k in range(traj.steps + 1):
        sink.log_block(k, rec.sigma[k:k + 1], x0[k:k + 1], {f: r[k:k + 1] for f, r in rows.items()})
        x0[k] = -1.0
        for r in rows.values():
            r[k] = -1.0
    sink.close()
    assert_matches(read_recording(tmp_path / "run.rrd"), sc, traj)


def test_a_slow_output_drops_and_counts_never_blocks(run, tmp_path, monkeypatch):
    """An output that cannot keep up (here: 50 ms per block) loses blocks, counted; the caller
    does not wait for it. A file that lost blocks is incomplete: a failure the caller reports."""
    from poscon.coordinator.viz import encoding

    sc, design, traj = run
    real = encoding.Encoder.send_block

    def slow(self, rec, b):
        threading_wait(0.05)
        real(self, rec, b)

    monkeypatch.setattr(encoding.Encoder, "send_block", slow)
    sink = save_sink(sc, design, tmp_path / "run.rrd", block_steps=1, max_pending=4)
    times = feed(sink, traj, sc)
    sink.close()
    st = sink.stats()["channels"]["save"]
    assert st["dropped_steps"] > 0 and st["sent_steps"] + st["dropped_steps"] == traj.steps + 1
    assert max(times) < QUICK
    assert verify(tmp_path / "run.rrd").returncode == 0
    [why] = sink.failures()
    assert str(tmp_path / "run.rrd") in why and f"{st['dropped_steps']} steps dropped" in why


def test_a_bad_graph_index_costs_only_its_graph_row(run, tmp_path, caplog):
    sc, design, traj = run
    rec = record_rows(traj, Shapes.of(sc))
    sigma = rec.sigma.copy()
    sigma[60] = 7
    sink = save_sink(sc, design, tmp_path / "run.rrd", block_steps=50)
    with caplog.at_level(logging.WARNING, logger="poscon.rerun"):
        for k in range(traj.steps + 1):
            sink.log_block(k, sigma[k:k + 1], rec.x0[k:k + 1], {f: r[k:k + 1] for f, r in rec.rows.items()})
        sink.close()
    assert sink.stats()["channels"]["save"] == {"sent_steps": traj.steps + 1, "dropped_steps": 0, "failed_steps": 0,
                                                 "unsent_steps": 0, "failed": None, "lost": None}
    out = read_recording(tmp_path / "run.rrd")
    assert len(out["/followers/1/x"]["Scalars:scalars"]) == traj.steps + 1
    assert 60 not in [s for s, _ in out["/graph"]["GraphEdges:edges"]]
    assert any("graph index 7 at step 60" in r.getMessage() for r in caplog.records)


def test_unwritable_save_path_is_a_failure_of_that_output_only(run, tmp_path, caplog):
    sc, design, traj = run
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with caplog.at_level(logging.WARNING, logger="poscon.rerun"):
        sink = save_sink(sc, design, blocker / "run.rrd")
        times = feed(sink, traj, sc)
        sink.close()
    assert max(times) < QUICK
    assert sink.stats()["channels"]["save"]["failed"]
    assert any("save" in r.getMessage() for r in caplog.records)
    [why] = sink.failures()
    assert why.startswith(f"save ({blocker / 'run.rrd'}): could not start")


@pytest.mark.parametrize("block", [1, 19, 20, 21, 2048])
@pytest.mark.parametrize("batch", [1, 7, 201])
def test_block_boundaries_do_not_change_the_recording(run, tmp_path, block, batch):
    """However the steps are cut into blocks and calls (a switch on a boundary, one step per
    block, a call spanning blocks), the recording is the same: every row, graph rows only where
    sigma changes."""
    sc, design, traj = run
    sink = save_sink(sc, design, tmp_path / "run.rrd", block_steps=block, max_pending=1000)
    feed(sink, traj, sc, batch=batch)
    sink.close()
    assert sink.stats()["steps"] == traj.steps + 1 and sink.failures() == []
    assert_matches(read_recording(tmp_path / "run.rrd"), sc, traj)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sigma=st.lists(st.integers(0, 1), min_size=1, max_size=60), block=st.integers(1, 16),
       batch=st.integers(1, 9))
def test_graph_rows_exactly_at_switches(run, tmp_path, sigma, block, batch):
    sc, design, traj = run
    T = len(sigma)
    cut = Trajectory(k=traj.k[: T + 1], sigma=np.array(sigma), x0=traj.x0[: T + 1], y0=traj.y0[: T + 1],
                     followers={i: type(f)(x=f.x[: T + 1], w=f.w[: T + 1], y=f.y[: T + 1], e=f.e[: T + 1],
                                           u=f.u[:T], eta=f.eta[: T + 1]) for i, f in traj.followers.items()},
                     graph_names=traj.graph_names, controller=traj.controller)
    path = tmp_path / f"g-{T}-{block}-{batch}-{abs(hash(tuple(sigma)))}.rrd"
    sink = save_sink(sc, design, path, block_steps=block, max_pending=1000)
    feed(sink, cut, sc, batch=batch)
    sink.close()
    assert_graph(read_recording(path), sc, cut)
