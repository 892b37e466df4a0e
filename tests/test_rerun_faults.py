"""Faults in the Rerun view (coordinator/viz/faults.py and the encoder): links leaving the graph
and coming back, fault events, an absent follower's gap, and the same recording live and replayed.

A recording is read back with ``rerun.chunk.RrdReader`` and compared with the fault record the
run wrote (``trajectory.npz``): graph rows exactly where the effective graph changes
(``rerun_support.expected_graph``), every logged value equal to the trajectory's, none at an
absent follower's steps.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from poscon.coordinator.viz import replay
from poscon.coordinator.viz.faults import MAX_LINKS_SHOWN, BlockFaults, FaultRecord
from poscon.coordinator.viz.options import RerunOptions
from poscon.coordinator.viz.sink import RerunSink
from poscon.shared.model.fault_realization import graph_link_rows, realization_from_arrays, realize
from poscon.shared.model.faults import loads_faults
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import switching_signal
from poscon.shared.record.rows import Shapes
from poscon.shared.record.trajectory import Trajectory, load_trajectory

from .conftest import hand_design
from .rerun_support import (SERVER_DEADLINE, assert_matches, chunks_of, edge_rows, expected_arcs, expected_graph,
                            feed, overlay_rows, read_recording, rerun_server, scalars, threading_wait, verify,
                            wait_for_rows)

PLAN = """
[[fault]]
kind = "drop"
links = [[2, 3]]
from = 25
to = 45

[[fault]]
kind = "bernoulli"
links = [[4, 5], [0, 5], [0, 3]]
p = 0.3
from = 60
to = 120

[[fault]]
kind = "delay"
links = [[1, 2]]
d = 2
from = 100
to = 130

[[fault]]
kind = "crash"
agent = 3
step = 140
restart_after = 30

[[fault]]
kind = "crash"
agent = 1
step = 185
"""
"""Every kind the record holds: a drop window (2 -> 3 is in both graphs of ``paper``), random
losses, a delay, a crash with restart and one without (absent to the end)."""

def faulty_run(sc: Scenario, plan: str, steps: int | None = None) -> tuple[Any, Trajectory]:
    from poscon.shared.sim.simulator import simulate

    design = hand_design(sc, 0.3)
    T = sc.steps if steps is None else steps
    real = realize(loads_faults(plan, "plan.toml", sc), sc, switching_signal(sc, T))
    return design, simulate(sc, design, steps=T, faults=real)


@pytest.fixture(scope="module")
def run(paper: Scenario) -> tuple[Scenario, Any, Trajectory]:
    design, traj = faulty_run(paper, PLAN)
    return paper, design, traj


def save_sink(sc: Scenario, design: Any, path: Path, **kw: Any) -> RerunSink:
    return RerunSink(RerunOptions(modes=("save",), save_path=path, **kw), sc, design, {})


def recorded(sc: Scenario, design: Any, traj: Trajectory, path: Path, batch: int = 1, **kw: Any) -> dict:
    sink = save_sink(sc, design, path, **kw)
    feed(sink, traj, sc, batch=batch)
    sink.close()
    assert sink.failures() == [] and sink.stats()["bad_fault_steps"] == 0
    return read_recording(path)


def event_lines(rec: dict) -> list[tuple[int, str, str]]:
    levels = rec["/events"]["TextLog:level"]
    return [(k, lv[0], t[0]) for (k, t), (_, lv) in zip(rec["/events"]["TextLog:text"], levels)]


# ----------------------------------------------------------------------------------------------
# What one recording shows


@pytest.mark.parametrize("block, batch", [(2048, 1), (7, 3), (1, 1), (50, 64)])
def test_graph_rows_follow_the_effective_graph(run, tmp_path, block, batch):
    """Graph rows exactly where sigma or the effective graph changes, holding the arcs in use,
    their nodes marking the unused arcs and the absent followers; every value as recorded,
    none at an absent follower's steps: however the steps are cut into calls and blocks."""
    sc, design, traj = run
    rec = recorded(sc, design, traj, tmp_path / "run.rrd", batch=batch, block_steps=block, max_pending=1000)
    assert_matches(rec, sc, traj)
    edges, overlay = edge_rows(rec), overlay_rows(rec)
    p = int(traj.sigma[25])
    assert edges[25] == expected_arcs(sc, p) - {("2", "3")} and overlay[25] == ({("2", "3")}, set())
    assert 45 in edges and ("2", "3") in edges[45] and overlay[45] == (set(), set())
    assert overlay[140][1] == {"3"} and not any("3" in a for a in edges[140])
    assert overlay[170] == (set(), set()) and overlay[185][1] == {"1"}


