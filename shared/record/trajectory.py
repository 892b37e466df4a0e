"""Run records: the trajectory of one run, its summary, and the run directory every tool reads.

A run directory holds ``trajectory.npz``, ``design.json``, ``scenario.toml`` (with every seeded
random choice written out) and ``summary.json``; ``poscon simulate`` adds ``figures/``, ``poscon
run`` adds ``run.rrd``. ``trajectory.npz`` keys (T = steps; step 0 holds the initial conditions):

    k (T+1,)  sigma (T,) graph index used at step k  graph_names (P,)  x0 (T+1, n0)  y0 (T+1,)
    per follower i: x_i (T+1, n_i)  w_i (T+1, n0)  y_i (T+1,)  e_i (T+1,)  u_i (T,)  eta_i (T+1, n_i)

Scalar signals (q = 1 outputs, m = 1 inputs) are 1-D; with q > 1 or m > 1 they gain a last axis.
``eta_i`` is present under output feedback only. Size: 8 bytes x (T+1) x (n0 + q + sum_i (2 n_i +
n0 + 2q + m) + 2) -- the paper example at T = 10^4 is 4.65 MB; large runs use ``simulator.run_stats``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from poscon.shared.errors import ScenarioError
from poscon.shared.record import derived
from poscon.shared.record.rows import Shapes
from poscon.shared.model.gains import Design, read_design, write_design
from poscon.shared.model.scenario import Scenario, dumps_scenario, load_scenario

# Named tolerances of the summary (documented in README "Run records").
POSITIVITY_TOL = 1e-10
"""An entry counts as negative below -POSITIVITY_TOL (absolute): rounding of exact zeros is not a sign change."""
CONVERGENCE_RTOL = 1e-6
"""Converged: max_i |e_i(T)| <= CONVERGENCE_RTOL * max(1, max_k |y0(k)|)."""
LYAPUNOV_RTOL = 1e-12
"""Monotone: V(k+1) <= V(k) + LYAPUNOV_RTOL * max(1, V(0)) for every k."""


@dataclass(frozen=True, eq=False)
class FollowerTrace:
    x: np.ndarray
    w: np.ndarray
    y: np.ndarray
    e: np.ndarray
    u: np.ndarray
    eta: np.ndarray | None


@dataclass(frozen=True, eq=False)
class Trajectory:
    k: np.ndarray
    sigma: np.ndarray
    x0: np.ndarray
    y0: np.ndarray
    followers: dict[int, FollowerTrace]
    graph_names: tuple[str, ...]
    controller: str

    @property
    def steps(self) -> int:
        return len(self.k) - 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The npz content, key by key."""
        out: dict[str, np.ndarray] = {
            "k": self.k, "sigma": self.sigma, "x0": self.x0, "y0": self.y0,
            "graph_names": np.array(self.graph_names, dtype=str),
            "controller": np.array(self.controller),
        }
        for fid, f in sorted(self.followers.items()):
            out[f"x_{fid}"] = f.x
            out[f"w_{fid}"] = f.w
            out[f"y_{fid}"] = f.y
            out[f"e_{fid}"] = f.e
            out[f"u_{fid}"] = f.u
            if f.eta is not None:
                out[f"eta_{fid}"] = f.eta
        return out


def squeeze1(a: np.ndarray) -> np.ndarray:
    """(T, 1) -> (T,): scalar signals are stored 1-D."""
    return a[..., 0] if a.shape[-1] == 1 else a


def save_trajectory(traj: Trajectory, path: Path) -> None:
    tmp = Path(str(path) + ".tmp.npz")
    np.savez(tmp, **traj.arrays())
    tmp.replace(path)


