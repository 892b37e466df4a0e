"""The summary of a run (``summary.json``): positivity, convergence and the Lyapunov function.

Tolerances are named here (documented in README "Run records") and echoed in the summary; the
derived quantities (e, ||x0 - w||, min x) come from ``record.derived``. A run under a fault plan
has a ``"faults"`` object too (``theory.fault_checks.fault_summary``, added by the caller: the
record does not import the theory); ``format_summary`` shows it in two lines.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable, Iterable

import numpy as np

from poscon.shared.record import derived
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.trajectory import Trajectory

if TYPE_CHECKING:
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario

CONVERGENCE_RTOL = 1e-6
"""Converged: max_i |e_i(T)| <= CONVERGENCE_RTOL * max(1, max_k |y0(k)|): relative to the leader's
output scale, so the verdict does not depend on the units of y."""
LYAPUNOV_RTOL = 1e-12
"""Monotone: V(k+1) <= V(k) + LYAPUNOV_RTOL * max(1, V(0)) for every k: a rise of rounding size
(once V is near zero) is not an increase."""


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
    return summarize_pieces(lambda: iter((traj,)), P0, planned_steps)


def run_labels(sc: "Scenario | None", design: "Design | None") -> dict[str, Any]:
    """What a summary says of the run beside its numbers: the scenario's name, each follower's
    gain source and mu (those known)."""
    out: dict[str, Any] = {}
    if sc is not None:
        out["scenario"] = sc.name
    if design is not None:
        out["gains"] = {str(f): g.source for f, g in sorted(design.followers.items())}
        out["mu"] = design.mu
    return out


def summarize_pieces(pieces: Callable[[], Iterable[Trajectory]], P0: np.ndarray | None = None,
                     planned_steps: int | None = None) -> dict[str, Any]:
    """``summarize`` of a record read in consecutive pieces (each a Trajectory of some steps,
    ``k`` their step numbers, in order): the same numbers, in memory of one piece. ``pieces()``
    is called twice: the convergence tolerance needs the leader's output scale over all steps."""
    scale = 1.0
    for p in pieces():
        if p.y0.size:
            v = float(np.nanmax(np.abs(p.y0)))
            scale = v if v > scale else scale
    acc = _Accumulator(CONVERGENCE_RTOL * scale, P0)
    for p in pieces():
        acc.add(p)
    return acc.result(planned_steps)