def cut(traj: Trajectory, T: int, faults: dict | None) -> Trajectory:
    """The first T steps of traj, with another fault record."""
    return Trajectory(k=traj.k[: T + 1], sigma=traj.sigma[:T], x0=traj.x0[: T + 1], y0=traj.y0[: T + 1],
                      followers={i: type(f)(x=f.x[: T + 1], w=f.w[: T + 1], y=f.y[: T + 1], e=f.e[: T + 1],
                                            u=f.u[:T], eta=f.eta[: T + 1]) for i, f in traj.followers.items()},
                      graph_names=traj.graph_names, controller=traj.controller, faults=faults)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), p=st.floats(0, 1), block=st.integers(1, 40), batch=st.integers(1, 23))
def test_any_fault_record_is_drawn_as_it_says(run, tmp_path, seed, p, block, batch):
    """A random record (each link in use dropped with probability p at each step, a follower
    absent for a random span, maybe to the end), cut into random calls and blocks: graph rows
    exactly where the effective graph changes, the overlay and the gaps as the record says."""
    sc, design, traj = run
    T = 70
    rng = np.random.default_rng(seed)
    i = int(rng.choice(sc.ids))
    start = int(rng.integers(0, T))
    stop = int(rng.integers(start + 1, T + 1))
    links = [graph_link_rows(g) for g in sc.graphs]
    drops = [[k, j, d] for k in range(T) for j, d in links[int(traj.sigma[k])].tolist()
             if rng.random() < p and not (start <= k < stop and i in (j, d))]
    faults = {"fault_drops": np.array(drops, dtype=np.int64).reshape(-1, 3),
              "fault_delays": np.zeros((0, 4), dtype=np.int64),
              "fault_absent": np.array([[i, start, stop]] if rng.random() < 0.7 else [], dtype=np.int64).reshape(-1, 3)}
    short = cut(traj, T, faults)
    realization_from_arrays(faults, sc, short.sigma)  # a valid record
    path = tmp_path / f"r-{seed}-{block}-{batch}.rrd"
    assert_matches(recorded(sc, design, short, path, batch=batch, block_steps=block, max_pending=10_000), sc, short)


def test_drops_and_restores_are_events_naming_link_and_step(run, tmp_path):
    sc, design, traj = run
    lines = event_lines(recorded(sc, design, traj, tmp_path / "run.rrd", batch=16))
    assert (25, "WARN", "step 25: link 2 → 3 dropped") in lines
    assert (45, "INFO", "step 45: link 2 → 3 restored") in lines
    # every step where a link newly stops being used (follower absences aside) has its line
    from poscon.shared.model.fault_realization import realization_from_arrays

    real = realization_from_arrays(traj.faults, sc, traj.sigma)
    by_step = {k: t for k, _, t in lines}
    drops = traj.faults["fault_drops"]
    for k in sorted(set(drops[:, 0].tolist())):
        now = {(j, i) for kk, j, i in drops.tolist() if kk == k}
        before = {(j, i) for kk, j, i in drops.tolist() if kk == k - 1}
        for j, i in sorted(now - before)[:MAX_LINKS_SHOWN]:
            assert any(t.startswith(f"step {k}: link") and f"{j} → {i}" in t and t.endswith("dropped")
                       for kk, _, t in lines if kk == k), (k, j, i, by_step.get(k))
    assert real.has_delays
    assert (100, "WARN", "step 100: link 1 → 2 delayed by d = 2: follower 2 uses w1(k − 2)") in lines
    assert (130, "INFO", "step 130: link 1 → 2 no longer delayed") in lines


