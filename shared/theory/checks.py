"""Every hypothesis of the paper, checked numerically, as typed frozen results.

``run_checks(sc, design=None)`` returns a :class:`CheckReport`; README "Checks" lists every check id,
what it computes, its ``value`` and when it passes. Which gains are audited: the design passed in
(e.g. ``--design FILE``), else the scenario's given K1/K3 where it has them, designed ones
otherwise (``resolve_design`` with best-effort gains for followers that cannot be designed, so a
failing follower still shows its best closed loop); each gains.* detail says which.

One check is *informational* (``required = False``): ``lyapunov.common_linear_copositive``. No
theorem of the paper assumes a common linear copositive Lyapunov function (Section 4.1 shows it
can fail to exist while Lemma 2's quadratic one exists), so its absence is reported, with the
Farkas certificate, but does not make the report fail.
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np
from poscon.shared.theory.copositive import common_linear_copositive, describe_certificate, observer_modes
from poscon.shared.theory.design import ModelCache, resolve_design, verify_gains
from poscon.shared.errors import SolverError
from poscon.shared.model.gains import Design
from poscon.shared.model.graphs import assumption2_sparse
from poscon.shared.model.load import builtin_names
from poscon.shared.theory.lyapunov import assumption1, common_quadratic
from poscon.shared.theory.regulator import residual as regulator_residual
from poscon.shared.model.scenario import Scenario
from poscon.shared.theory.stepsize import MuBounds, contraction_factor, scenario_mu
from poscon.shared.theory.tolerances import COPOSITIVE_MAX_DIM, NONNEG_TOL, REGULATOR_TOL, SCHUR_MARGIN, is_nonneg, spectral_radius


@dataclass(frozen=True)
class CheckResult:
    id: str
    """e.g. "follower.positively_stabilizable"."""
    agent: int | None
    """Follower id (0 = leader), or None for scenario-wide checks."""
    graph: str | None
    """Graph name for per-graph checks."""
    passed: bool
    value: float | None
    """The evidence (README "Checks", per id); None when there is no finite number."""
    detail: str
    required: bool = True
    """False for informational checks, which do not affect ``CheckReport.ok``."""


@dataclass(frozen=True)
class MuReport:
    value: float
    """The mu audited (the design's, else the scenario's or the automatic one)."""
    paper_bound: float
    nonnegativity_bound: float
    convergence_bound: float
    auto: float
    contraction: float
    """max_{p,i} |1 - mu lambda_i(H_p)| at ``value``."""
    lambda_min: float
    lambda_max: float


def _num(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


REPR_FAILURES = 10
"""Failures listed by ``repr(report)``; the rest are counted."""


def _who(agent: int | None) -> str:
    return "" if agent is None else ("leader" if agent == 0 else f"f{agent}")


@dataclass(frozen=True)
class CheckReport:
    """The verdict on a scenario: one :class:`CheckResult` per check, in a fixed order.

    Iterable (``for c in report``) and sized; ``ok`` and ``failed()`` count required checks only
    (informational ones never fail a report). ``str()`` is the terminal table, ``repr()`` one line
    per failure, ``_repr_html_()`` the table for notebooks, ``to_dict()`` the ``--json`` object."""

    scenario: str
    checks: tuple[CheckResult, ...]
    mu: MuReport
    gains_from: str
    """What the gains.* checks audited: "designed (lp)", "design file d.json", ..."""

    @property
    def ok(self) -> bool:
        return all(c.passed for c in self.checks if c.required)

    def failed(self) -> tuple[CheckResult, ...]:
        """The required checks that did not pass, in report order."""
        return tuple(c for c in self.checks if c.required and not c.passed)

    def __iter__(self) -> Iterator[CheckResult]:
        return iter(self.checks)

    def __len__(self) -> int:
        return len(self.checks)

    def to_dict(self) -> dict[str, Any]:
        """The ``poscon check --json`` object (strict JSON: non-finite values become None)."""
        return {
            "scenario": self.scenario,
            "ok": self.ok,
            "checks": [
                {"id": c.id, "agent": c.agent, "graph": c.graph, "passed": bool(c.passed),
                 "value": _num(c.value), "detail": c.detail}
                for c in self.checks
            ],
            "mu": {"value": _num(self.mu.value), "paper_bound": _num(self.mu.paper_bound),
                   "nonnegativity_bound": _num(self.mu.nonnegativity_bound),
                   "convergence_bound": _num(self.mu.convergence_bound)},
        }

    to_json = to_dict  # the name the run record's writers use

    def _rows(self) -> list[tuple[str, str, str, str, str, str]]:
        """(status, id, agent, graph, value, detail) as the table shows them."""
        rows = []
        for c in self.checks:
            status = "pass" if c.passed else ("FAIL" if c.required else "info")
            who = _who(c.agent)
            val = "-" if _num(c.value) is None else f"{c.value:.6g}"
            rows.append((status, c.id, who, c.graph or "", val, c.detail))
        return rows

    def _mu_line(self) -> str:
        m = self.mu
        return (f"mu = {m.value:.6g}: paper bound 1/(N+1) = {m.paper_bound:.6g}, nonnegativity bound "
                f"{m.nonnegativity_bound:.6g}, convergence bound 2/lambda_bar = {m.convergence_bound:.6g}, "
                f"auto {m.auto:.6g}, contraction max|1 - mu lambda| = {m.contraction:.6g}")

    def _verdict(self) -> str:
        nfail = len(self.failed())
        return (f"{'OK' if self.ok else 'FAILED'}: {len(self.checks) - nfail} of {len(self.checks)} checks "
                f"passed or informational, {nfail} failed")

    def format_table(self) -> str:
        rows = self._rows()
        w = [max(len(r[k]) for r in rows + [("", "check", "agent", "graph", "value", "")]) for k in range(5)]
        head = f"{'':<{w[0]}}  {'check':<{w[1]}}  {'agent':<{w[2]}}  {'graph':<{w[3]}}  {'value':>{w[4]}}  detail"
        lines = [f"scenario {self.scenario}: gains audited: {self.gains_from}", head]
        lines += [f"{r[0]:<{w[0]}}  {r[1]:<{w[1]}}  {r[2]:<{w[2]}}  {r[3]:<{w[3]}}  {r[4]:>{w[4]}}  {r[5]}" for r in rows]
        lines.append(self._mu_line())
        lines.append(self._verdict())
        return "\n".join(lines)

    __str__ = format_table

    def __repr__(self) -> str:
        bad = self.failed()
        lines = [f"<CheckReport {self.scenario}: {self._verdict()}>"]
        lines += [f"  FAIL {' '.join(filter(None, (c.id, _who(c.agent), c.graph)))}: {c.detail}"
                  for c in bad[:REPR_FAILURES]]
        if len(bad) > REPR_FAILURES:
            lines.append(f"  ... {len(bad) - REPR_FAILURES} more (print(report) shows every check)")
        return "\n".join(lines)

    def _repr_html_(self) -> str:
        """The table for notebooks: every value HTML-escaped, failures in bold."""
        colour = {"pass": "#1a7f37", "FAIL": "#cf222e", "info": "#6e7781"}
        cells = "".join(
            f"<tr><td style='color:{colour[r[0]]}'>{'<b>FAIL</b>' if r[0] == 'FAIL' else r[0]}</td>"
            + "".join(f"<td>{html.escape(v)}</td>" for v in r[1:5])
            + f"<td style='text-align:left'>{html.escape(r[5])}</td></tr>"
            for r in self._rows())
        head = "".join(f"<th>{h}</th>" for h in ("", "check", "agent", "graph", "value", "detail"))
        return (f"<p><b>scenario {html.escape(self.scenario)}</b>: gains audited: {html.escape(self.gains_from)}</p>"
                f"<table><thead><tr>{head}</tr></thead><tbody>{cells}</tbody></table>"
                f"<p>{html.escape(self._mu_line())}<br><b>{html.escape(self._verdict())}</b></p>")


def _fmt(M: np.ndarray, digits: int = 4) -> str:
    return np.array2string(np.asarray(M, float) + 0.0, precision=digits, suppress_small=True,
                           separator=", ", max_line_width=10_000).replace("\n", "")


def _stab_detail(st, what: str, pair: str) -> str:
    if not math.isfinite(st.rho):
        return f"no K makes {pair} nonnegative (LP infeasible)"
    verdict = "< 1" if st.stabilizable else ">= 1: not " + what
    return (f"best spectral radius of a nonnegative {pair} is {st.rho:.6g} {verdict} "
            f"(exact LP + bisection: infimum in [{st.lower:.6g}, {st.rho:.6g}]); a best K = {_fmt(st.K)}")


def run_checks(sc: Scenario, design: Design | None = None, design_source: str = "design file",
               method: str = "lp") -> CheckReport:
    """Check every hypothesis (and the gains a run would use); see the module docstring."""
    out: list[CheckResult] = []
    add = out.append
    cache = ModelCache(sc)
    bounds: MuBounds = cache.bounds()
    A0 = np.asarray(sc.leader.A, float)
    C0 = np.asarray(sc.leader.C, float)

    # ---- leader
    lmin = float(min(A0.min(), C0.min()))
    add(CheckResult("leader.nonnegative", 0, None, lmin >= 0, lmin,
                    "A0, C0 >= 0 (Lemma 1)" if lmin >= 0 else f"min entry of A0, C0 is {lmin:.6g} < 0"))
    a1 = assumption1(A0)
    add(CheckResult("leader.assumption1", 0, None, a1.holds, a1.value,
                    (f"P0 = diag({_fmt(a1.P0)}) ({a1.method}): lambda_max(A0^T P0 A0 - P0) = {a1.value:.3g} <= 0"
                     if a1.holds else
                     f"no diagonal P0 > 0 with A0^T P0 A0 - P0 <= 0: best lambda_max = {a1.value:.6g}")))

    # ---- followers (hypotheses)
    for f in sc.followers:
        mins = {k: float(np.min(getattr(f, k))) for k in ("A", "B", "C")}
        neg = [k for k, v in mins.items() if v < 0]
        fm = min(mins.values())
        add(CheckResult("follower.nonnegative", f.id, None, not neg, fm,
                        "A, B, C >= 0 (Lemma 1: the follower is a positive system)" if not neg else
                        "negative entry in " + ", ".join(f"{k} (min {mins[k]:.6g})" for k in neg)))
        st = cache.stabilization(f)
        add(CheckResult("follower.positively_stabilizable", f.id, None, st.stabilizable, st.rho,
                        _stab_detail(st, "positively stabilizable", "A + B K")))
        dt = cache.detection(f)
        add(CheckResult("follower.positively_detectable", f.id, None, dt.stabilizable, dt.rho,
                        _stab_detail(dt, "positively detectable", "A^T + C^T K'")))
        reg = cache.regulator(f)
        det = reg.detail + (f": X = {_fmt(reg.X)}, U = {_fmt(reg.U)}" if reg.solvable else "")
        add(CheckResult("follower.regulator", f.id, None, reg.holds, reg.residual, det))

    # ---- graphs
    for g, spec in zip(sc.graphs, bounds.spectra):
        a2 = assumption2_sparse(g, sc.ids)
        why = []
        if a2.unreachable:
            why.append(f"followers {list(a2.unreachable)[:10]} have no path from the leader")
        if a2.one_way:
            why.append(f"one-way arcs {[list(a) for a in a2.one_way[:10]]} (not bidirected)")
        if not a2.strongly_connected:
            why.append(f"follower subgraph not strongly connected ({a2.components} components)")
        add(CheckResult("graph.assumption2", None, g.name, a2.holds, spec.lambda_min,
                        ("spanning tree rooted at the leader, follower subgraph bidirected and strongly connected; "
                         f"H_p positive definite, lambda_min = {spec.lambda_min:.6g}, lambda_max = {spec.lambda_max:.6g}")
                        if a2.holds else "; ".join(why)))

    # ---- mu
    mu = float(design.mu) if design is not None else scenario_mu(sc, bounds)
    given_mu = "design" if design is not None else ("auto" if sc.mu == "auto" else "scenario")
    contraction = contraction_factor(mu, bounds.lambda_min, bounds.lambda_max)
    pb, nb, cb = bounds.paper_bound, bounds.nonnegativity_bound, bounds.convergence_bound
    add(CheckResult("mu.paper_bound", None, None, 0 < mu < pb, pb,
                    f"mu = {mu:.6g} ({given_mu}) {'<' if mu < pb else '>='} 1/(N+1) = {pb:.6g} (Lemma 2's condition)"))
    maxdiag = max(s.max_diag for s in bounds.spectra)
    diagmin = 1.0 - mu * maxdiag
    add(CheckResult("mu.nonnegativity", None, None, mu > 0 and diagmin >= -NONNEG_TOL, diagmin,
                    f"min_p min_i (I - mu H_p)_ii = 1 - mu max (H_p)_ii = {diagmin:.6g}; I - mu H_p >= 0 for every "
                    f"graph iff mu <= 1/max_p max_i (H_p)_ii = {nb:.6g} (exact)"))
    conv_ok = 0 < mu < cb and bounds.lambda_min > 0
    add(CheckResult("mu.convergence", None, None, conv_ok, contraction,
                    f"max_p,i |1 - mu lambda_i(H_p)| = {contraction:.6g} ({'< 1' if conv_ok else '>= 1'}); "
                    f"mu < 2/lambda_bar = {cb:.6g} with lambda in [{bounds.lambda_min:.6g}, {bounds.lambda_max:.6g}]"))

    # ---- gains
    if design is None:
        design = resolve_design(sc, method=method, keep_given=True, strict=False, cache=cache)
        any_given = any(f.K1 is not None or f.K3 is not None for f in sc.followers)
        gains_from = "given in the scenario where present, else designed (" + method + ")" if any_given \
            else f"designed ({method})"
        from_file = False
    else:
        gains_from = design_source
        from_file = True
    observer = sc.controller == "output"
    for f in sc.followers:
        g = design.for_follower(f.id)
        A, B, C = (np.asarray(v, float) for v in (f.A, f.B, f.C))
        if from_file:
            src1 = src3 = design_source
        else:
            src1 = "given" if f.K1 is not None else (
                "designed" if cache.gain(f, "K1", method).ok else "best-effort (no admissible K1 exists)")
            src3 = "given" if f.K3 is not None else (
                "designed" if cache.gain(f, "K3", method).ok else "best-effort (no admissible K3 exists)")
        M = A + B @ g.K1
        add(CheckResult("gains.closed_loop_nonnegative", f.id, None, is_nonneg(M), float(M.min()),
                        f"{src1} K1 = {_fmt(g.K1)}: min entry of A + B K1 = {M.min():.6g}"))
        r = spectral_radius(M)
        add(CheckResult("gains.closed_loop_schur", f.id, None, r < 1 - SCHUR_MARGIN, r,
                        f"{src1} K1: spectral radius of A + B K1 = {r:.6g}"))
        add(CheckResult("gains.K1_nonpositive", f.id, None, is_nonneg(-g.K1), float(g.K1.max()),
                        f"{src1} K1: max entry {g.K1.max():.6g}"))
        add(CheckResult("gains.K2_nonnegative", f.id, None, is_nonneg(g.K2), float(g.K2.min()),
                        f"K2 = U - K1 X = {_fmt(g.K2)}"))
        if from_file:
            res = regulator_residual(A, B, C, A0, C0, g.X, g.U)
            okx = res <= REGULATOR_TOL * max(1.0, float(np.abs(A).max())) and is_nonneg(g.X) and is_nonneg(g.U)
            add(CheckResult("gains.regulator", f.id, None, okx, res,
                            f"the design's X, U: residual {res:.3g}, min X {g.X.min():.4g}, min U {g.U.min():.4g}"))
        if observer:
            F = A - g.K3 @ C
            add(CheckResult("gains.observer_nonnegative", f.id, None, is_nonneg(F), float(F.min()),
                            f"{src3} K3 = {_fmt(g.K3)}: min entry of A - K3 C = {F.min():.6g}"))
            rf = spectral_radius(F)
            add(CheckResult("gains.observer_schur", f.id, None, rf < 1 - SCHUR_MARGIN, rf,
                            f"{src3} K3: spectral radius of A - K3 C = {rf:.6g}"))
            add(CheckResult("gains.K3_nonnegative", f.id, None, is_nonneg(g.K3), float(g.K3.min()),
                            f"{src3} K3: min entry {g.K3.min():.6g}"))

    # ---- Lyapunov functions of the observer error system
    dim = sc.N * sc.leader.n
    cop = None
    why = ""
    if dim > COPOSITIVE_MAX_DIM:
        why = f"not computed: state dimension N n0 = {dim} > {COPOSITIVE_MAX_DIM}"
    else:
        try:
            cop = common_linear_copositive(observer_modes(sc, mu))
        except SolverError as e:
            why = f"LP could not decide: {e}"
    if cop is None:
        add(CheckResult("lyapunov.common_linear_copositive", None, None, False, None,
                        "informational (no theorem needs it): " + why, required=False))
    else:
        add(CheckResult("lyapunov.common_linear_copositive", None, None, cop.exists,
                        cop.factor if cop.exists else None,
                        (f"v^T w~ with v = {_fmt(cop.v / cop.v.min(), 3) if dim <= 30 else '(v >= 1)'} "
                         f"decreases by at least the factor {cop.factor:.6g} under every graph")
                        if cop.exists else
                        "informational (no theorem needs it): " + describe_certificate(sc, cop),
                        required=False))
    P0 = a1.P0 if a1.P0 is not None else np.ones(sc.leader.n)
    quad = common_quadratic(sc, mu, P0, bounds)
    add(CheckResult("lyapunov.common_quadratic", None, None, quad.factor < 1.0, quad.factor,
                    f"V = w~^T (I (x) P0) w~, P0 = diag({_fmt(P0)}): V(k+1) <= {quad.factor:.6g} V(k) for every graph "
                    f"(max_p ||I - mu H_p||^2 ||P0^1/2 A0 P0^-1/2||^2; ||I - mu H_p|| = "
                    f"{', '.join(f'{x:.4g}' for x in quad.per_graph)}; paper's bound max|1 - mu lambda|^2 = "
                    f"{quad.paper_bound:.6g})"))

    mr = MuReport(value=mu, paper_bound=pb, nonnegativity_bound=nb, convergence_bound=cb, auto=bounds.auto,
                  contraction=contraction, lambda_min=bounds.lambda_min, lambda_max=bounds.lambda_max)
    return CheckReport(scenario=sc.name, checks=tuple(out), mu=mr, gains_from=gains_from)


HINT_IDS = 10
"""Followers named by ``gains_hint``; more are elided."""


def gains_hint(sc: Scenario, design: Design) -> str | None:
    """One line saying why a run with these gains may look failed, or None when every follower's
    gains have the properties the theorems assume (``design.verify_gains``: numpy only, no solver).

    Printed after the summary table by ``poscon simulate`` and ``poscon run``: a run of ``paper``
    goes negative because its published gains violate the hypotheses, not because of the code."""
    observer = sc.controller == "output"
    A0, C0 = np.asarray(sc.leader.A, float), np.asarray(sc.leader.C, float)
    bad = {f.id: problems for f in sc.followers
           if (problems := verify_gains(f, design.for_follower(f.id), A0, C0, observer=observer))}
    if not bad:
        return None
    builtin = sc.source == f"{sc.name}.toml" and sc.name in builtin_names()
    sources = {design.followers[fid].source for fid in bad}
    what = {frozenset({"given"}): "published " if builtin else "given ",
            frozenset({"best-effort"}): "best-effort "}.get(frozenset(sources), "")
    first = next(iter(bad))
    ids = ", ".join(map(str, list(bad)[:HINT_IDS])) + (", ..." if len(bad) > HINT_IDS else "")
    repaired = f"{sc.name}-repaired"
    target = sc.name if builtin else ("SCENARIO" if sc.source.startswith("<") else sc.source)  # "<memory>": no file
    line = (f"why: the {what}gains of follower{'s' if len(bad) > 1 else ''} {ids} violate the paper's hypotheses "
            f"(follower {first}: {bad[first][0]}), so its theorems do not cover this run; "
            f"`poscon check {target}` lists every failing check")
    if builtin and repaired in builtin_names():
        line += f", and `{repaired}` is the same setting with gains that satisfy them"
    return line
