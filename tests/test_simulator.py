"""The reference simulator against an independent, literal implementation of the paper's equations."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_array_equal

from poscon.shared.model.graphs import adjacency, h_matrix
from poscon.shared.record.summary import summarize
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.rows import NO_INPUT, Shapes
from poscon.shared.record.trajectory import load_trajectory, save_trajectory, trajectory_from_rows
from poscon.shared.model.load import parse_scenario
from poscon.shared.model.seeded import initial_states, switching_signal
from poscon.shared.sim.simulator import run_stats, simulate

from .conftest import hand_design

AGREE = 1e-9  # the tolerance against an independent implementation


def random_scenario(seed: int, N: int, controller: str, kind: str = "periodic"):
    """A random heterogeneous scenario (not necessarily satisfying the hypotheses)."""
    rng = np.random.default_rng(seed)
    n0 = int(rng.integers(1, 4))
    perm = np.eye(n0)[rng.permutation(n0)]
    followers = []
    for i in range(1, N + 1):
        n, m = int(rng.integers(1, 4)), int(rng.integers(1, 3))
        followers.append({"id": i, "A": (rng.random((n, n)) * 0.4).tolist(), "B": rng.random((n, m)).tolist(),
                          "C": rng.random((1, n)).tolist(),
                          "K1": (-rng.random((m, n)) * 0.1).tolist(), "K3": (rng.random((n, 1)) * 0.1).tolist()})
    graphs = []
    for p in range(3):
        order = rng.permutation(np.arange(1, N + 1))
        edges = [[int(order[j]), int(order[j + 1])] for j in range(N - 1)]
        extra = [[int(a), int(b)] for a, b in rng.integers(1, N + 1, (N, 2)) if a != b]
        for a, b in extra:
            if [a, b] not in edges and [b, a] not in edges:
                edges.append([a, b])
        graphs.append({"name": f"g{p}", "edges": edges,
                       "leader": sorted({int(v) for v in rng.integers(1, N + 1, 2)})})
    sw = ({"kind": "sequence", "sequence": ["g0", "g2", "g1", "g1"], "dwell": 3} if kind == "sequence"
          else {"kind": kind, "dwell": int(rng.integers(1, 5)), "order": ["g0", "g1", "g2"]})
    data = {"name": f"rand{seed}", "steps": 60, "controller": controller, "mu": 0.1, "seed": seed,
            "initial": {"range": [0.0, 3.0]},
            "leader": {"A": perm.tolist(), "C": rng.random((1, n0)).tolist()},
            "follower": followers, "graph": graphs, "switching": sw}
    return parse_scenario(data, "test")


def literal_run(sc, design, T):
    """The paper's equations, one follower at a time, plain numpy, no poscon.laws."""
    A0 = sc.leader.A
    x0, xs = initial_states(sc)
    sig = switching_signal(sc, T)
    ids = sc.ids
    w = {i: np.zeros(sc.leader.n) for i in ids}
    x = {i: xs[i].copy() for i in ids}
    eta = {i: np.zeros(sc.follower(i).n) for i in ids}
    hist = {"x0": [x0]} | {f"x_{i}": [x[i]] for i in ids} | {f"w_{i}": [w[i]] for i in ids} | \
        {f"eta_{i}": [eta[i]] for i in ids} | {f"u_{i}": [] for i in ids}
    for k in range(T):
        a, b = adjacency(sc.graphs[sig[k]], ids)
        new = {}
        for r, i in enumerate(ids):
            f, g = sc.follower(i), design.followers[i]
            wv = b[r] * (x0 - w[i]) + sum(a[r, c] * (w[j] - w[i]) for c, j in enumerate(ids))
            z = eta[i] if sc.controller == "output" else x[i]
            u = g.K1 @ z + g.K2 @ w[i]
            new[i] = (f.A @ x[i] + f.B @ u, (f.A - g.K3 @ f.C) @ eta[i] + f.B @ u + g.K3 @ (f.C @ x[i]),
                      A0 @ w[i] + design.mu * A0 @ wv, u)
        for i in ids:
            x[i], e, w[i], u = new[i]
            if sc.controller == "output":
                eta[i] = e
            for key, v in ((f"x_{i}", x[i]), (f"w_{i}", w[i]), (f"eta_{i}", eta[i]), (f"u_{i}", u)):
                hist[key].append(v)
        x0 = A0 @ x0
        hist["x0"].append(x0)
    return {k: np.array(v) for k, v in hist.items()}


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 10**6), st.integers(1, 7), st.sampled_from(["state", "output"]),
       st.sampled_from(["periodic", "random", "sequence"]))