def test_a_crashed_follower_has_a_gap_and_rejoins(run, tmp_path):
    """Follower 3 is absent for steps [140, 170): none of its entities has a row there, its lines
    are broken by a recursive Clear at 140, and the events say when it left and came back.
    Follower 1, absent from 185 to the end, has no row from 185 on (step T included)."""
    sc, design, traj = run
    rec = recorded(sc, design, traj, tmp_path / "run.rrd", batch=5)
    T = traj.steps
    for comp in ("x", "w", "y", "e", "eta", "observer_error", "min_x", "u"):
        s3, _ = scalars(rec, f"followers/3/{comp}")
        assert not set(range(140, 170)) & set(s3.tolist()) and 139 in s3 and (comp == "u" or 170 in s3), comp
        s1, _ = scalars(rec, f"followers/1/{comp}")
        assert s1.max() == 184 and len(s1) == 185, comp
        s2, _ = scalars(rec, f"followers/2/{comp}")
        assert len(s2) == (T if comp == "u" else T + 1), comp
    assert rec["/followers/3"]["Clear:is_recursive"] == [(140, [True])]
    assert rec["/followers/1"]["Clear:is_recursive"] == [(185, [True])]
    lines = event_lines(rec)
    assert (140, "ERROR", "step 140: follower 3 absent (crashed): it holds its state, its links are dropped") in lines
    assert (170, "INFO", "step 170: follower 3 rejoined (absent since step 140): it resumes from its held "
                         "state, its links return") in lines
    assert not any(k == T and "follower 1" in t for k, _, t in lines)  # absent to the end: no rejoin


def test_many_drops_at_a_step_make_one_graph_row_and_one_line(paper, tmp_path):
    """Every link lost with p = 0.5 at every step: one graph row per step where the effective
    graph changes (not one per link), one drop line and one restore line at most per step."""
    plan = '[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.5\n'
    design, traj = faulty_run(paper, plan, steps=120)
    rec = recorded(paper, design, traj, tmp_path / "run.rrd", batch=7)
    assert_matches(rec, paper, traj)
    graph_steps = [s for s, _ in rec["/graph"]["GraphEdges:edges"]]
    assert graph_steps == list(expected_graph(paper, traj)) and len(graph_steps) == len(set(graph_steps)) > 100
    kinds = [(k, "dropped" if t.endswith("dropped") else "restored") for k, _, t in event_lines(rec)
             if t.endswith(("dropped", "restored"))]
    assert len(kinds) == len(set(kinds)) and sum(1 for _, w in kinds if w == "dropped") > 100
    assert any(t.count("→") > 2 for _, _, t in event_lines(rec))  # several links named in one line


def test_marks_and_the_record_draw_the_same(run, tmp_path):
    """The same drops given as mark_link calls (a drop run starts: "dropped"; the step after it
    ends: "ok") and as the fault record give the same recording: graph rows, marks, drop and
    restore lines."""
    sc, design, traj = run
    plain = Trajectory(k=traj.k, sigma=traj.sigma, x0=traj.x0, y0=traj.y0, followers=traj.followers,
                       graph_names=traj.graph_names, controller=traj.controller,
                       faults={**traj.faults, "fault_absent": np.zeros((0, 3), np.int64),
                               "fault_delays": np.zeros((0, 4), np.int64)})
    by_record = recorded(sc, design, plain, tmp_path / "record.rrd", batch=9)
    rr_ = replay.record_rows(plain, Shapes.of(sc))
    d = plain.faults["fault_drops"].tolist()
    marks = [(k, j, i, "dropped") for k, j, i in d if [k - 1, j, i] not in d]
    marks += [(k + 1, j, i, "ok") for k, j, i in d if [k + 1, j, i] not in d and k + 1 < traj.steps]
    marks.sort()
    sink = save_sink(sc, design, tmp_path / "marks.rrd")
    for a in range(0, len(rr_.sigma), 9):
        b = min(len(rr_.sigma), a + 9)
        for k, j, i, state in [m for m in marks if a <= m[0] < b]:
            sink.mark_link(k, j, i, state)
        sink.log_block(a, rr_.sigma[a:b], rr_.x0[a:b], {f: r[a:b] for f, r in rr_.rows.items()})
    sink.close()
    by_marks = read_recording(tmp_path / "marks.rrd")
    assert by_marks.keys() == by_record.keys()
    for ent in by_record:
        assert by_marks[ent] == by_record[ent], ent


