"""What poscon says about a fault plan before a run (``poscon check --faults PLAN``) and about a
faulty run after it (the ``"faults"`` object of ``summary.json``), from ``theory.bounds``.

Checks (``CheckResult``, as ``theory.checks`` makes them; the parser already checked that every
link and agent of the plan exists):

    faults.positivity   required       mu <= 1 / max_p max_i (H_p)_ii over the ORIGINAL graphs, so
                                       w >= 0 under every drop pattern, delay and absence; value:
                                       that bound; on failure agent/graph name the binding follower
    faults.bound        informational  the plan's realization (drawn from the seed, for this run's
                                       switching signal): the worst-case contraction ||Phi(T)||_2
                                       (value) and the certified bound on ||w~(T)||_P0; or, with
                                       delays (or absences when A0 != I), what is not certified and why

``fault_summary`` (a run's record) and ``fault_report`` (a realization and the final error, for runs
without a full record) give the same for a run, beside its measured error.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from poscon.shared.model.fault_realization import FaultRealization, realization_from_arrays, realize
from poscon.shared.model.faults import FaultPlan
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import initial_states, switching_signal
from poscon.shared.theory.bounds import (DropPositivity, ErrorBound, NotCertified, certify, drop_positivity,
                                         observer_error_norm, within_bound)
from poscon.shared.theory.checks import CheckResult, _num
from poscon.shared.theory.lyapunov import assumption1

PER_STEP_WORK = 1e9
"""The product of the per-step norms (reported beside ||Phi(T)||_2, to show how much it overstates)
costs one N x N product and norm per step: computed when T N^3 is at most this."""


def _per_step(real: FaultRealization, sc: Scenario) -> bool:
    return real.T * float(sc.N) ** 3 <= PER_STEP_WORK


def default_P0(sc: Scenario) -> np.ndarray:
    """(n0,) the diagonal of Assumption 1's P0 when it holds, else ones (the bound with the leader
    factor ||S A0^T S^-1||_2 holds for any diagonal P0 > 0)."""
    a1 = assumption1(np.asarray(sc.leader.A, dtype=float))
    return a1.P0 if a1.holds and a1.P0 is not None else np.ones(sc.leader.n)


def positivity_check(sc: Scenario, mu: float) -> CheckResult:
    """``faults.positivity`` (module docstring)."""
    v = drop_positivity(sc, mu)
    return CheckResult("faults.positivity", None if v.holds else v.follower, None if v.holds else v.graph,
                       v.holds, v.bound if math.isfinite(v.bound) else None, v.detail)


def _sci(v: float, log10: float | None = None) -> str:
    """A number for a message; below the float range, as a power of ten from its log."""
    if v == 0.0 and log10 is not None and math.isfinite(log10):
        return f"1e{log10:.0f}"
    return f"{v:.3g}"


def _log10_bound(b: ErrorBound) -> float | None:
    """log10 of the bound, which underflows to 0.0 with ||Phi(T)||_2 on long contracting runs."""
    scale = b.leader_factor * b.initial_error
    return b.log10_phi_norm + math.log10(scale) if scale > 0 and math.isfinite(b.log10_phi_norm) else None


def _absent_steps(real: FaultRealization) -> int:
    """Follower-steps absent (crashes)."""
    return int(np.sum(real.absent[:, 2] - real.absent[:, 1]))


def _counts(real: FaultRealization) -> str:
    return f"{len(real.drops)} drops, {len(real.delays)} delays, {_absent_steps(real)} absent follower-steps"


def _bound_detail(real: FaultRealization, b: ErrorBound | NotCertified, plan: FaultPlan | None) -> str:
    what = f"the realization over T = {real.T} steps ({_counts(real)})"
    if isinstance(b, NotCertified):
        text = f"{what}: {b.detail}"
    else:
        text = (f"{what}: worst-case contraction ||Phi(T)||_2 = {_sci(b.phi_norm, b.log10_phi_norm)}, so "
                f"||w~(T)||_P0 <= {_sci(b.bound, _log10_bound(b))} for every x0(0) (||w~(0)||_P0 = {b.initial_error:.3g}, "
                f"||S A0^T S^-1||_2 = {b.leader_factor:.3g})")
        if b.per_step_bound is not None:
            text += (f"; the product of the per-step norms would give {_sci(b.per_step_bound)} "
                     f"({_sci(b.overstatement or math.inf)} x more)")
    if plan is not None and plan.freezes:
        text += ("; freeze faults have no planned effect (a wall-clock stop: what it costs under "
                 "--link-timeout is recorded by the run and certified in its summary.json)")
    return text


def bound_check(real: FaultRealization, sc: Scenario, mu: float, P0: np.ndarray, x0: np.ndarray,
                plan: FaultPlan | None = None) -> CheckResult:
    """``faults.bound`` (module docstring) for a realization."""
    b = certify(real, sc, mu, P0, x0, per_step=_per_step(real, sc))
    value = None if isinstance(b, NotCertified) else b.phi_norm
    return CheckResult("faults.bound", None, None, isinstance(b, ErrorBound), value,
                       _bound_detail(real, b, plan), required=False)


def fault_checks(sc: Scenario, mu: float, plan: FaultPlan, sigma: np.ndarray | None = None,
                 seed: int | None = None, P0: np.ndarray | None = None,
                 x0: np.ndarray | None = None) -> tuple[CheckResult, ...]:
    """The checks of ``poscon check --faults PLAN`` (module docstring), before any run.

    sigma (T,): the run's switching signal (default: the scenario's, for ``sc.steps`` and
    ``seed``); seed: the plan's draws (default ``sc.seed``); P0 (n0,): the diagonal of P0
    (default ``default_P0``); x0 (n0,): x0(0) (default: the seeded initial state)."""
    sigma = switching_signal(sc, seed=seed) if sigma is None else np.asarray(sigma, dtype=np.int64)
    P0 = default_P0(sc) if P0 is None else np.asarray(P0, dtype=float)
    x0 = initial_states(sc, seed)[0] if x0 is None else np.asarray(x0, dtype=float)
    real = realize(plan, sc, sigma, seed)
    return positivity_check(sc, mu), bound_check(real, sc, mu, P0, x0, plan)


# ---- the summary of a faulty run ---------------------------------------------------------------

class _Recorded(Protocol):
    """What ``fault_summary`` reads of a run (a ``record.trajectory.Trajectory``)."""

    sigma: np.ndarray
    x0: np.ndarray
    followers: dict[int, Any]
    faults: dict[str, np.ndarray] | None


def _positivity_json(v: DropPositivity) -> dict[str, Any]:
    return {"certified": v.holds, "mu": v.mu, "bound": _num(v.bound), "graph": v.graph, "follower": v.follower,
            "detail": v.detail}


def _bound_json(b: ErrorBound | NotCertified, measured: float) -> dict[str, Any]:
    if isinstance(b, NotCertified):
        return {"certified": False, "reasons": list(b.reasons), "detail": b.detail, "measured": _num(measured)}
    return {"certified": True, "measured": _num(measured), "bound": _num(b.bound),
            "log10_bound": _num(_log10_bound(b)), "within_bound": within_bound(measured, b), "phi_norm": _num(b.phi_norm),
            "log10_phi_norm": _num(b.log10_phi_norm), "leader_factor": _num(b.leader_factor),
            "initial_error": _num(b.initial_error), "contraction_bound": _num(b.contraction_bound),
            "method": b.method, "log10_per_step": _num(b.log10_per_step), "per_step_bound": _num(b.per_step_bound),
            "overstatement": _num(b.overstatement)}


def fault_summary(traj: _Recorded, sc: Scenario, mu: float, P0: np.ndarray | None = None) -> dict[str, Any] | None:
    """The ``"faults"`` object of ``summary.json`` for a run with a plan (None without one): the
    ``fault_report`` of its recorded realization (partial records too: T is the steps it has)."""
    if traj.faults is None:
        return None
    real = realization_from_arrays(traj.faults, sc, traj.sigma)
    x0 = np.asarray(traj.x0, dtype=float)
    W = np.stack([np.asarray(traj.followers[i].w)[-1] for i in sc.ids])
    return fault_report(real, sc, mu, P0, x0[0], x0[-1][None, :] - W)


def fault_report(real: FaultRealization, sc: Scenario, mu: float, P0: np.ndarray | None, x0: np.ndarray,
                 w_tilde: np.ndarray) -> dict[str, Any]:
    """What is certified about one faulty run, beside what it measured (JSON-ready):

        steps, drops, delays, absent_steps   the realization (absent_steps: follower-steps absent)
        drop_share                    drops / link-steps in use (sum_k |links of G_sigma(k)|)
        positivity                    ``drop_positivity``: certified, mu, bound, graph, follower, detail
        error_bound                   ``certify``: certified, measured ||w~(T)||_P0, bound (and its
                                      log10), within_bound, phi_norm (and its log10), leader_factor,
                                      initial_error, contraction_bound, method, the per-step product;
                                      or certified false, reasons, detail, measured

    x0 (n0,): x0(0); w_tilde (N, n0): x0(T) - w_i(T) (``RunStats.final_w_tilde`` for runs without a
    full record); P0 (n0,) as ``fault_checks``."""
    P0 = default_P0(sc) if P0 is None else np.asarray(P0, dtype=float)
    measured = observer_error_norm(w_tilde, P0)
    b = certify(real, sc, mu, P0, x0, per_step=_per_step(real, sc))
    link_steps = int(np.dot(np.bincount(real.sigma, minlength=len(real.links)), [len(L) for L in real.links]))
    return {"steps": real.T, "drops": int(len(real.drops)), "delays": int(len(real.delays)),
            "absent_steps": _absent_steps(real),
            "drop_share": len(real.drops) / link_steps if link_steps else 0.0,
            "positivity": _positivity_json(drop_positivity(sc, mu)), "error_bound": _bound_json(b, measured)}