def load_trajectory(path: str | Path) -> Trajectory:
    """From ``trajectory.npz`` or a run directory holding it."""
    p = Path(path)
    if p.is_dir():
        p = p / "trajectory.npz"
    try:
        z = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise ScenarioError(str(p), "no such trajectory file") from None
    except (OSError, ValueError) as e:
        raise ScenarioError(str(p), f"not a readable trajectory.npz: {e}") from None
    with z:
        for key in ("k", "sigma", "x0", "y0"):
            if key not in z:
                raise ScenarioError(str(p), f"missing array {key!r}")
        ids = sorted(int(key[2:]) for key in z.files if key.startswith("x_") and key[2:].isdigit())
        followers = {
            i: FollowerTrace(x=z[f"x_{i}"], w=z[f"w_{i}"], y=z[f"y_{i}"], e=z[f"e_{i}"], u=z[f"u_{i}"],
                             eta=z[f"eta_{i}"] if f"eta_{i}" in z else None)
            for i in ids
        }
        names = tuple(str(s) for s in z["graph_names"]) if "graph_names" in z else ()
        controller = str(z["controller"]) if "controller" in z else ("output" if any(
            f.eta is not None for f in followers.values()) else "state")
        return Trajectory(k=z["k"], sigma=z["sigma"], x0=z["x0"], y0=z["y0"], followers=followers,
                          graph_names=names, controller=controller)


def trajectory_from_rows(shapes: Shapes, C0: np.ndarray, sigma: np.ndarray, x0: np.ndarray,
                         rows: dict[int, np.ndarray], graph_names: tuple[str, ...]) -> Trajectory:
    """A Trajectory of steps 0..K cut out of recorded rows (``record.rows`` layout).

    sigma (K,), x0 (K+1, n0), rows[fid] (K+1, width): row k of follower fid is its step k; the u
    entries of row K are not used (step K has no input in this record). Arrays are copied."""
    K = len(x0) - 1
    y0 = derived.leader_output(np.asarray(C0, dtype=float), x0)
    fol = {}
    for fid in sorted(rows):
        p = shapes.split(fid, rows[fid])
        fol[fid] = FollowerTrace(x=p.x.copy(), w=p.w.copy(), y=squeeze1(p.y.copy()),
                                 e=squeeze1(derived.tracking_error(p.y, y0)), u=squeeze1(p.u[:K].copy()),
                                 eta=None if p.eta is None else p.eta.copy())
    return Trajectory(k=np.arange(K + 1), sigma=np.array(sigma[:K], dtype=np.int64), x0=np.array(x0),
                      y0=squeeze1(y0), followers=fol, graph_names=tuple(graph_names),
                      controller="output" if shapes.output_feedback else "state")


class TrajectoryBuilder:
    """Preallocated arrays filled step by step (the clock of a distributed run uses this).

    Unfilled entries are NaN; ``build(upto=K)`` keeps steps 0..K (a partial record).
    """

    def __init__(self, sc: Scenario, steps: int | None = None) -> None:
        T = sc.steps if steps is None else steps
        self.sc, self.T = sc, T
        n0, q = sc.leader.n, sc.leader.q
        nan = np.nan
        self.sigma = np.full(T, -1, dtype=np.int64)
        self.x0 = np.full((T + 1, n0), nan)
        self.x = {f.id: np.full((T + 1, f.n), nan) for f in sc.followers}
        self.w = {f.id: np.full((T + 1, n0), nan) for f in sc.followers}
        self.y = {f.id: np.full((T + 1, q), nan) for f in sc.followers}
        self.u = {f.id: np.full((T, f.m), nan) for f in sc.followers}
        out = sc.controller == "output"
        self.eta = {f.id: np.full((T + 1, f.n), nan) for f in sc.followers} if out else None

    def set_sigma(self, k: int, p: int) -> None:
        self.sigma[k] = p

    def set_leader(self, k: int, x0: np.ndarray) -> None:
        self.x0[k] = x0

    def set_follower(self, k: int, fid: int, x: np.ndarray, w: np.ndarray, y: np.ndarray,
                     eta: np.ndarray | None = None) -> None:
        self.x[fid][k] = x
        self.w[fid][k] = w
        self.y[fid][k] = y
        if self.eta is not None and eta is not None:
            self.eta[fid][k] = eta

    def set_input(self, k: int, fid: int, u: np.ndarray) -> None:
        if k < self.T:
            self.u[fid][k] = u

    def set_rows(self, fid: int, steps: np.ndarray, x: np.ndarray, w: np.ndarray, y: np.ndarray,
                 u: np.ndarray, eta: np.ndarray | None = None) -> None:
        """Many steps of one follower at once: ``steps`` (R,) ints, the arrays (R, dim). A row of
        u at step T (which has no input) is ignored."""
        steps = np.asarray(steps, dtype=np.int64)
        self.x[fid][steps] = x
        self.w[fid][steps] = w
        self.y[fid][steps] = y
        if self.eta is not None and eta is not None:
            self.eta[fid][steps] = eta
        has_u = steps < self.T
        self.u[fid][steps[has_u]] = np.asarray(u)[has_u]

    def build(self, upto: int | None = None) -> Trajectory:
        K = self.T if upto is None else upto
        C0 = self.sc.leader.C
        x0 = self.x0[: K + 1].copy()
        y0 = x0 @ C0.T
        fol = {}
        for f in self.sc.followers:
            y = self.y[f.id][: K + 1].copy()
            fol[f.id] = FollowerTrace(
                x=self.x[f.id][: K + 1].copy(), w=self.w[f.id][: K + 1].copy(), y=squeeze1(y),
                e=squeeze1(y - y0), u=squeeze1(self.u[f.id][:K].copy()),
                eta=None if self.eta is None else self.eta[f.id][: K + 1].copy(),
            )
        return Trajectory(k=np.arange(K + 1), sigma=self.sigma[:K].copy(), x0=x0, y0=squeeze1(y0),
                          followers=fol, graph_names=tuple(g.name for g in self.sc.graphs),
                          controller=self.sc.controller)


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def lyapunov_values(traj: Trajectory, P0: np.ndarray | None = None) -> np.ndarray:
    """V(k) = sum_i w~_i(k)^T P0 w~_i(k), w~_i = x0 - w_i (the paper's common quadratic function)."""
    n0 = traj.x0.shape[1]
    P = np.eye(n0) if P0 is None else np.asarray(P0)
    V = np.zeros(len(traj.k))
    for f in traj.followers.values():
        d = traj.x0 - f.w
        V += np.einsum("ki,ij,kj->k", d, P, d)
    return V


