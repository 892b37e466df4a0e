"""The gains and step size a run uses (``design.json``), as frozen records. numpy only.

Agent processes read their part of ``design.json`` through this module, so they never import the
solvers (scipy, cvxpy) that ``design`` needs to compute it.

``design.json``::

    {"mu": 0.3, "controller": "output", "method": "lp", "P0": [1, 1, 1],
     "followers": {"1": {"K1": [[..]], "K2": [[..]], "K3": [[..]], "X": [[..]], "U": [[..]],
                         "source": "designed" | "given"}, ...}}
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from poscon.shared import atomic
from poscon.shared.errors import ScenarioError
from poscon.shared.model import fields
from poscon.shared.model.scenario import Scenario


@dataclass(frozen=True, eq=False)
class FollowerGains:
    id: int
    K1: np.ndarray
    """(m, n) state-feedback gain, K1 <= 0 when designed."""
    K2: np.ndarray
    """(m, n0) = U - K1 X."""
    K3: np.ndarray
    """(n, q) local-observer gain, K3 >= 0 when designed."""
    X: np.ndarray
    """(n, n0) regulator solution."""
    U: np.ndarray
    """(m, n0) regulator solution."""
    source: str = "designed"
    """"designed" by poscon, or "given" in the scenario (K1/K3 as published; K2 from X, U)."""


@dataclass(frozen=True, eq=False)
class Design:
    mu: float
    followers: dict[int, FollowerGains]
    method: str = "lp"
    controller: str = "output"
    P0: np.ndarray | None = None
    """(n0,) diagonal of the Assumption 1 certificate P0, for the Lyapunov function of the summary."""

    def for_follower(self, fid: int) -> FollowerGains:
        try:
            return self.followers[fid]
        except KeyError:
            raise ScenarioError("design", f"no gains for follower {fid}") from None


def design_to_dict(d: Design) -> dict[str, Any]:
    return {
        "mu": float(d.mu),
        "controller": d.controller,
        "method": d.method,
        **({"P0": d.P0.tolist()} if d.P0 is not None else {}),
        "followers": {
            str(fid): {
                "K1": g.K1.tolist(), "K2": g.K2.tolist(), "K3": g.K3.tolist(),
                "X": g.X.tolist(), "U": g.U.tolist(), "source": g.source,
            }
            for fid, g in sorted(d.followers.items())
        },
    }


def write_design(d: Design, path: str | Path) -> None:
    """Write atomically: a reader never sees half a file."""
    atomic.write_json(path, design_to_dict(d))


def design_from_dict(data: Any, sc: Scenario, source: str = "design.json") -> Design:
    """Validate a design against the scenario's shapes."""
    if not isinstance(data, dict) or "mu" not in data or "followers" not in data:
        raise ScenarioError(source, "expected an object with \"mu\" and \"followers\"")
    mu = fields.positive(f"{source}: mu", data["mu"])
    fl = data["followers"]
    if not isinstance(fl, dict):
        raise ScenarioError(f"{source}: followers", "expected an object keyed by follower id")
    n0 = sc.leader.n
    out: dict[int, FollowerGains] = {}
    for f in sc.followers:
        g = fl.get(str(f.id))
        where = f"{source}: follower {f.id}"
        if not isinstance(g, dict):
            raise ScenarioError(where, "missing")
        out[f.id] = FollowerGains(
            id=f.id,
            K1=fields.matrix(f"{where}: K1", g.get("K1"), (f.m, f.n)),
            K2=fields.matrix(f"{where}: K2", g.get("K2"), (f.m, n0)),
            K3=fields.matrix(f"{where}: K3", g.get("K3"), (f.n, f.q)),
            X=fields.matrix(f"{where}: X", g.get("X"), (f.n, n0)),
            U=fields.matrix(f"{where}: U", g.get("U"), (f.m, n0)),
            source=str(g.get("source", "designed")),
        )
    extra = sorted(set(fl) - {str(f.id) for f in sc.followers})
    if extra:
        raise ScenarioError(f"{source}: followers", f"unknown follower {extra[0]!r}")
    P0 = None
    if data.get("P0") is not None:
        P0 = fields.vector(f"{source}: P0", data["P0"], n0)
        if (P0 <= 0).any():
            raise ScenarioError(f"{source}: P0", "must be positive")
    return Design(mu=mu, followers=out, method=str(data.get("method", "lp")),
                  controller=str(data.get("controller", sc.controller)), P0=P0)


def read_design(path: Path, sc: Scenario) -> Design:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(str(path), "no such design file") from None
    except json.JSONDecodeError as e:
        raise ScenarioError(str(path), f"not valid JSON: {e}") from None
    return design_from_dict(data, sc, str(path))
