"""Shared fixtures. Scenarios built here are small and not in the repo."""

from __future__ import annotations

import signal

import numpy as np
import pytest

from poscon.shared.model.gains import Design, FollowerGains
from poscon.shared.model.load import load_scenario
from poscon.shared.model.scenario import Scenario

# A shell without job control starts a background command (`pytest &`, `nohup ... &`) with SIGINT
# ignored, and an ignored signal stays ignored across exec: every process the Ctrl-C tests start
# would then never see its SIGINT. A handler of our own is reset to the default by exec.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def regulator_lstsq(sc: Scenario, fid: int) -> tuple[np.ndarray, np.ndarray]:
    """X, U by least squares on the Kronecker form (an independent route from shared.regulator)."""
    f = sc.follower(fid)
    A0, C0 = sc.leader.A, sc.leader.C
    n, m, n0, q = f.n, f.m, sc.leader.n, f.q
    M = np.block([[np.kron(np.eye(n0), f.A) - np.kron(A0.T, np.eye(n)), np.kron(np.eye(n0), f.B)],
                  [np.kron(np.eye(n0), f.C), np.zeros((n0 * q, n0 * m))]])
    rhs = np.concatenate([np.zeros(n * n0), C0.reshape(-1, order="F")])
    z = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return z[: n * n0].reshape((n, n0), order="F"), z[n * n0:].reshape((m, n0), order="F")


def hand_design(sc: Scenario, mu: float, K1: dict[int, np.ndarray] | None = None,
                K3: dict[int, np.ndarray] | None = None) -> Design:
    """Gains given by hand (default zero), K2 = U - K1 X: no solver involved."""
    out = {}
    for f in sc.followers:
        X, U = regulator_lstsq(sc, f.id)
        k1 = (K1 or {}).get(f.id, f.K1 if f.K1 is not None else np.zeros((f.m, f.n)))
        k3 = (K3 or {}).get(f.id, f.K3 if f.K3 is not None else np.zeros((f.n, f.q)))
        out[f.id] = FollowerGains(f.id, k1, U - k1 @ X, k3, X, U, "given")
    return Design(mu=mu, followers=out)


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario("paper")