def summarize(traj: Trajectory, P0: np.ndarray | None = None, planned_steps: int | None = None) -> dict[str, Any]:
    """The ``summary.json`` content (tolerances named in this module, echoed in the output).

    ``planned_steps``: the T the run was asked for. A shorter (partial) record is marked
    ``"complete": false`` and never reports ``converged``: convergence is judged at T only."""
    scale = max(1.0, float(np.nanmax(np.abs(traj.y0)))) if traj.y0.size else 1.0
    conv_tol = CONVERGENCE_RTOL * scale
    fol: dict[str, Any] = {}
    worst_err = 0.0
    positive = True
    for fid, f in sorted(traj.followers.items()):
        neg = np.nonzero((f.x < -POSITIVITY_TOL).any(axis=1))[0]
        err = np.abs(f.e).reshape(len(f.e), -1).max(axis=1)
        ok = err <= conv_tol
        # first step from which the error stays within tolerance
        bad = np.nonzero(~ok)[0]
        conv_step = 0 if bad.size == 0 else (int(bad[-1]) + 1 if bad[-1] + 1 < len(err) else None)
        final_err = float(err[-1])
        worst_err = max(worst_err, final_err) if math.isfinite(final_err) else math.inf
        positive &= neg.size == 0
        fol[str(fid)] = {
            "min_state": _finite_or_none(float(np.min(f.x))),
            "first_negative_step": int(neg[0]) if neg.size else None,
            "final_abs_error": _finite_or_none(final_err),
            "final_observer_error": _finite_or_none(float(np.linalg.norm(traj.x0[-1] - f.w[-1]))),
            "min_observer_entry": _finite_or_none(float(np.min(f.w))),
            "convergence_step": conv_step,
            "min_eta_entry": None if f.eta is None else _finite_or_none(float(np.min(f.eta))),
        }
    V = lyapunov_values(traj, P0)
    mono = bool(np.all(np.diff(V) <= LYAPUNOV_RTOL * max(1.0, float(V[0])))) if len(V) > 1 else True
    complete = planned_steps is None or traj.steps >= planned_steps
    return {
        "steps": traj.steps,
        "planned_steps": traj.steps if planned_steps is None else planned_steps,
        "complete": complete,
        "controller": traj.controller,
        "positivity_ok": bool(positive),
        "observer_positivity_ok": all(
            (v["min_observer_entry"] is not None and v["min_observer_entry"] >= -POSITIVITY_TOL)
            for v in fol.values()),
        "converged": bool(complete and worst_err <= conv_tol),
        "lyapunov_monotone": mono,
        "max_final_abs_error": _finite_or_none(worst_err),
        "followers": fol,
        "tolerances": {"positivity_abs": POSITIVITY_TOL, "convergence_abs": conv_tol,
                       "convergence_rtol": CONVERGENCE_RTOL, "lyapunov_rtol": LYAPUNOV_RTOL},
    }