def test_fault_events_from_the_runtime(run, tmp_path, caplog):
    sc, design, traj = run
    sink = save_sink(sc, design, tmp_path / "run.rrd")
    sink.fault_event(12, "freeze", "follower 4 stopped (SIGSTOP) for 1 s")
    sink.fault_event(13, "late", "w2(13) reached follower 3 0.4 s late, discarded")
    with caplog.at_level(logging.WARNING, logger="poscon.rerun"):
        sink.fault_event(14, "meltdown", "?")
    feed(sink, traj, sc, batch=50)
    sink.close()
    lines = event_lines(read_recording(tmp_path / "run.rrd"))
    assert (12, "WARN", "step 12: follower 4 stopped (SIGSTOP) for 1 s") in lines
    assert (13, "WARN", "step 13: w2(13) reached follower 3 0.4 s late, discarded") in lines
    assert not any(k == 14 for k, _, _ in lines)
    assert any("unknown kind 'meltdown'" in r.getMessage() for r in caplog.records)


def test_a_malformed_fault_record_costs_only_its_drawing(run, tmp_path, caplog):
    sc, design, traj = run
    rec = replay.record_rows(traj, Shapes.of(sc))
    sink = save_sink(sc, design, tmp_path / "run.rrd")
    with caplog.at_level(logging.WARNING, logger="poscon.rerun"):
        for a in range(0, len(rec.sigma), 10):
            b = min(len(rec.sigma), a + 10)
            bad = BlockFaults(np.zeros((1, 2)), np.zeros((0, 4), np.int64), np.zeros((0, 3), np.int64))
            sink.log_block(a, rec.sigma[a:b], rec.x0[a:b], {f: r[a:b] for f, r in rec.rows.items()},
                           bad if a == 30 else rec.faults.block(a, b))
        sink.close()
    assert sink.stats()["bad_fault_steps"] == 10 and sink.stats()["bad_steps"] == 0 and sink.failures() == []
    assert any("fault record of steps 30.." in r.getMessage() for r in caplog.records)
    out = read_recording(tmp_path / "run.rrd")
    assert len(out["/leader/x0"]["Scalars:scalars"]) == traj.steps + 1


def test_fault_record_cuts(run):
    _, _, traj = run
    fr = FaultRecord(traj.faults)
    assert fr.block(0, 25) is None
    b = fr.block(25, 26)
    np.testing.assert_array_equal(b.drops, [[25, 2, 3]])
    assert b.delays.shape == (0, 4) and b.absent.shape == (0, 3)
    np.testing.assert_array_equal(fr.block(170, 171).absent, [[3, 140, 170]])  # it rejoins at 170
    parts = [fr.block(a, a + 7) for a in range(0, traj.steps, 7)]
    drops = np.concatenate([p.drops for p in parts if p is not None])
    np.testing.assert_array_equal(drops, traj.faults["fault_drops"])


# ----------------------------------------------------------------------------------------------
# Live and replayed


