"""record.stream and the streaming recorder: complete steps on disk as the run goes, a partial run
directory read as a complete one, torn frames, memory that does not grow with T, faults found
during a run (``Recorder.add_faults``), the summary computed a frame at a time."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_array_equal

import poscon
from poscon.coordinator.runtime.recorder import CHUNK, FLUSH_STEPS, Recorder
from poscon.coordinator.viz.faults import FaultRecord
from poscon.shared.errors import ScenarioError
from poscon.shared.model.fault_realization import cut_record, graph_link_rows, realize
from poscon.shared.model.faults import parse_faults
from poscon.shared.model.load import load_scenario
from poscon.shared.model.seeded import switching_signal
from poscon.shared.record import faultlog
from poscon.shared.record.rundir import faults_from_run_dir, read_run_dir
from poscon.shared.record.stream import STREAM_NAME, StreamRecord
from poscon.shared.record.summary import summarize, summarize_pieces
from poscon.shared.record.trajectory import Trajectory, load_fault_record, load_trajectory
from poscon.shared.sim.simulator import simulate
from tests.conftest import hand_design
from tests.memory_run import assert_prefix_of
from tests.test_recorder import CollectingSink, record_rows
from tests.test_recorder import feed as record_feed
from tests.test_recorder import paper_run  # noqa: F401 -- the fixture: 2 * CHUNK + 300 steps of paper


class FaultSink(CollectingSink):
    def log_block(self, first, sigma, x0, rows, faults=None) -> None:
        super().log_block(first, sigma, x0, rows)
        self.faults = getattr(self, "faults", []) + [(first, len(sigma), faults)]


def feed(rec: Recorder, ref: Trajectory, rows: dict, upto: int, done: dict, seed: int = 5) -> None:
    """Steps 0..upto in, out of step, ``completed`` at every round (``test_recorder.feed``)."""
    record_feed(rec, ref, rows, upto, done, np.random.default_rng(seed + upto))


def start(sc, design, T, ref, out, sink=None, faults=None) -> tuple[Recorder, dict, dict]:
    rec = Recorder(sc, T, sink, faults=faults, out=out, design=design, seed=None)
    rec.granted(0, ref.sigma)
    return rec, record_rows(sc, ref), {a: 0 for a in (0, *sc.ids)}


def test_a_streamed_run_is_readable_at_every_flush_and_equals_the_simulator(tmp_path, paper_run):
    """The directory is self-contained before the first step; after each flush every reader sees
    the steps on disk, equal to the simulator's, while the recorder holds at most two chunks; the
    final trajectory.npz and summary.json equal those of ``write_run_dir`` exactly; the stream is gone."""
    sc, design, T, ref = paper_run
    out = tmp_path / "run"
    rec, rows, done = start(sc, design, T, ref, out)
    assert sorted(p.name for p in out.iterdir()) == ["design.json", "scenario.toml", "summary.json", STREAM_NAME]
    assert json.loads((out / "summary.json").read_text())["status"] == "running"
    with pytest.raises(ScenarioError, match="recorded no step yet"):
        load_trajectory(out)
    held = []
    for upto in (FLUSH_STEPS - 1, 700, CHUNK + 3, 2 * CHUNK + 100, T - 1):
        feed(rec, ref, rows, upto, done)
        held.append(max(len(c.chunks) for c in rec.rows.values()))
        assert rec.written >= upto - FLUSH_STEPS  # flushed at least every FLUSH_STEPS complete steps
        part = load_trajectory(out)
        assert part.steps == rec.written
        assert_prefix_of(part, ref)
        sc2, _, again = read_run_dir(out)
        assert_prefix_of(again, ref)
        assert sc2.steps == T
        assert_array_equal(load_fault_record(out)[1], ref.sigma[:rec.written])
    assert max(held) <= 2, held
    feed(rec, ref, rows, T, done)
    rec.write(out, design, {"status": "ok"}, last_complete=T, seed=None)
    assert sorted(p.name for p in out.iterdir()) == ["design.json", "scenario.toml", "summary.json", "trajectory.npz"]
    back = load_trajectory(out)
    got, want = back.arrays(), ref.arrays()
    assert list(got) == list(want)
    for key, v in want.items():
        assert_array_equal(got[key], v, err_msg=key, strict=True)
    ref_dir = tmp_path / "ref"
    from poscon.shared.record.rundir import write_run_dir

    expect = write_run_dir(ref_dir, sc, design, ref, extra_summary={"status": "ok"}, planned_steps=T)
    assert json.loads((out / "summary.json").read_text()) == expect
    assert (out / "scenario.toml").read_text() == (ref_dir / "scenario.toml").read_text()


def test_an_aborted_streamed_run_is_cut_to_its_last_complete_step(tmp_path, paper_run):
    sc, design, T, ref = paper_run
    out = tmp_path / "run"
    rec, rows, done = start(sc, design, T, ref, out)
    feed(rec, ref, rows, 1500, done)
    rec.write(out, design, {"status": "aborted"}, last_complete=1500, seed=None)
    back = load_trajectory(out)
    assert back.steps == 1500
    assert_prefix_of(back, ref)
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "aborted" and s["complete"] is False and s["steps"] == 1500 and s["planned_steps"] == T
    assert read_run_dir(out)[0].steps == 1500
    assert not (out / STREAM_NAME).exists()


def test_a_torn_or_damaged_last_frame_leaves_the_frames_before_it(tmp_path, paper_run):
    """What a SIGKILL in the middle of a write leaves (a short last frame), and a damaged byte:
    the reader stops at the last whole, checksummed frame."""
    sc, design, T, ref = paper_run
    out = tmp_path / "run"
    rec, rows, done = start(sc, design, T, ref, out)
    feed(rec, ref, rows, 600, done)
    rec.completed(600)
    rec._flush(600)
    frames = np.array(rec.writer.index).reshape(-1, 7)  # rows [first, stop, offset, ...]
    assert len(frames) >= 2
    path = out / STREAM_NAME
    whole = path.read_bytes()
    before = frames[-2, 1] - 1
    last = int(frames[-1, 2])
    for cut in (1, 100, len(whole) - last + 10):
        path.write_bytes(whole[:-cut])
        part = load_trajectory(out)
        assert part.steps == before
        assert_prefix_of(part, ref)
    damaged = bytearray(whole)
    damaged[last + 17] ^= 0xFF
    path.write_bytes(bytes(damaged))
    assert load_trajectory(out).steps == before
    path.write_bytes(b"not a stream")
    with pytest.raises(ScenarioError, match="not a poscon record stream"):
        load_trajectory(out)


def test_partial_directory_readers(tmp_path, paper_run):
    """open_run, replay and simulate --faults-from read a directory whose clock never finished."""
    sc, design, T, ref = paper_run
    out = tmp_path / "run"
    plan = parse_faults([{"kind": "bernoulli", "links": "all", "p": 0.3}], "plan.toml", sc)
    real = realize(plan, sc, switching_signal(sc, T), None)
    fref = simulate(sc, design, steps=T, faults=real)
    rec, rows, done = start(sc, design, T, fref, out, faults=real)
    feed(rec, fref, rows, 900, done)
    K = rec.written
    run = poscon.open_run(out)
    assert run.steps == K and run.record["status"] == "running"
    assert_prefix_of(run, fref)
    # its summary: the stub's status, the numbers of the K steps on disk, never "converged"
    s = run.summary()
    assert (s["status"], s["steps"], s["planned_steps"], s["complete"], s["converged"]) == ("running", K, T, False, False)
    for fid, f in s["followers"].items():
        assert f["min_state"] == fref.followers[int(fid)].x[:K + 1].min()
    assert (s["faults"]["steps"], s["faults"]["drops"]) == (K, len(cut_record(real.arrays(), K)["fault_drops"]))
    for key, want in cut_record(real.arrays(), K).items():
        assert_array_equal(run.faults[key], want, strict=True)
    again = faults_from_run_dir(out, sc, switching_signal(sc, K))
    for key, want in cut_record(real.arrays(), K).items():
        assert_array_equal(again.arrays()[key], want, strict=True)
    replayed = poscon.simulate(sc, design=design, steps=K, faults_from=out)
    assert replayed.steps == K
    assert_prefix_of(replayed, fref)
    poscon.replay(out, rerun="save")
    assert (out / "replay.rrd").stat().st_size > 0
    (out / "summary.json").unlink()  # killed before even the first summary: the arrays still read
    assert poscon.open_run(out).record is None


def test_add_faults_merges_into_the_record_and_the_sink_exactly(tmp_path, paper_run):
    """A run without a plan that finds faults records fault arrays: drops sorted and unique,
    absences of one follower merged when they touch or overlap, an open absence cut to the
    steps recorded; the sink gets each block's rows; with a plan, the rows join the plan's."""
    sc, design, T, ref = paper_run
    sink = FaultSink()
    rec, rows, done = start(sc, design, T, ref, tmp_path / "run", sink=sink)
    def link(k: int, n: int) -> list[int]:
        """[k, j, i] of the n-th link in use at step k."""
        return [k, *graph_link_rows(sc.graphs[ref.sigma[k]])[n].tolist()]

    feed(rec, ref, rows, 99, done)
    rec.add_faults(drops=np.array([link(300, 1), link(120, 0), link(300, 1)]), absent=np.array([[3, 200, 250]]))
    rec.add_faults(absent=np.array([[3, 250, 260], [3, 240, 245], [2, 2000, T + 50]]))
    rec.add_faults(drops=np.array([link(120, 0), link(119, 2)]))
    rec.add_faults()
    feed(rec, ref, rows, 1999, done)
    rec.add_faults(drops=np.array([link(2100, 3)]))
    feed(rec, ref, rows, T, done)
    rec.write(tmp_path / "run", design, {"status": "ok"}, last_complete=T, seed=None)
    want = {"fault_drops": np.array([link(119, 2), link(120, 0), link(300, 1), link(2100, 3)]),
            "fault_delays": np.zeros((0, 4), np.int64),
            "fault_absent": np.array([[2, 2000, T], [3, 200, 260]])}
    with np.load(tmp_path / "run" / "trajectory.npz") as z:
        for key, v in want.items():
            assert_array_equal(z[key], v, strict=True)
    fed = [f for f in sink.faults if f[2] is not None]
    assert_array_equal(np.concatenate([f[2].drops for f in fed]), want["fault_drops"])
    assert all(((f[2].drops[:, 0] >= f[0]) & (f[2].drops[:, 0] < f[0] + f[1])).all() for f in fed)
    spans = np.array([[2, 2000, T + 50], [3, 200, 260]])  # the sink gets an open absence uncut
    for first, n, f in sink.faults:
        touching = spans[(spans[:, 1] < first + n) & (spans[:, 2] >= first)]
        got = np.zeros((0, 3), np.int64) if f is None else f.absent
        assert_array_equal(got, touching.reshape(-1, 3), err_msg=f"block at {first}")
    # with a plan: merged with the planned rows
    plan = parse_faults([{"kind": "drop", "links": [[1, 2]], "from": 10, "to": 12}], "plan.toml", sc)
    real = realize(plan, sc, ref.sigma, None)
    r2 = Recorder(sc, 30, faults=real)
    r2.add_faults(drops=np.array([[11, 1, 2], [5, 0, 1]]))
    r2.add_faults(absent=np.array([[4, 20, 40]]))
    got = r2.fault_record.record()
    assert_array_equal(got["fault_drops"], faultlog.merge_drops(real.drops, [[5, 0, 1]]), strict=True)
    assert_array_equal(got["fault_absent"], np.array([[4, 20, 40]]), strict=True)


def test_merging_and_cutting_fault_rows():
    assert_array_equal(faultlog.merge_absent([[1, 5, 7], [1, 0, 2], [1, 2, 3], [2, 1, 4], [1, 9, 9]]),
                       np.array([[1, 0, 3], [1, 5, 7], [2, 1, 4]]), strict=True)
    assert_array_equal(faultlog.clip_absent(np.array([[1, 0, 3], [1, 5, 7]]), 2, 6),
                       np.array([[1, 2, 3], [1, 5, 6]]), strict=True)
    fr = FaultRecord()
    fr.add(drops=[[5, 1, 2], [3, 0, 1]])
    fr.forget(4)
    assert_array_equal(fr.record()["fault_drops"], np.array([[5, 1, 2]]), strict=True)
    with pytest.raises(ValueError, match="3 columns"):
        fr.add(drops=np.zeros((2, 2), np.int64))


@pytest.mark.parametrize("controller", ["state", "output"])
def test_the_summary_of_pieces_equals_the_summary_of_the_whole(controller):
    """Split at arbitrary steps, NaN in a state and a negative entry included: the same dict."""
    sc = load_scenario("paper-repaired" if controller == "output" else "paper")
    design = hand_design(sc, 0.3)
    traj = simulate(sc, design, steps=700)
    fol = dict(traj.followers)
    x = traj.followers[2].x.copy()
    x[400, 0], x[500, 1] = -1.0, np.nan
    fol[2] = type(traj.followers[2])(x=x, w=fol[2].w, y=fol[2].y, e=fol[2].e, u=fol[2].u, eta=fol[2].eta)
    traj = Trajectory(k=traj.k, sigma=traj.sigma, x0=traj.x0, y0=traj.y0, followers=fol,
                      graph_names=traj.graph_names, controller=traj.controller)
    cuts = [0, 1, 256, 257, 400, 401, 699, 701]

    def pieces():
        for a, b in zip(cuts, cuts[1:]):
            yield Trajectory(k=traj.k[a:b], sigma=traj.sigma[a:b], x0=traj.x0[a:b], y0=traj.y0[a:b],
                             followers={i: type(f)(x=f.x[a:b], w=f.w[a:b], y=f.y[a:b], e=f.e[a:b], u=f.u[a:b],
                                                   eta=None if f.eta is None else f.eta[a:b])
                                        for i, f in traj.followers.items()},
                             graph_names=traj.graph_names, controller=traj.controller)

    whole = summarize(traj, None, 1000)
    assert whole["followers"]["2"]["first_negative_step"] <= 400 and whole["followers"]["2"]["min_state"] is None
    assert summarize_pieces(pieces, None, 1000) == whole


def test_stream_record_is_a_mapping_of_the_npz_keys(tmp_path, paper_run):
    sc, design, T, ref = paper_run
    rec, rows, done = start(sc, design, T, ref, tmp_path / "run")
    feed(rec, ref, rows, 300, done)
    with StreamRecord(tmp_path / "run" / STREAM_NAME) as z:
        assert set(z) == set(ref.arrays()) and len(z) == len(ref.arrays())
        assert z.K == rec.written and "fault_drops" not in z
        with pytest.raises(KeyError):
            z["nothing"]
    with StreamRecord(tmp_path / "run" / STREAM_NAME, upto=10) as z:
        assert z.K == 10 and len(z["sigma"]) == 10 and len(z["x0"]) == 11
