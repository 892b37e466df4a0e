"""The recorder of a distributed run: rows stored as they arrive, fed to the sink, written out."""

from __future__ import annotations

import json

import numpy as np
import pytest

from poscon.coordinator.runtime.recorder import CHUNK, Recorder
from poscon.shared.model.load import load_scenario
from poscon.shared.record.rows import Shapes
from poscon.shared.sim.simulator import simulate
from tests.conftest import hand_design
from tests.memory_run import assert_prefix_of


class CollectingSink:
    """Keeps a copy of every block (what a sink must do with the views it is handed)."""

    def __init__(self) -> None:
        self.blocks: list[tuple[int, np.ndarray, np.ndarray, dict[int, np.ndarray]]] = []

    def log_block(self, first, sigma, x0, rows) -> None:
        self.blocks.append((first, np.array(sigma), np.array(x0), {f: np.array(r) for f, r in rows.items()}))


def record_rows(sc, traj) -> dict[int, np.ndarray]:
    """The rows each follower files for steps 0..T (``record.rows`` layout); u(T) as a follower
    computes it (finite), which the record does not keep."""
    sh = Shapes.of(sc)
    out = {}
    for fid, f in traj.followers.items():
        u = f.u.reshape(len(f.u), -1)
        u = np.vstack([u, np.ones((1, u.shape[1]))])
        y = f.y.reshape(len(f.y), -1)
        out[fid] = np.concatenate(sh.row_parts(f.w, f.x, f.eta, y, u), axis=1)
    return out


def feed(rec: Recorder, ref, rows: dict, upto: int, done: dict, rng: np.random.Generator, stride: int = 0) -> None:
    """Blocks of 1..256 steps from every agent (the leader 0 and ``rows``' followers), out of step
    with each other, until steps 0..upto are in (``done``: steps each agent has sent so far);
    ``completed`` whenever more than ``stride`` new steps are complete, and at ``upto``."""
    T, told = len(ref.sigma), min(done.values()) - 1
    while min(done.values()) <= upto:
        for a in done:
            if done[a] <= upto:
                S = min(int(rng.integers(1, 257)), T + 1 - done[a])
                if a == 0:
                    rec.add_leader(done[a], ref.x0[done[a]:done[a] + S])
                else:
                    rec.add_rows(a, done[a], rows[a][done[a]:done[a] + S])
                done[a] += S
        complete = min(min(done.values()) - 1, upto)
        if complete - told > stride or complete == upto:
            rec.completed(complete)
            told = complete


@pytest.fixture(scope="module")
def paper_run():
    sc = load_scenario("paper")
    design = hand_design(sc, 0.3)
    T = 2 * CHUNK + 300
    return sc, design, T, simulate(sc, design, steps=T)


def test_rows_in_blocks_of_any_size_give_the_simulators_record_and_feed(paper_run):
    """Blocks of 1..256 steps, leader and followers out of step with each other, completion
    announced in uneven strides: the sink gets every step once, in order, each block inside one
    chunk, u NaN and sigma -1 at step T only; the trajectory equals the simulator's exactly."""
    sc, design, T, ref = paper_run
    rows = record_rows(sc, ref)
    sink = CollectingSink()
    rec = Recorder(sc, T, sink)
    rec.granted(0, ref.sigma)
    feed(rec, ref, rows, T, {a: 0 for a in (0, *rows)}, np.random.default_rng(5), stride=37)
    firsts = [b[0] for b in sink.blocks]
    sizes = [len(b[1]) for b in sink.blocks]
    assert firsts[0] == 0 and all(f + s == g for f, s, g in zip(firsts, sizes, firsts[1:]))
    assert firsts[-1] + sizes[-1] == T + 1
    assert all(f // CHUNK == (f + s - 1) // CHUNK for f, s in zip(firsts, sizes))
    sigma = np.concatenate([b[1] for b in sink.blocks])
    np.testing.assert_array_equal(sigma, np.append(ref.sigma, -1))
    np.testing.assert_array_equal(np.concatenate([b[2] for b in sink.blocks]), ref.x0)
    u = Shapes.of(sc).row_slices
    for fid, r in rows.items():
        fed = np.concatenate([b[3][fid] for b in sink.blocks])
        np.testing.assert_array_equal(fed[:T], r[:T])
        assert np.isnan(fed[T, u(fid).u]).all()
        np.testing.assert_array_equal(np.delete(fed[T], np.arange(fed.shape[1])[u(fid).u]),
                                      np.delete(r[T], np.arange(r.shape[1])[u(fid).u]))
    assert_prefix_of(rec.trajectory(T), ref)
    for K in (0, 1, CHUNK - 1, CHUNK, CHUNK + 5):  # partial records: the first steps
        assert_prefix_of(rec.trajectory(K), ref)


def test_memory_follows_the_steps_recorded_not_the_steps_planned():
    sc = load_scenario("paper")
    rec = Recorder(sc, 10**9)
    assert len(rec.rows[1].chunks) == 0 and len(rec.sigma.chunks) == 1  # sigma(T) = -1 only
    rec.add_rows(1, 0, np.zeros((10, Shapes.of(sc).row_width(1))))
    assert len(rec.rows[1].chunks) == 1


def test_a_sink_that_raises_is_fed_no_more_and_named(paper_run):
    sc, _, _, ref = paper_run

    class Broken:
        calls = 0

        def log_block(self, *a) -> None:
            Broken.calls += 1
            raise RuntimeError("boom")

    rec = Recorder(sc, 10, Broken())
    rec.granted(0, ref.sigma[:10])
    rec.add_leader(0, ref.x0[:11])
    for fid, r in record_rows(sc, ref).items():
        rec.add_rows(fid, 0, r[:11])
    rec.completed(3)
    rec.completed(10)
    assert Broken.calls == 1 and rec.sink is None
    assert rec.sink_error == "the Rerun sink failed at step 0: RuntimeError: boom"
    assert rec.fed == 10


def test_no_complete_step_writes_the_summary_alone(tmp_path, paper_run):
    sc, design, _, _ = paper_run
    rec = Recorder(sc, 50)
    rec.write(tmp_path / "run", design, {"status": "aborted"}, last_complete=-1, seed=None)
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["summary.json"]
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s == {"scenario": "paper", "steps": 0, "planned_steps": 50, "complete": False, "status": "aborted"}
