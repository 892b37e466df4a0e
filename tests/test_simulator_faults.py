"""The simulator under a fault realization: bit for bit what each follower process computes (the
laws with G = 1, its neighbour list minus the links not used, a delayed state read back, its state
held while absent), close to the paper's equations written out independently, an empty plan equal
to no plan, and a run directory that replays its recorded faults exactly. Positivity under random
drops, and a drop pattern that breaks it above the bound."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_array_equal

from poscon.shared.errors import ScenarioError
from poscon.shared.model.fault_realization import (FaultRealization, cut_record, graph_link_rows,
                                                   realization_from_arrays, realize)
from poscon.shared.model.faults import MAX_DELAY, graph_links, parse_faults
from poscon.shared.model.graphs import neighbour_table, neighbours
from poscon.shared.model.load import load_scenario
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import initial_states, switching_signal
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.rows import Shapes
from poscon.shared.record.rundir import faults_from_run_dir, read_run_dir, write_run_dir
from poscon.shared.record.trajectory import Trajectory, trajectory_from_rows
from poscon.shared.sim import laws
from poscon.shared.sim.simulator import Stepper, kept_table, run_stats, simulate
from poscon.shared.theory.design import resolve_design
from poscon.shared.theory.generate import generate_scenario

from .conftest import hand_design
from .test_faults import edges, make_scenario
from .test_simulator import AGREE, random_scenario, recorded_rows


def random_tables(rng: np.random.Generator, sc: Scenario, T: int, kinds: tuple[str, ...]) -> list[dict]:
    """A random plan of the given kinds: random links (or "all"), windows, parameters."""
    links = sorted(graph_links(sc))
    out = []
    for kind in kinds:
        if kind in ("crash", "freeze"):
            t = {"kind": kind, "agent": int(rng.choice(sc.ids)), "step": int(rng.integers(0, T))}
            if kind == "freeze":
                t["seconds"] = 0.5
            elif rng.random() < 0.7:
                t["restart_after"] = int(rng.integers(1, T // 2 + 1))
            out.append(t)
            continue
        pick = rng.random(len(links)) < 0.5
        t = {"kind": kind, "links": "all" if rng.random() < 0.3 or not pick.any() else
             [list(a) for a, keep in zip(links, pick) if keep]}
        start = int(rng.integers(0, T // 2))
        t.update({"from": start, "to": int(rng.integers(start + 1, T + 5))})
        if kind == "bernoulli":
            t["p"] = float(rng.uniform(0.0, 0.8))
        elif kind == "gilbert":
            t.update(p_enter=float(rng.uniform(0.05, 0.5)), p_exit=float(rng.uniform(0.1, 0.9)))
        elif kind == "delay":
            t["d"] = int(rng.integers(1, MAX_DELAY + 1))
        out.append(t)
    return out


EVERY_KIND = ("drop", "bernoulli", "gilbert", "delay", "crash", "crash", "freeze")


def realized(sc: Scenario, T: int, tables: list[dict], seed: int | None = None) -> FaultRealization:
    return realize(parse_faults(tables, "plan.toml", sc), sc, switching_signal(sc, T, seed), seed)


def agent_run(sc: Scenario, design, T: int, real: FaultRealization) -> dict[str, np.ndarray]:
    """What each follower process computes under ``real``, one follower at a time with the laws
    (G = 1): its neighbours of graph sigma(k) in ``graphs.neighbours`` order without the links not
    used at k, each value w_j(k - d) (x0(k - d) for the leader) for a delay d (0 if none), and its
    state held while absent (u recorded as NaN). The spec the distributed run must meet."""
    A0, mu, of = np.ascontiguousarray(sc.leader.A), float(design.mu), sc.controller == "output"
    x0, xs = initial_states(sc)
    shapes = Shapes.of(sc)
    fb, row, cut = {}, {}, {}
    for f in sc.followers:
        g = design.for_follower(f.id)
        K3 = g.K3 if of else np.zeros((f.n, f.q))
        fb[f.id] = laws.FollowerBatch.stack([(f.A, f.B, f.C, g.K1, g.K2, K3)], of)
        cut[f.id] = shapes.row_slices(f.id)
        row[f.id] = np.zeros((1, shapes.row_width(f.id)))  # [w | x | eta | y | u]: w(0) = eta(0) = 0
        row[f.id][0, cut[f.id].x] = xs[f.id]
    lead, past = [x0[None].copy()], [{i: row[i][:, cut[i].w].copy() for i in sc.ids}]
    rec: dict[str, list] = {key: [] for i in sc.ids for key in (f"x_{i}", f"w_{i}", f"eta_{i}", f"y_{i}", f"u_{i}")}
    for k in range(T + 1):
        for i in sc.ids:
            laws.follower_emit(fb[i], row[i][:, :fb[i].head], out=row[i][:, fb[i].head:])
        absent = set(real.absent_at(k).tolist()) if k < T else set()
        for i in sc.ids:
            r, c = row[i][0], cut[i]
            for key in ("x", "w", "eta", "y"):
                part = getattr(c, key)  # eta is None under state feedback
                rec[f"{key}_{i}"].append(np.zeros(0) if part is None else r[part].copy())
            if k < T:
                rec[f"u_{i}"].append(np.full_like(r[c.u], np.nan) if i in absent else r[c.u].copy())
        if k == T:
            break
        g = sc.graphs[real.sigma[k]]
        dropped = {(j, i) for j, i in real.dropped(k).tolist()}
        delay = {(j, i): d for j, i, d in real.delayed(k).tolist()}
        new = {}
        for i in sc.ids:
            if i in absent:
                new[i] = row[i]
                continue
            nb = [j for j in neighbours(g, i) if (j, i) not in dropped]
            vals = [lead[k - delay.get((j, i), 0)] if j == 0 else past[k - delay.get((j, i), 0)][j] for j in nb]
            w = row[i][:, cut[i].w]
            wv = laws.consensus_term(w, vals) if nb else np.zeros_like(w)
            new[i] = laws.follower_step(fb[i], A0, mu, row[i], wv)
        row = new
        past.append({i: row[i][:, cut[i].w].copy() for i in sc.ids})
        lead.append(laws.leader_step(A0, lead[k]))
    out = {key: np.array(v) for key, v in rec.items()}
    out["x0"] = np.concatenate(lead)
    return out


def assert_run_is(traj: Trajectory, want: dict[str, np.ndarray], sc: Scenario) -> None:
    assert_array_equal(traj.x0, want["x0"])
    for i in sc.ids:
        f = traj.followers[i]
        for key in ("x", "w", "y", "u") + (("eta",) if sc.controller == "output" else ()):
            got = getattr(f, key)
            assert_array_equal(got, want[f"{key}_{i}"].reshape(got.shape), err_msg=f"{key}_{i}")


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10**6), st.integers(1, 7), st.sampled_from(["state", "output"]),
       st.sampled_from(["periodic", "random"]))
def test_bit_for_bit_what_each_follower_computes(seed, N, controller, kind):
    sc = random_scenario(seed, N, controller, kind)
    design = hand_design(sc, mu=0.1)
    T = 60
    real = realized(sc, T, random_tables(np.random.default_rng(seed), sc, T, EVERY_KIND))
    traj = simulate(sc, design, T, faults=real)
    assert_run_is(traj, agent_run(sc, design, T, real), sc)
    for key, arr in real.arrays().items():
        assert_array_equal(traj.faults[key], arr)


def literal_run(sc: Scenario, design, T: int, real: FaultRealization) -> dict[str, np.ndarray]:
    """The paper's equations under the effective graphs, plain numpy (no poscon.laws): w_i(k+1) =
    A0 w_i + mu A0 sum_{j used} (w_j(k - d_ij) - w_i(k)); an absent follower keeps its state."""
    A0 = sc.leader.A
    x0, xs = initial_states(sc)
    X0, W = [x0], [{i: np.zeros(sc.leader.n) for i in sc.ids}]
    x, eta = dict(xs), {i: np.zeros(sc.follower(i).n) for i in sc.ids}
    hist = {f"{k}_{i}": [] for i in sc.ids for k in ("x", "eta")}
    for k in range(T + 1):
        for i in sc.ids:
            hist[f"x_{i}"].append(x[i])
            hist[f"eta_{i}"].append(eta[i])
        if k == T:
            break
        g = real.effective_graph(sc, k)
        delay = {(j, i): d for j, i, d in real.delayed(k).tolist()}
        absent = set(real.absent_at(k).tolist())
        w, nw = W[k], {}
        for i in sc.ids:
            f, gi = sc.follower(i), design.followers[i]
            if i in absent:
                nw[i] = w[i]
                continue
            heard = [(0, X0[k - delay.get((0, i), 0)])] if i in g.leader else []
            heard += [(j, W[k - delay.get((j, i), 0)][j]) for j, r in g.arcs if r == i]
            wv = sum((v - w[i] for _, v in heard), np.zeros(sc.leader.n))
            z = eta[i] if sc.controller == "output" else x[i]
            u = gi.K1 @ z + gi.K2 @ w[i]
            nw[i] = A0 @ w[i] + design.mu * A0 @ wv
            x[i], eta[i] = f.A @ x[i] + f.B @ u, ((f.A - gi.K3 @ f.C) @ eta[i] + f.B @ u + gi.K3 @ (f.C @ x[i])
                                                  if sc.controller == "output" else eta[i])
        W.append(nw)
        X0.append(A0 @ X0[k])
    out = {key: np.array(v) for key, v in hist.items()}
    out |= {f"w_{i}": np.array([W[k][i] for k in range(T + 1)]) for i in sc.ids}
    out["x0"] = np.array(X0)
    return out


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10**6), st.integers(1, 6), st.sampled_from(["state", "output"]))
def test_agrees_with_the_equations_written_out(seed, N, controller):
    sc = random_scenario(seed, N, controller, "random")
    design = hand_design(sc, mu=0.1)
    T = 50
    real = realized(sc, T, random_tables(np.random.default_rng(seed + 1), sc, T, EVERY_KIND))
    traj = simulate(sc, design, T, faults=real)
    ref = literal_run(sc, design, T, real)
    assert np.abs(traj.x0 - ref["x0"]).max() <= AGREE * (1 + np.abs(ref["x0"]).max())
    for i in sc.ids:
        f = traj.followers[i]
        for key in ("x", "w") + (("eta",) if controller == "output" else ()):
            want = ref[f"{key}_{i}"]
            assert np.abs(getattr(f, key) - want).max() <= AGREE * (1 + np.abs(want).max()), (key, i)


def test_an_empty_plan_is_the_run_without_faults(paper):
    design = hand_design(paper, 0.3)
    T = 120
    none = realize(parse_faults([], "plan.toml", paper), paper, switching_signal(paper, T))
    # a plan whose only fault acts on no step of the run also changes nothing
    late = realized(paper, T, [{"kind": "bernoulli", "links": "all", "p": 0.9, "from": T + 3}])
    base = simulate(paper, design, T)
    assert base.faults is None
    for real in (none, late):
        traj = simulate(paper, design, T, faults=real)
        for key, arr in base.arrays().items():
            assert_array_equal(traj.arrays()[key], arr, err_msg=key)
        assert all(len(a) == 0 for a in traj.faults.values())
        a, b = run_stats(paper, design, T), run_stats(paper, design, T, faults=real)
        for field in ("min_state", "first_negative_step", "min_observer_entry", "final_abs_error",
                      "final_observer_error"):
            assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_run_stats_under_faults_match_the_full_record(paper):
    design = hand_design(paper, 0.3)
    T = 150
    real = realized(paper, T, random_tables(np.random.default_rng(4), paper, T, EVERY_KIND))
    traj, stats = simulate(paper, design, T, faults=real), run_stats(paper, design, T, faults=real)
    for r, fid in enumerate(stats.ids):
        f = traj.followers[fid]
        assert stats.min_state[r] == f.x.min() and stats.min_observer_entry[r] == f.w.min()
        assert stats.final_observer_error[r] == np.linalg.norm(traj.x0[-1] - f.w[-1])


def test_an_absent_follower_holds_its_state_and_applies_no_input(paper):
    design = hand_design(paper, 0.3)
    T = 40
    real = realized(paper, T, [{"kind": "crash", "agent": 3, "step": 10, "restart_after": 7},
                               {"kind": "crash", "agent": 1, "step": 30}])
    traj = simulate(paper, design, T, faults=real)
    assert_array_equal(real.absent, [[1, 30, 40], [3, 10, 17]])
    f = traj.followers[3]
    for key in ("x", "w", "eta", "y"):
        a = getattr(f, key)
        assert_array_equal(a[10:18], np.repeat(a[10:11], 8, axis=0), err_msg=key)  # steps 10..17 hold
        assert not np.array_equal(a[18], a[17]) and not np.array_equal(a[10], a[9]), key
    assert np.isnan(f.u[10:17]).all() and not np.isnan(f.u[:10]).any() and not np.isnan(f.u[17:]).any()
    assert np.isnan(traj.followers[1].u[30:]).all()
    # nobody hears 3 while it is absent: up to its return the others see the run where its links
    # are dropped by hand (3 itself then keeps stepping)
    links3 = [[j, i] for j, i in sorted(graph_links(paper)) if 3 in (j, i)]
    by_hand = realized(paper, T, [{"kind": "drop", "links": links3, "from": 10, "to": 17},
                                  {"kind": "crash", "agent": 1, "step": 30}])
    other = simulate(paper, design, T, faults=by_hand)
    for i in (2, 4, 5):
        assert_array_equal(other.followers[i].w[:18], traj.followers[i].w[:18])


def test_a_delayed_link_reads_the_state_d_steps_back():
    """Follower 2 hears only 1 (1 hears the leader): w_2(k+1) = A0 [(1 - mu) w_2(k) + mu w_1(k - d)]."""
    sc = make_scenario(2, [([(1, 2)], [1])])
    design = hand_design(sc, mu=0.25)
    T, d = 30, 5
    real = realized(sc, T, [{"kind": "delay", "links": [[1, 2]], "d": d, "from": 3, "to": 20}])
    w1, w2 = (simulate(sc, design, T, faults=real).followers[i].w for i in (1, 2))
    A0 = sc.leader.A
    for k in range(T):
        lag = min(d, k) if 3 <= k < 20 else 0
        want = A0 @ ((1 - 0.25) * w2[k] + 0.25 * w1[k - lag])
        assert np.abs(w2[k + 1] - want).max() <= 1e-12 * (1 + np.abs(want).max()), k


def test_the_effective_tables_are_the_neighbour_tables_of_the_effective_graphs():
    sc = generate_scenario(40, seed=3, violate="bidirected", n_graphs=3)
    T = 30
    real = realized(sc, T, [{"kind": "bernoulli", "links": "all", "p": 0.4},
                            {"kind": "crash", "agent": 7, "step": 5, "restart_after": 9}])
    st_ = Stepper(sc, hand_design(sc, 0.01), faults=real)
    f = st_.faults
    for k in range(T):
        p = int(real.sigma[k])
        mine = f._table(p, k).table
        want = neighbour_table(real.effective_graph(sc, k), st_.order)
        for name in ("perm", "inverse", "flat"):
            assert_array_equal(getattr(mine, name), getattr(want, name), err_msg=f"{k} {name}")
        assert mine.bounds == want.bounds
    full = kept_table(*(np.zeros(0, np.int64),) * 2, np.zeros(0, bool), 3).table  # no link at all
    assert full.flat.size == 0 and full.bounds == () and sorted(full.perm.tolist()) == [0, 1, 2]


def test_a_realization_for_another_run_is_rejected(paper):
    design = hand_design(paper, 0.3)
    real = realized(paper, 50, [{"kind": "drop", "links": "all", "from": 3, "to": 5}])
    with pytest.raises(ScenarioError, match="covers 50 steps, the run has 60"):
        simulate(paper, design, 60, faults=real)
    sc = paper.with_changes(switching=dataclasses.replace(paper.switching, dwell=7))
    with pytest.raises(ScenarioError, match="another switching signal"):
        simulate(sc, design, 50, faults=real)


# ---- the record: trajectory.npz, partial records, --faults-from ------------------------------

def test_replay_from_the_run_directory_is_bit_for_bit(tmp_path):
    base = generate_scenario(7, seed=11, switching="random", violate="bidirected")
    rng = np.random.default_rng(5)
    plan = parse_faults(random_tables(rng, base, 80, EVERY_KIND), "plan.toml", base)
    sc = base.replace(faults=plan)  # the plan travels in the run directory's scenario.toml
    design = resolve_design(sc)
    T, seed = 80, 9
    real = realize(sc.faults, sc, switching_signal(sc, T, seed), seed)
    assert len(real.drops) and len(real.delays) and len(real.absent)
    traj = simulate(sc, design, T, seed=seed, faults=real)
    write_run_dir(tmp_path, sc, design, traj, seed=seed)
    sc2, d2, back = read_run_dir(tmp_path)
    assert sc2.faults.faults == plan.faults
    for key, arr in traj.arrays().items():
        assert_array_equal(back.arrays()[key], arr, err_msg=key)
    sig = switching_signal(sc2, T)
    again = faults_from_run_dir(tmp_path, sc2, sig)
    replay = simulate(sc2, d2, T, faults=again)
    for key, arr in traj.arrays().items():
        assert_array_equal(replay.arrays()[key], arr, err_msg=key)
    # the plan in scenario.toml, drawn again from the written seed, is the recorded realization
    for key, arr in realize(sc2.faults, sc2, sig).arrays().items():
        assert_array_equal(arr, real.arrays()[key])
    # a replay of the first steps only
    head = faults_from_run_dir(tmp_path, sc2, sig[:33])
    short = simulate(sc2, d2, 33, faults=head)
    assert_array_equal(short.followers[3].w, traj.followers[3].w[:34])
    as_run = str(tmp_path / "scenario.toml")  # both errors point at the scenario as run
    with pytest.raises(ScenarioError, match="recorded 80 steps") as e:
        faults_from_run_dir(tmp_path, sc2, np.zeros(81, np.int64))
    assert as_run in str(e.value) and "--steps 80" in str(e.value)
    with pytest.raises(ScenarioError, match="not the same switching signal") as e:
        faults_from_run_dir(tmp_path, sc2, (sig + 1) % len(sc2.graphs))
    assert as_run in str(e.value)


def test_a_run_without_faults_replays_with_none(tmp_path, paper):
    design = hand_design(paper, 0.3)
    traj = simulate(paper, design, 20)
    write_run_dir(tmp_path, paper, design, traj)
    real = faults_from_run_dir(tmp_path, paper, traj.sigma)
    assert real.T == 20 and not len(real.drops) and not real.has_delays and not real.has_absence


def test_a_partial_record_keeps_the_faults_of_its_steps(paper):
    design = hand_design(paper, 0.3)
    T, K = 60, 25
    real = realized(paper, T, random_tables(np.random.default_rng(8), paper, T, EVERY_KIND))
    traj = simulate(paper, design, T, faults=real)
    rows = recorded_rows(paper, traj)
    part = trajectory_from_rows(Shapes.of(paper), paper.leader.C, traj.sigma, traj.x0[:K + 1],
                                {fid: r[:K + 1] for fid, r in rows.items()}, traj.graph_names, faults=traj.faults)
    for key, arr in cut_record(traj.faults, K).items():
        assert_array_equal(part.faults[key], arr)
    assert (part.faults["fault_drops"][:, 0] < K).all() and (part.faults["fault_absent"][:, 2] <= K).all()
    head = realization_from_arrays(part.faults, paper, part.sigma)
    again = simulate(paper, design, K, faults=head)
    for key, arr in part.arrays().items():
        assert_array_equal(again.arrays()[key], arr, err_msg=key)


# ---- positivity (issue 11): a property test, and the witness that it can fail --------------

def assert_states_nonnegative(traj: Trajectory) -> None:
    for fid, f in traj.followers.items():
        for key in ("w", "x", "eta"):
            a = getattr(f, key)
            if a is not None:
                assert a.min() >= -POSITIVITY_TOL, f"follower {fid}: {key} = {a.min()}"


def random_masks(sc: Scenario, T: int, share: float, rng: np.random.Generator, seed: int | None = None):
    """A realization dropping each link in use with probability ``share`` at each step."""
    sigma = switching_signal(sc, T, seed)
    rows = []
    for k in range(T):
        L = graph_link_rows(sc.graphs[sigma[k]])
        rows += [[k, j, i] for j, i in L[rng.random(len(L)) < share].tolist()]
    return realization_from_arrays({"fault_drops": np.array(rows, np.int64).reshape(-1, 3)}, sc, sigma)


@pytest.fixture(scope="module")
def admissible():
    """paper-repaired and a generated scenario with their designs (every hypothesis holds)."""
    out = []
    for sc in (load_scenario("paper-repaired"), generate_scenario(8, seed=3)):
        out.append((sc, resolve_design(sc)))
    return out


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 1.0), st.floats(0.02, 1.0), st.booleans())
def test_states_stay_nonnegative_under_random_drops_within_the_bound(admissible, seed, share, mu_frac, plan):
    rng = np.random.default_rng(seed)
    for sc, design in admissible:
        bound = 1.0 / max(len(neighbours(g, i)) for g in sc.graphs for i in sc.ids)
        d = dataclasses.replace(design, mu=mu_frac * bound)
        T = 120
        real = (realized(sc, T, random_tables(rng, sc, T, EVERY_KIND)) if plan else random_masks(sc, T, share, rng))
        assert_states_nonnegative(simulate(sc, d, T, faults=real))


def test_above_the_bound_a_drop_pattern_makes_w_negative():
    """Star: 1 hears the leader and 2, 3, 4 (they hear 1), (H)_11 = 4, bound 1/4. Drop 1 <-> 2, 3, 4
    until step K: w_1 -> x0 while w_2..4 stay 0; then every link returns and w_1(K+1) = A0 [(1 -
    4 mu) w_1 + mu x0 + ...] < 0 for mu = 0.45. The property check above fails on this run."""
    sc, K = make_scenario(4, [(edges((1, 2), (1, 3), (1, 4)), [1])]), 60
    plan = [{"kind": "drop", "links": [[2, 1], [3, 1], [4, 1]], "both": True, "to": K}]
    real = realized(sc, K + 5, plan)
    traj = simulate(sc, hand_design(sc, 0.45), K + 5, faults=real)
    assert traj.followers[1].w[K + 1].min() < -0.1
    with pytest.raises(AssertionError, match="follower 1: w"):
        assert_states_nonnegative(traj)
    assert_states_nonnegative(simulate(sc, hand_design(sc, 0.25), K + 5, faults=real))  # at the bound: fine


def test_a_scenarios_own_plan_is_realized_for_its_run(paper):
    from poscon.shared.model.fault_realization import realize_scenario

    assert realize_scenario(paper) is None
    sc = paper.replace(faults=parse_faults([{"kind": "bernoulli", "links": "all", "p": 0.3}], "p.toml", paper))
    real = realize_scenario(sc, 50, 7)
    want = realize(sc.faults, sc, switching_signal(sc, 50, 7), 7)
    assert real.T == 50 and len(real.drops)
    assert_array_equal(real.drops, want.drops)
