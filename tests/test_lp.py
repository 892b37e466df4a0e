"""``theory.lp.linprog`` (scipy's HiGHS without importing scipy.optimize) gives what
``scipy.optimize.linprog`` gives, bit for bit; and the small-N spectra need no scipy at all."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import linprog as scipy_linprog

from poscon.shared.model.graphs import h_sparse
from poscon.shared.model.load import load_scenario
from poscon.shared.theory import lp
from poscon.shared.theory.checks import run_checks
from poscon.shared.theory.design import resolve_design
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.theory.stepsize import graph_spectrum

TOL = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def random_lp(rng: np.random.Generator, trial: int) -> dict:
    n = int(rng.integers(1, 8))
    m = int(rng.integers(0, 10))
    me = int(rng.integers(0, 3))
    A = rng.normal(size=(m, n)) * (rng.random((m, n)) < 0.7) if m else None
    if A is not None and trial % 5 == 0:
        A = sp.csr_matrix(A)
    return dict(c=rng.normal(size=n) if trial % 3 else np.ones(n), A_ub=A, b_ub=rng.normal(size=m) if m else None,
                A_eq=rng.normal(size=(me, n)) if me else None, b_eq=rng.normal(size=me) if me else None,
                bounds=[(float(rng.choice([0.0, -1.0, 1.0])) if rng.random() < .8 else None,
                         None if rng.random() < .7 else 3.0) for _ in range(n)],
                method=("highs", "highs-ds", "highs-ipm")[trial % 3], options=TOL if trial % 2 else {})


def test_the_binding_is_loaded():
    assert lp._core() is not None  # else every LP silently takes the slow path


def test_random_lps_equal_scipy_bit_for_bit():
    rng = np.random.default_rng(0)
    statuses = set()
    for trial in range(300):
        kw = random_lp(rng, trial)
        ref = scipy_linprog(**kw)
        got = lp.linprog(**kw)
        statuses.add(ref.status)
        assert got.status == ref.status, (trial, ref.message, got.message)
        if ref.x is None:
            assert got.x is None
        else:
            np.testing.assert_array_equal(got.x, ref.x)
            assert got.fun == ref.fun
    assert statuses >= {0, 2, 3}  # optimal, infeasible and unbounded cases all compared


@pytest.mark.parametrize("name", ["paper", "paper-repaired", "paper-copositive", "generated"])
def test_checks_and_designs_are_the_same_with_scipy_linprog(name, monkeypatch):
    sc = generate_scenario(12, seed=5) if name == "generated" else load_scenario(name)
    fast_report, fast_design = run_checks(sc).to_json(), resolve_design(sc)
    monkeypatch.setattr(lp, "_core", lambda: None)  # every LP through scipy.optimize.linprog
    slow_report, slow_design = run_checks(sc).to_json(), resolve_design(sc)
    assert json.dumps(fast_report) == json.dumps(slow_report)
    for fid, g in fast_design.followers.items():
        h = slow_design.followers[fid]
        for key in ("K1", "K2", "K3", "X", "U"):
            np.testing.assert_array_equal(getattr(g, key), getattr(h, key))


def test_a_check_loads_no_scipy_optimize_and_scipy_optimize_still_works_after():
    code = """
import json, sys
from poscon.shared.model.load import load_scenario
from poscon.shared.theory.checks import run_checks
from poscon.shared.theory import lp
report = run_checks(load_scenario("paper"))
before = sorted(m for m in sys.modules if m.split(".")[0] in ("cvxpy", "matplotlib") or m == "scipy.optimize")
from scipy.optimize import linprog
kw = dict(c=[1.0, 2.0], A_ub=[[-1.0, -1.0]], b_ub=[-1.0], bounds=[(0, None)] * 2, method="highs")
a, b = linprog(**kw), lp.linprog(**kw)
print(json.dumps({"before": before, "same": a.x.tolist() == b.x.tolist(), "ok": report.ok}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res == {"before": [], "same": True, "ok": False}


@pytest.mark.parametrize("name", ["paper", "paper-repaired", "one-way"])
def test_small_graph_spectra_equal_the_sparse_computation(name):
    sc = generate_scenario(9, seed=2, violate="bidirected") if name == "one-way" else load_scenario(name)
    symmetric = []
    for g in sc.graphs:
        s = graph_spectrum(g, sc.ids)
        H = h_sparse(g, sc.ids)
        sym = (H - H.T).count_nonzero() == 0
        ev = np.linalg.eigvalsh((H if sym else (H + H.T) * 0.5).toarray())
        assert (s.lambda_min, s.lambda_max, s.max_diag, s.symmetric) == \
            (float(ev[0]), float(ev[-1]), float(H.diagonal().max()), bool(sym))
        symmetric.append(s.symmetric)
    assert all(symmetric) == (name != "one-way")