def write_run_dir(out_dir: str | Path, sc: Scenario, design: Design, traj: Trajectory,
                  extra_summary: dict[str, Any] | None = None, seed: int | None = None,
                  P0: np.ndarray | None = None, planned_steps: int | None = None) -> dict[str, Any]:
    """Write the four record files (each atomically); returns the summary written.
    ``planned_steps``: see ``summarize`` (a distributed run that ended early passes its T)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_trajectory(traj, out / "trajectory.npz")
    write_design(design, out / "design.json")
    text = dumps_scenario(sc, resolve_random=True, steps=traj.steps, seed=seed)
    tmp = out / "scenario.toml.tmp"
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out / "scenario.toml")
    if P0 is None and design.P0 is not None:
        P0 = np.diag(design.P0)
    summary = summarize(traj, P0, planned_steps)
    summary["scenario"] = sc.name
    summary["gains"] = {str(f): g.source for f, g in sorted(design.followers.items())}
    summary["mu"] = design.mu
    if extra_summary:
        summary.update(extra_summary)
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    tmp.replace(out / "summary.json")
    return summary


def read_run_dir(run_dir: str | Path) -> tuple[Scenario, Design, Trajectory]:
    d = Path(run_dir)
    if not d.is_dir():
        raise ScenarioError(str(d), "no such run directory")
    sc = load_scenario(d / "scenario.toml")
    return sc, read_design(d / "design.json", sc), load_trajectory(d)


def default_run_dir(kind: str, name: str, root: str | Path = "runs") -> Path:
    """``runs/<kind>-<scenario>-<UTC time>[-n]``: a fresh directory name that does not exist yet."""
    import time

    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    base = Path(root) / f"{kind}-{name}-{stamp}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = Path(f"{base}-{n}")
    return path


def format_summary(summary: dict[str, Any]) -> str:
    """A readable summary table of ``summary.json`` for the terminal."""
    def num(v: Any) -> str:
        return "-" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))

    lines = [f"{'follower':>8} {'min x':>10} {'first x<0':>9} {'|e(T)|':>10} {'|w~(T)|':>10} {'min w':>10}"]
    for fid, f in summary["followers"].items():
        lines.append(f"{fid:>8} {num(f['min_state']):>10} {num(f['first_negative_step']):>9} "
                     f"{num(f['final_abs_error']):>10} {num(f['final_observer_error']):>10} "
                     f"{num(f['min_observer_entry']):>10}")
    tol = summary.get("tolerances", {})
    neg = [fid for fid, f in summary["followers"].items() if f["first_negative_step"] is not None]
    lines.append("")
    if not summary.get("complete", True):
        lines.append(f"PARTIAL record: steps 0..{summary['steps']} of {summary['planned_steps']}")
    lines.append("positivity:  " + ("ok, every follower state stayed >= 0" if summary["positivity_ok"] else
                                    f"VIOLATED by follower(s) {', '.join(neg)} (entries below "
                                    f"-{tol.get('positivity_abs', POSITIVITY_TOL):g})"))
    lines.append("convergence: " + ("ok" if summary["converged"] else "NOT reached")
                 + f", max |e_i(T)| = {num(summary.get('max_final_abs_error'))}"
                 + f" (tolerance {num(tol.get('convergence_abs'))}, T = {summary['steps']})")
    lines.append("lyapunov:    V(k) = sum |x0 - w_i|^2_P0 " + ("non-increasing" if summary["lyapunov_monotone"]
                                                          else "INCREASED at some step"))
    return "\n".join(lines)
