"""Certified design: X_i, U_i, K1_i <= 0, K3_i >= 0, K2_i = U_i - K1_i X_i per follower, and mu.

Each follower's part uses only its own (A_i, B_i, C_i) and the leader's (A0, C0), so results are
cached by the model's bytes (:class:`ModelCache`): a 10,000-follower scenario built from a pool of
32 models costs 32 designs.

Methods:
* ``"lp"`` (default), exact: the bisection of :mod:`positive` gives rho_best for (A, B) with K1 <= 0
  (and for (A^T, C^T) with K' <= 0, K3 = -K'^T); the gain is the LP solution at the bound
  rho_target = rho_best + DESIGN_RHO_SLACK (1 - rho_best) (strictly inside the feasible set, so not
  on the LP's degenerate boundary). Impossible iff rho_best >= 1 - SCHUR_MARGIN: DesignError with it.
* ``"paper-lmi"``: the paper's Algorithm 1 read as (a') + (b) (:mod:`lmi`).

Every gain is re-verified in numpy (closed loops nonnegative and Schur, signs, K2 >= 0, regulator
residual) before it is returned; a solver answer that fails is a SolverError, not a design.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from poscon.shared.errors import DesignError, SolverError
from poscon.shared.model.gains import Design, FollowerGains
from poscon.shared.theory.positive import (PositiveStabilization, best_spectral_radius, design_target, gain_with_bound,
                       nonpositive_is_wlog)
from poscon.shared.theory.lyapunov import assumption1
from poscon.shared.theory.regulator import RegulatorSolution, solve_regulator
from poscon.shared.theory.regulator import residual as regulator_residual
from poscon.shared.model.scenario import Follower, Scenario
from poscon.shared.theory.stepsize import MuBounds, mu_bounds, scenario_mu
from poscon.shared.theory.tolerances import DESIGN_RHO_SLACK, REGULATOR_TOL, SCHUR_MARGIN, is_nonneg, scaled, spectral_radius

METHODS = ("lp", "paper-lmi")

Progress = Callable[[int, int], None]
"""``progress(done, total)``, e.g. ``coordinator.commands.progress.ProgressBar``."""


@dataclass(frozen=True, eq=False)
class GainDesign:
    """One designed gain (K1 for (A, B), or K3 for (A, C) via the dual pair)."""

    ok: bool
    K: np.ndarray | None
    """K1 (m, n) or K3 (n, q); when not ok, the best-effort gain (or None)."""
    rho: float
    """Spectral radius of the closed loop A + BK1 / A - K3 C (nan if no gain)."""
    best: float
    """rho_best with the sign constraint (lp), the LMI closed-loop rho (paper-lmi)."""
    condition: str
    """What failed, for DesignError; "" when ok."""
    value: float | None


def _model_key(f: Follower) -> tuple:
    return (f.A.shape, f.A.tobytes(), f.B.shape, f.B.tobytes(), f.C.shape, f.C.tobytes())


class ModelCache:
    """Per-scenario cache of everything computed from (A_i, B_i, C_i) and the leader.

    Not module-level state: whoever needs sharing (checks + design in one run) passes one along.
    """

    def __init__(self, sc: Scenario) -> None:
        self.A0 = np.asarray(sc.leader.A, float)
        self.C0 = np.asarray(sc.leader.C, float)
        self._reg: dict[tuple, RegulatorSolution] = {}
        self._stab: dict[tuple, PositiveStabilization] = {}
        self._gain: dict[tuple, GainDesign] = {}
        self._bounds: MuBounds | None = None
        self._verified: dict[tuple, FollowerGains] = {}
        self.sc = sc

    def bounds(self) -> MuBounds:
        if self._bounds is None:
            self._bounds = mu_bounds(self.sc)
        return self._bounds

    def regulator(self, f: Follower) -> RegulatorSolution:
        k = _model_key(f)
        if k not in self._reg:
            self._reg[k] = solve_regulator(f.A, f.B, f.C, self.A0, self.C0)
        return self._reg[k]

    def best(self, A: np.ndarray, B: np.ndarray, sign: int) -> PositiveStabilization:
        k = (A.shape, A.tobytes(), B.shape, B.tobytes(), sign)
        if k not in self._stab:
            if sign < 0 and nonpositive_is_wlog(A, B):
                free = self.best(A, B, 0)
                K = None if free.K is None else np.minimum(free.K, 0.0)
                self._stab[k] = PositiveStabilization(rho=free.rho, lower=free.lower, K=K, sign=-1, lp_solves=0)
            else:
                self._stab[k] = best_spectral_radius(A, B, sign)
        return self._stab[k]

    def stabilization(self, f: Follower) -> PositiveStabilization:
        """rho_best for (A, B), K of any sign (the paper's definition)."""
        return self.best(np.asarray(f.A, float), np.asarray(f.B, float), 0)

    def detection(self, f: Follower) -> PositiveStabilization:
        """rho_best for (A^T, C^T), any sign."""
        return self.best(np.ascontiguousarray(f.A.T, float), np.ascontiguousarray(f.C.T, float), 0)

    def gain(self, f: Follower, which: str, method: str) -> GainDesign:
        k = (_model_key(f), which, method)
        if k not in self._gain:
            if which == "K1":
                A, B = np.asarray(f.A, float), np.asarray(f.B, float)
            else:
                A, B = np.ascontiguousarray(f.A.T, float), np.ascontiguousarray(f.C.T, float)
            g = self._lp_gain(A, B, which) if method == "lp" else _lmi_gain(A, B, which)
            if which == "K3" and g.K is not None:
                g = GainDesign(ok=g.ok, K=-g.K.T + 0.0, rho=g.rho, best=g.best, condition=g.condition, value=g.value)
            self._gain[k] = g
        return self._gain[k]

    def _lp_gain(self, A: np.ndarray, B: np.ndarray, which: str) -> GainDesign:
        what = "positively stabilizable" if which == "K1" else "positively detectable"
        sign_txt = "K1 <= 0" if which == "K1" else "K3 >= 0"
        free = self.best(A, B, 0)
        signed = self.best(A, B, -1)
        if not free.stabilizable or not signed.stabilizable:
            cond = (f"not {what}: best spectral radius of a nonnegative closed loop is {free.rho:.6g} (needs < 1)"
                    if not free.stabilizable else
                    f"no {sign_txt} gain: best spectral radius with {sign_txt} is {signed.rho:.6g} (needs < 1)")
            K = signed.K if signed.K is not None else None
            rho = spectral_radius(A + B @ K) if K is not None else np.nan
            return GainDesign(ok=False, K=K, rho=rho, best=signed.rho, condition=cond, value=float(signed.rho))
        target = design_target(signed.rho, DESIGN_RHO_SLACK)
        K = gain_with_bound(A, B, target, -1)
        if K is None or not _gain_ok(A, B, K, target):
            K = signed.K  # the bisection's own best point, already verified nonnegative
        if K is None or not _gain_ok(A, B, K, max(target, signed.rho + 1e-9)):
            raise SolverError(f"{which} LP gain does not re-verify at rho_target {target:.6g}")
        return GainDesign(ok=True, K=np.minimum(K, 0.0) + 0.0, rho=spectral_radius(A + B @ K), best=signed.rho,
                          condition="", value=None)


def _gain_ok(A: np.ndarray, B: np.ndarray, K: np.ndarray, bound: float) -> bool:
    M = A + B @ K
    r = spectral_radius(M)
    return bool(is_nonneg(M) and float(K.max()) <= -scaled(K) and r <= bound + 1e-7 and r < 1.0 - SCHUR_MARGIN)


def _lmi_gain(A: np.ndarray, B: np.ndarray, which: str) -> GainDesign:
    from poscon.shared.theory.lmi import algorithm1_gain

    r = algorithm1_gain(A, B)
    if not r.ok:
        return GainDesign(ok=False, K=None, rho=np.nan, best=np.nan,
                          condition=f"paper-lmi ({which}): {r.reason}", value=None if not np.isfinite(r.t) else r.t)
    M = A + B @ r.K
    if not (is_nonneg(M) and spectral_radius(M) < 1.0 - SCHUR_MARGIN):
        raise SolverError(f"paper-lmi {which} gain does not re-verify (rho {spectral_radius(M):.6g})")
    return GainDesign(ok=True, K=r.K, rho=r.rho, best=r.rho, condition="", value=None)


def verify_gains(f: Follower, g: FollowerGains, A0: np.ndarray, C0: np.ndarray, observer: bool = True) -> list[str]:
    """What is wrong with a designed FollowerGains (empty when it passes every gains.* check)."""
    bad = []
    A, B, C = (np.asarray(v, float) for v in (f.A, f.B, f.C))
    res = regulator_residual(A, B, C, A0, C0, g.X, g.U)
    if res > REGULATOR_TOL * max(1.0, float(np.abs(A).max()), float(np.abs(B).max())):
        bad.append(f"regulator residual {res:.3g}")
    for name, M in (("X", g.X), ("U", g.U), ("K2", g.K2), ("A+BK1", A + B @ g.K1), ("-K1", -g.K1)):
        if not is_nonneg(M):
            bad.append(f"{name} has entry {M.min():.3g} < 0")
    if spectral_radius(A + B @ g.K1) >= 1.0 - SCHUR_MARGIN:
        bad.append(f"rho(A+BK1) = {spectral_radius(A + B @ g.K1):.6g}")
    if observer:
        F = A - g.K3 @ C
        for name, M in (("A-K3C", F), ("K3", g.K3)):
            if not is_nonneg(M):
                bad.append(f"{name} has entry {M.min():.3g} < 0")
        if spectral_radius(F) >= 1.0 - SCHUR_MARGIN:
            bad.append(f"rho(A-K3C) = {spectral_radius(F):.6g}")
    return bad


def _choose_gain(f: Follower, given: np.ndarray | None, kind: str, method: str, strict: bool, required: bool,
                 cache: "ModelCache", shape: tuple[int, int]) -> tuple[np.ndarray, str]:
    """(gain, source) for K1 or K3: the given one, else designed; when no admissible gain exists,
    DesignError if ``strict`` and the gain is ``required``, else the best effort (zeros if none)."""
    if given is not None:
        return np.asarray(given, float), "given"
    g = cache.gain(f, kind, method)
    if g.ok:
        return g.K, "designed"
    if strict and required:
        raise DesignError(f.id, g.condition, g.value)
    return (g.K if g.K is not None else np.zeros(shape)), ("best-effort" if required else "designed")


def _follower_gains(sc: Scenario, f: Follower, method: str, keep_given: bool, strict: bool,
                    cache: ModelCache) -> FollowerGains:
    observer = sc.controller == "output"
    reg = cache.regulator(f)
    if strict and not reg.holds:
        raise DesignError(f.id, "Assumption 3: regulator equations have no nonnegative solution",
                          reg.residual if not reg.solvable else float(min(reg.X.min(), reg.U.min())), reg.detail)
    K1, s1 = _choose_gain(f, f.K1 if keep_given else None, "K1", method, strict, True, cache, (f.m, f.n))
    # K3 is unused under state feedback: no error, and its best effort is not reported
    K3, s3 = _choose_gain(f, f.K3 if keep_given else None, "K3", method, strict, observer, cache, (f.n, f.q))
    sources = [s1, s3]
    if sources[0] == sources[1]:
        source = sources[0]
    elif "best-effort" in sources:
        source = "best-effort"
    else:
        source = "mixed"  # one of K1/K3 given, the other designed
    if not reg.holds and source == "designed":
        source = "best-effort"  # gains fine, but X, U (hence K2) are not a nonnegative regulator solution
    key = (_model_key(f), K1.tobytes(), K3.tobytes(), source)
    done = cache._verified.get(key)
    if done is None:
        K2 = reg.U - K1 @ reg.X
        proto = FollowerGains(id=f.id, K1=K1, K2=K2, K3=K3, X=reg.X, U=reg.U, source=source)
        if source == "designed":
            bad = verify_gains(f, proto, cache.A0, cache.C0, observer=observer)
            if bad:
                raise SolverError(f"follower {f.id}: designed gains do not re-verify: {'; '.join(bad)}")
        cache._verified[key] = done = proto
    return FollowerGains(id=f.id, K1=done.K1, K2=done.K2, K3=done.K3, X=done.X, U=done.U, source=source)


def resolve_design(sc: Scenario, method: str = "lp", keep_given: bool = True, strict: bool = False,
                   cache: ModelCache | None = None, progress: Progress | None = None) -> Design:
    """The design a run uses: given K1/K3 where the scenario has them, the rest designed.

    K2 = U - K1 X from the regulator solution. mu = the scenario's, or the automatic one. With
    ``strict`` False a follower that cannot be designed gets its best-effort gain (the bisection's
    best nonnegative closed loop, not Schur) with source "best-effort", so that checks can audit it
    and a simulation can show what happens; with ``strict`` True it raises DesignError.
    ``progress(done, N)`` is called after each follower (done = 1..N, the last call N, N; none
    for a scenario without followers).
    """
    if method not in METHODS:
        raise ValueError(f"unknown design method {method!r} (methods: {', '.join(METHODS)})")
    cache = cache or ModelCache(sc)
    gains: dict[int, FollowerGains] = {}
    errors: list[DesignError] = []
    total = len(sc.followers)
    for done, f in enumerate(sc.followers, 1):
        try:
            gains[f.id] = _follower_gains(sc, f, method, keep_given, strict, cache)
        except DesignError as e:
            errors.append(e)
        if progress is not None:
            progress(done, total)
    if errors:
        first = errors[0]
        own = first.detail
        more = "" if len(errors) == 1 else "also " + "; ".join(
            f"follower {e.agent}: {e.condition}" for e in errors[1:4]) + (
            f"; ... ({len(errors) - 4} more)" if len(errors) > 4 else "")
        raise DesignError(first.agent, first.condition, first.value, "; ".join(x for x in (own, more) if x))
    mu = scenario_mu(sc, cache.bounds())
    a1 = assumption1(sc.leader.A)
    return Design(mu=mu, followers=gains, method=method, controller=sc.controller,
                  P0=a1.P0 if a1.holds else None)


def design_scenario(sc: Scenario, method: str = "lp", keep_given: bool = False,
                    cache: ModelCache | None = None, progress: Progress | None = None) -> Design:
    """Design every follower (``keep_given``: keep the scenario's K1/K3); DesignError if impossible.
    ``progress``: as for :func:`resolve_design`."""
    return resolve_design(sc, method=method, keep_given=keep_given, strict=True, cache=cache, progress=progress)
