"""The fingerprint of an experiment: what every process of a run must agree on.

Processes started by hand, on several hosts, read their own scenario and design files. If two of
them differ in a way that keeps every shape (another gain, another graph, another seed), each
process still runs and the sums are silently wrong. So every agent puts in its Ready the digest of
what it computes with, and the clock compares it with its own at the roll call
(``runtime.clock``), refusing the agent and naming the items that differ.

Items (each a short hex SHA-256, so a Ready stays small):

    protocol   the wire protocol version
    run        the run id
    scenario   the scenario as ``model.dump.dumps_scenario`` writes it (every matrix, graph,
               controller and fault table, exactly: floats are written with repr)
    steps      T
    seed       the seed of the initial states and of the switching signal (the scenario's when
               none is given)
    design     a follower's own gains and mu (its K1, K2, K3 bytes): the clock holds the run's
               design and compares the follower's part of it; absent for the leader
"""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from poscon.shared.model.gains import FollowerGains
    from poscon.shared.model.scenario import Scenario

DIGEST_HEX = 16
"""Hex digits kept of each item's SHA-256 (64 bits: a fingerprint against mistakes, not an
authenticator: ``--secure`` is what stops a forger)."""


def _h(*parts: bytes) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(len(p).to_bytes(8, "little"))
        h.update(p)
    return h.hexdigest()[:DIGEST_HEX]


def gains_digest(gains: FollowerGains, mu: float) -> str:
    """The ``design`` item of one follower: its gains' exact bytes and mu."""
    import numpy as np

    arrays = [np.ascontiguousarray(a, dtype="<f8") for a in (gains.K1, gains.K2, gains.K3)]
    return _h(*(a.tobytes() + repr(a.shape).encode() for a in arrays), repr(float(mu)).encode())


def experiment_digest(sc: Scenario, *, steps: int, seed: int | None, run_id: str, protocol: int,
                      gains: FollowerGains | None = None, mu: float | None = None) -> tuple[tuple[str, str], ...]:
    """The sorted (item, digest) pairs of the module docstring; ``design`` only with ``gains``."""
    from poscon.shared.model.dump import dumps_scenario

    items = {
        "protocol": _h(str(protocol).encode()),
        "run": _h(run_id.encode()),
        "scenario": _h(dumps_scenario(sc).encode()),
        "steps": _h(str(int(steps)).encode()),
        "seed": _h(str(sc.seed if seed is None else int(seed)).encode()),
    }
    if gains is not None:
        items["design"] = gains_digest(gains, sc.mu if mu is None else mu)
    return tuple(sorted(items.items()))


def differences(mine: tuple[tuple[str, str], ...], theirs: tuple[tuple[str, str], ...]) -> list[str]:
    """The items whose digests differ, or that one side lacks, sorted."""
    a, b = dict(mine), dict(theirs)
    return sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
