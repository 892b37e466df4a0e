"""Scale on one machine (issue 13, CI part): 50 follower processes in router mode, T = 300, equal
to the in-process simulator bit for bit, the whole ``poscon run`` within a minute on this 2-core
machine. The N = 100 figures are a benchmark script: tests/benchmarks/bench_scale.py.
"""

from __future__ import annotations

import os
import subprocess
import time

import numpy as np
import pytest

from poscon.shared.model.load import load_scenario
from tests.test_runtime import CLI, assert_exact, launch, summary

pytestmark = pytest.mark.slow

N, T, SEED = 50, 300, 5
WALL_LIMIT = 60.0
"""Seconds the whole run (launch, roll call, 300 steps, record, teardown) may take (issue 13)."""


def test_fifty_followers_in_router_mode_equal_the_simulator_within_a_minute(tmp_path):
    path = tmp_path / "gen50.toml"
    cp = subprocess.run(CLI + ["generate", str(N), "--seed", "3", "--switching", "random", "--dwell", "4",
                               "-o", str(path)], capture_output=True, text=True, timeout=120)
    assert cp.returncode == 0, cp.stderr
    t0 = time.monotonic()
    # a generous deadline: a step starved by a loaded machine is not what this test is about
    cp, out, _ = launch(tmp_path, str(path), "--mode", "router", "--steps", str(T), "--seed", str(SEED),
                        "--deadline", "10")
    elapsed = time.monotonic() - t0
    assert cp.returncode == 0, cp.stderr
    s = summary(out)
    assert s["status"] == "ok" and s["dropped"]["total"] == {}
    assert s["runtime"]["last_complete_step"] == T and s["runtime"]["agents"] == N + 1
    assert s["runtime"]["mode"] == "router"
    assert len(set(np.load(out / "trajectory.npz")["sigma"].tolist())) > 1, "no switching happened"
    assert_exact(out, load_scenario(path), seed=SEED)
    assert elapsed < WALL_LIMIT, (f"{N} followers, {T} steps took {elapsed:.1f} s "
                                  f"(load average {os.getloadavg()[0]:.1f}; start-up is most of it)")