def test_agrees_with_literal_implementation(seed, N, controller, kind):
    sc = random_scenario(seed, N, controller, kind)
    design = hand_design(sc, mu=0.1)
    traj = simulate(sc, design)
    ref = literal_run(sc, design, sc.steps)
    assert np.abs(traj.x0 - ref["x0"]).max() <= AGREE
    assert_array_equal(traj.sigma, switching_signal(sc))
    for i in sc.ids:
        f = traj.followers[i]
        scale = 1 + np.abs(ref[f"x_{i}"]).max()
        assert np.abs(f.x - ref[f"x_{i}"]).max() <= AGREE * scale
        assert np.abs(f.w - ref[f"w_{i}"]).max() <= AGREE * scale
        assert np.abs(f.u.reshape(sc.steps, -1) - ref[f"u_{i}"]).max() <= AGREE * scale
        if controller == "output":
            assert np.abs(f.eta - ref[f"eta_{i}"]).max() <= AGREE * scale
        else:
            assert f.eta is None


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10**6), st.integers(2, 6))
def test_observer_error_is_the_compact_form(seed, N):
    """w~(k+1) = ((I_N - mu H_sigma(k)) kron A0) w~(k), w~ = col(x0 - w_i)."""
    sc = random_scenario(seed, N, "output")
    design = hand_design(sc, mu=0.1)
    traj = simulate(sc, design)
    A0 = sc.leader.A
    wt = np.stack([traj.x0 - traj.followers[i].w for i in sc.ids], axis=1).reshape(sc.steps + 1, -1)
    for k in range(sc.steps):
        H = h_matrix(sc.graphs[traj.sigma[k]], sc.ids)
        M = np.kron(np.eye(sc.N) - design.mu * H, A0)
        assert np.abs(wt[k + 1] - M @ wt[k]).max() <= 1e-12 * (1 + np.abs(wt[k]).max())


def test_record_round_trip(tmp_path, paper):
    design = hand_design(paper, 0.3)
    traj = simulate(paper, design, steps=25)
    save_trajectory(traj, tmp_path / "trajectory.npz")
    back = load_trajectory(tmp_path)
    assert back.controller == "output" and back.graph_names == ("G1", "G2")
    for key, arr in traj.arrays().items():
        assert_array_equal(back.arrays()[key], arr, err_msg=key)
    assert set(np.load(tmp_path / "trajectory.npz").files) >= {"k", "sigma", "x0", "y0", "x_1", "w_1", "y_1",
                                                               "e_1", "u_1", "eta_1"}
    assert traj.y0.shape == (26,) and traj.followers[3].u.shape == (25,) and traj.followers[3].x.shape == (26, 2)


def test_run_stats_match_the_full_record(paper):
    design = hand_design(paper, 0.3)
    traj = simulate(paper, design, steps=150)
    stats = run_stats(paper, design, steps=150)
    summ = summarize(traj)
    for r, fid in enumerate(stats.ids):
        s = summ["followers"][str(fid)]
        assert stats.min_state[r] == s["min_state"]
        assert stats.min_observer_entry[r] == s["min_observer_entry"]
        assert (None if stats.first_negative_step[r] < 0 else stats.first_negative_step[r]) == s["first_negative_step"]
        # both from record.derived, on the same bits: equal, not close
        assert stats.final_abs_error[r] == s["final_abs_error"]
        assert stats.final_observer_error[r] == s["final_observer_error"]


def test_summary_flags_negative_states(paper):
    """The published gains of followers 3 and 4 make A + B K1 negative: the summary must say so."""
    traj = simulate(paper, hand_design(paper, 0.3))
    s = summarize(traj)
    neg = {fid for fid, f in s["followers"].items() if f["first_negative_step"] is not None}
    for fid in neg:
        f = traj.followers[int(fid)]
        k = s["followers"][fid]["first_negative_step"]
        assert f.x[k].min() < -POSITIVITY_TOL and (f.x[:k] >= -POSITIVITY_TOL).all()
    assert s["positivity_ok"] == (not neg)


def recorded_rows(sc, traj) -> dict[int, np.ndarray]:
    """The simulator's trajectory as the rows followers file (``record.rows`` layout)."""
    shapes = Shapes.of(sc)
    K = traj.steps
    rows = {}
    for fid, f in traj.followers.items():
        u = np.concatenate([f.u.reshape(K, -1), np.full((1, sc.follower(fid).m), NO_INPUT)])
        eta = f.eta if shapes.output_feedback else None
        parts = shapes.row_parts(f.w, f.x, eta, f.y.reshape(K + 1, -1), u)
        rows[fid] = np.concatenate(parts, axis=-1)
        assert rows[fid].shape == (K + 1, shapes.row_width(fid))
    return rows


def test_trajectory_from_rows_and_partial_records(paper):
    """Rows as followers file them give the simulator's arrays exactly; a partial record says so."""
    design = hand_design(paper, 0.3)
    names = tuple(g.name for g in paper.graphs)
    for controller in ("output", "state"):
        sc = paper.with_changes(controller=controller)
        traj = simulate(sc, design, steps=30)
        rows = recorded_rows(sc, traj)
        full = trajectory_from_rows(Shapes.of(sc), sc.leader.C, traj.sigma, traj.x0, rows, names)
        assert full.arrays().keys() == traj.arrays().keys()
        for key, arr in traj.arrays().items():
            assert_array_equal(full.arrays()[key], arr, err_msg=key)
        part = trajectory_from_rows(Shapes.of(sc), sc.leader.C, traj.sigma, traj.x0[:13],
                                    {fid: r[:13] for fid, r in rows.items()}, names)
        assert part.steps == 12 and part.sigma.shape == (12,)
        for key, arr in part.arrays().items():
            if key not in ("graph_names", "controller"):
                want = traj.arrays()[key]
                assert_array_equal(arr, want[:12] if key == "sigma" or key.startswith("u_") else want[:13], err_msg=key)
        s = summarize(part, planned_steps=30)
        assert s["complete"] is False and s["converged"] is False and s["steps"] == 12
        assert summarize(full, planned_steps=30)["complete"] is True