def test_late_viewer_sees_the_current_faults(run, tmp_path):
    """An output that did not receive the first blocks (a viewer that attached late) draws the
    graph of its first step with the links unused and the followers absent then."""
    import rerun as rr

    from poscon.coordinator.viz.encoding import Block, Encoder, RunView

    sc, design, traj = run
    view = RunView.of(sc, design, {})
    enc = Encoder(view, lambda key, msg: None)
    rec_ = replay.record_rows(traj, Shapes.of(sc))
    stream = rr.RecordingStream("poscon-test", recording_id="late")
    stream.set_sinks(rr.FileSink(str(tmp_path / "late.rrd")))
    start = 150  # follower 3 absent, G2
    for a in range(0, len(rec_.sigma), 10):
        b = Block(10, view.shapes)
        b.first, b.n = a, min(10, len(rec_.sigma) - a)
        b.sigma[:b.n], b.x0[:b.n] = rec_.sigma[a:a + b.n], rec_.x0[a:a + b.n]
        for f, r in rec_.rows.items():
            b.rows[f][:b.n] = r[a:a + b.n]
        f_ = rec_.faults.block(a, a + b.n)
        if f_ is not None:
            b.faults.append(f_)
        if a < start:
            enc.skip(b)
        else:
            if a == start:
                enc.restart()
                enc.send_static(stream)
            enc.send_block(stream, b)
    stream.disconnect()
    out = read_recording(tmp_path / "late.rrd")
    want = expected_graph(sc, traj)
    first = [s for s, _ in out["/graph"]["GraphEdges:edges"]][0]
    assert first == start
    cur = max(s for s in want if s <= start)
    assert edge_rows(out)[start] == want[cur][0] and overlay_rows(out)[start] == want[cur][1:]
    assert overlay_rows(out)[start][1] == {"3"}


def test_replay_of_a_simulated_faulty_run_is_the_live_recording(paper, tmp_path):
    """`poscon simulate --faults PLAN` writes the run; `poscon replay --rerun save` of it and the
    recorder of a live run (``runtime.recorder.Recorder``, which hands the sink each block's fault
    rows) fed the same rows and plan record the same thing, entity by entity, and both equal the
    trajectory: drops, delays, absences."""
    from poscon.coordinator.runtime.faults import run_realization
    from poscon.coordinator.runtime.recorder import Recorder

    (tmp_path / "plan.toml").write_text(PLAN)
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "poscon.coordinator.cli", "simulate", "paper", "--faults",
                        str(tmp_path / "plan.toml"), "--out", str(out), "--no-figures"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert replay.main([str(out), "--rerun", "save"]) == 0
    replayed = read_recording(out / "replay.rrd")
    traj = load_trajectory(out)
    assert len(traj.faults["fault_absent"]) == 2 and len(traj.faults["fault_delays"]) > 0
    assert_matches(replayed, paper, traj)

    plan = loads_faults(PLAN, "plan.toml", paper)
    T = traj.steps
    sink = save_sink(paper, hand_design(paper, 0.3), tmp_path / "live.rrd")
    recorder = Recorder(paper, T, sink, faults=run_realization(plan, paper, T, None))
    rows = replay.record_rows(traj, Shapes.of(paper))
    for a in range(0, T + 1, 16):  # a grant window's worth of steps at a time
        b = min(T + 1, a + 16)
        recorder.granted(a, rows.sigma[a:min(b, T)])
        recorder.add_leader(a, rows.x0[a:b])
        for fid, r in rows.rows.items():
            recorder.add_rows(fid, a, r[a:b])
        recorder.completed(b - 1)
    sink.close()
    assert recorder.sink_error is None and sink.failures() == []
    live = read_recording(tmp_path / "live.rrd")
    assert live.keys() == replayed.keys()
    for ent in replayed:
        assert live[ent] == replayed[ent], ent


def test_faults_stream_live_as_saved(run, tmp_path):
    """A real gRPC server receives the same fault view as the saved file."""
    sc, design, traj = run
    with rerun_server(tmp_path) as (url, server_file, _):
        sink = RerunSink(RerunOptions(modes=("connect", "save"), url=url, save_path=tmp_path / "run.rrd"),
                         sc, design, {})
        feed(sink, traj, sc, batch=4)
        sink.close()
        assert verify(tmp_path / "run.rrd").returncode == 0
        saved = read_recording(tmp_path / "run.rrd")
        deadline = time.monotonic() + SERVER_DEADLINE
        live = wait_for_rows(server_file, "followers/5/observer_error", traj.steps + 1, deadline)
        while live != saved and time.monotonic() < deadline:  # the server writes entities in its own order
            threading_wait(0.2)
            live = read_recording(server_file)
    assert_matches(saved, sc, traj)
    assert live.keys() == saved.keys()
    for ent in saved:
        assert live[ent] == saved[ent], ent
    assert {c.entity_path for c in chunks_of(tmp_path / "run.rrd") if c.is_static} >= {"/graph"}