class _Accumulator:
    """The summary's numbers over pieces of a record, in step order."""

    def __init__(self, conv_tol: float, P0: np.ndarray | None) -> None:
        self.conv_tol, self.P0 = conv_tol, P0
        self.fol: dict[int, dict[str, Any]] = {}
        self.steps, self.controller = -1, "state"
        self.V0: float | None = None
        self.V_last: float | None = None
        self.mono = True

    def add(self, p: Trajectory) -> None:
        if not len(p.k):
            return
        first = int(p.k[0])
        self.steps, self.controller = int(p.k[-1]), p.controller
        for fid, f in sorted(p.followers.items()):
            a = self.fol.setdefault(fid, {"min_state": np.inf, "neg": None, "bad": None, "min_w": np.inf,
                                          "min_eta": None if f.eta is None else np.inf})
            neg = np.nonzero((f.x < -POSITIVITY_TOL).any(axis=1))[0]
            if a["neg"] is None and neg.size:
                a["neg"] = first + int(neg[0])
            err = np.abs(f.e).reshape(len(f.e), -1).max(axis=1)  # max_j |e_ij(k)|, q >= 1
            bad = np.nonzero(~(err <= self.conv_tol))[0]
            if bad.size:
                a["bad"] = first + int(bad[-1])
            # np.minimum, not min(): a NaN anywhere stays NaN, as one min over all steps gives
            a["min_state"] = np.minimum(a["min_state"], derived.min_entry(f.x).min())
            a["min_w"] = np.minimum(a["min_w"], derived.min_entry(f.w).min())
            if f.eta is not None:
                a["min_eta"] = np.minimum(a["min_eta"], derived.min_entry(f.eta).min())
            a["final_err"] = float(err[-1])
            a["final_obs"] = float(derived.observer_error(p.x0[-1], f.w[-1]))
        V = lyapunov_values(p, self.P0)
        if self.V0 is None:
            self.V0 = float(V[0])
        tol = LYAPUNOV_RTOL * max(1.0, self.V0)
        prev = V if self.V_last is None else np.concatenate([[self.V_last], V])
        self.mono = self.mono and bool(np.all(np.diff(prev) <= tol))
        self.V_last = float(V[-1])

    def result(self, planned_steps: int | None) -> dict[str, Any]:
        steps, conv_tol = self.steps, self.conv_tol
        fol: dict[str, Any] = {}
        worst_err = 0.0
        positive = True
        for fid, a in sorted(self.fol.items()):
            final_err = a["final_err"]
            worst_err = max(worst_err, final_err) if math.isfinite(final_err) else math.inf
            positive &= a["neg"] is None
            # first step from which the error stays within tolerance
            conv_step = 0 if a["bad"] is None else (a["bad"] + 1 if a["bad"] < steps else None)
            fol[str(fid)] = {
                "min_state": _finite_or_none(float(a["min_state"])),
                "first_negative_step": a["neg"],
                "final_abs_error": _finite_or_none(final_err),
                "final_observer_error": _finite_or_none(a["final_obs"]),
                "min_observer_entry": _finite_or_none(float(a["min_w"])),
                "convergence_step": conv_step,
                "min_eta_entry": None if a["min_eta"] is None else _finite_or_none(float(a["min_eta"])),
            }
        complete = planned_steps is None or steps >= planned_steps
        return {
            "steps": steps,
            "planned_steps": steps if planned_steps is None else planned_steps,
            "complete": complete,
            "controller": self.controller,
            "positivity_ok": bool(positive),
            "observer_positivity_ok": all(
                (v["min_observer_entry"] is not None and v["min_observer_entry"] >= -POSITIVITY_TOL)
                for v in fol.values()),
            "converged": bool(complete and worst_err <= conv_tol),
            "lyapunov_monotone": self.mono,
            "max_final_abs_error": _finite_or_none(worst_err),
            "followers": fol,
            "tolerances": {"positivity_abs": POSITIVITY_TOL, "convergence_abs": conv_tol,
                           "convergence_rtol": CONVERGENCE_RTOL, "lyapunov_rtol": LYAPUNOV_RTOL},
        }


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
    if summary.get("faults"):
        lines += _format_faults(summary["faults"], num)
    return "\n".join(lines)


def _format_faults(f: dict[str, Any], num: Callable[[Any], str]) -> list[str]:
    """The two lines of a ``"faults"`` object (``theory.fault_checks.fault_summary``)."""
    pos, b = f["positivity"], f["error_bound"]
    head = (f"faults:      {f['drops']} drops ({100 * f['drop_share']:.1f} % of link-steps), {f['delays']} delays, "
            f"{f['absent_steps']} absent steps; w >= 0 under any drops: "
            + (f"certified (mu {num(pos['mu'])} <= {num(pos['bound'])})" if pos["certified"] else
               f"NOT certified (mu {num(pos['mu'])} > {num(pos['bound'])}: follower {pos['follower']}, "
               f"graph {pos['graph']})"))
    if not b["certified"]:
        return [head, f"error bound: not certified ({', '.join(b['reasons'])}); |w~(T)|_P0 = {num(b['measured'])}"]

    def small(v: float | None, log10: float | None) -> str:
        """Below the float range v is 0.0: its log10 says how small."""
        return num(v) if v or log10 is None else f"1e{log10:.0f}"

    phi, bound = small(b["phi_norm"], b["log10_phi_norm"]), small(b["bound"], b.get("log10_bound"))
    ps = b["per_step_bound"]
    per_step = "" if b["log10_per_step"] is None else f"; per-step product {'inf' if ps is None else num(ps)}"
    return [head, f"error bound: |w~(T)|_P0 = {num(b['measured'])} {'<=' if b['within_bound'] else 'EXCEEDS'} "
                  f"{bound} (||Phi(T)||_2 = {phi}{per_step})"]
