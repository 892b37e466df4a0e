"""``poscon.reproduce("paper")``: every claim of the paper's Sections 4-5 beside what poscon measures.

One command: check the scenario, audit the published gains, simulate both controllers with the
published gains, Monte Carlo over initial conditions, simulate ``paper-repaired`` for contrast,
and write ``REPORT.md`` with the figures. Each claim gets a verdict computed from the numbers
(never typed in by hand): ``holds``, ``fails``, ``reproduced``, ``not reproduced``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from poscon import _inputs
from poscon.shared import atomic
from poscon.shared.errors import ScenarioError
from poscon.shared.record.derived import POSITIVITY_TOL

# The paper's printed regulator solutions (Section 5), to 4 decimals.
PAPER_XU: dict[int, tuple[list[list[float]], list[list[float]]]] = {
    1: ([[0.2939, 0.2456, 0.1952], [0.2873, 0.2486, 0.1823], [0.3531, 0.3772, 0.1524]], [[0.1011, 0.0078, 0.1439]]),
    3: ([[1.0, 1.0, 0.5], [1.0, 0.5, 1.0]], [[0.0, 0.0, 0.0]]),
    5: ([[1.0, 1.0, 0.5]], [[0.5, 0.0, 0.75]]),
}
PAPER_XU[2] = PAPER_XU[1]
PAPER_XU[4] = PAPER_XU[3]
PRINT_TOL = 5e-5
"""The paper prints X_i, U_i and K1_i to 4 decimals: half a unit of the last printed digit."""
OBSERVER_SETTLED = 1e-2
"""Fig. 2a's "||w~_i|| converges to 0 quickly", read as: below this at T."""


@dataclass(frozen=True)
class Claim:
    where: str
    """Section, lemma or figure of the paper."""
    claim: str
    measured: str
    verdict: str
    """Computed from the numbers: "holds", "fails ...", "reproduced ...", "not checked", ..."""


@dataclass(frozen=True)
class Reproduction:
    """What ``reproduce`` wrote and concluded."""

    out: Path
    """The directory: REPORT.md, checks-*.json, montecarlo.*, simulate-{output,state,repaired}/."""
    claims: tuple[Claim, ...]

    @property
    def report(self) -> Path:
        return self.out / "REPORT.md"


def _checks(report: dict[str, Any], cid: str) -> list[dict[str, Any]]:
    return [c for c in report["checks"] if c["id"] == cid]


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _per_agent(report: dict[str, Any], cid: str, what: str, where: str, claim: str) -> Claim:
    rows = _checks(report, cid)
    if not rows:
        return Claim(where, claim, f"check {cid} not available", "not checked")
    key = "agent" if rows[0].get("agent") is not None else "graph"
    parts = [f"{r.get(key)}: {'ok' if r['passed'] else 'FAILS'} ({what} {_fmt(r['value'])})" for r in rows]
    bad = [str(r.get(key)) for r in rows if not r["passed"]]
    verdict = "holds" if not bad else f"fails ({'followers' if key == 'agent' else 'graphs'} {', '.join(bad)})"
    return Claim(where, claim, "; ".join(parts), verdict)


def decay(traj, window: int = 50) -> tuple[float, float]:
    """(per-step factor of max_i |e_i| over the last ``window`` steps, max_i |e_i(T)|)."""
    e = np.max([np.abs(f.e.reshape(len(traj.k), -1)).max(axis=1) for f in traj.followers.values()], axis=0)
    w = min(window, len(e) - 1)
    return float((e[-1] / e[-1 - w]) ** (1 / w)) if e[-1 - w] > 0 else 0.0, float(e[-1])


def algorithm1_identity_gains(sc) -> dict[int, tuple[np.ndarray, float]]:
    """K1 = -(B^T Q^-1 B)^-1 B^T Q^-1 A with Q = I, and min entry of A + B K1, per follower with a given K1."""
    out = {}
    for f in sc.followers:
        if f.K1 is not None:
            K = -np.linalg.solve(f.B.T @ f.B, f.B.T @ f.A)
            out[f.id] = (K, float((f.A + f.B @ K).min()))
    return out


def claims_for(report: dict[str, Any], cop: dict[str, Any], design, runs: dict[str, dict[str, Any]],
               mc: dict[str, Any], repaired: dict[str, Any], sc=None, traj=None) -> list[Claim]:
    out: list[Claim] = []
    lead = _checks(report, "leader.nonnegative") + _checks(report, "follower.nonnegative")
    bad = [str(c.get("agent")) for c in lead if not c["passed"]]
    out.append(Claim("Sec. 5, Lemma 1", "all agents are positive (A_i, B_i, C_i >= 0)",
                     f"{len(lead)} agents checked" + (f"; negative entries in {', '.join(bad)}" if bad else ""),
                     "holds" if not bad else "fails"))
    a1 = _checks(report, "leader.assumption1")
    out.append(Claim("Sec. 5, Assumption 1", "Assumption 1 holds with P0 = I",
                     (f"{a1[0]['detail']} (value {_fmt(a1[0]['value'])})" if a1 else "not checked"),
                     ("holds" if a1 and a1[0]["passed"] else "fails") if a1 else "not checked"))
    out.append(_per_agent(report, "follower.positively_stabilizable", "best reachable rho(A+BK) =",
                          "Sec. 5", "every follower is positively stabilizable"))
    out.append(_per_agent(report, "follower.positively_detectable", "best reachable rho(A-LC) =",
                          "Sec. 5", "every follower is positively detectable"))
    # printed X_i, U_i against ours
    diffs = []
    for fid, (Xp, Up) in PAPER_XU.items():
        g = design.followers.get(fid)
        if g is None:
            continue
        diffs.append((fid, max(float(np.abs(g.X - np.array(Xp)).max()), float(np.abs(g.U - np.array(Up)).max()))))
    worst = max(d for _, d in diffs) if diffs else float("nan")
    out.append(Claim("Sec. 5", "the regulator solutions X_i, U_i printed in the paper",
                     "max |ours - printed| per follower: " + ", ".join(f"{f}: {d:.1e}" for f, d in diffs),
                     "reproduced (4 decimals)" if worst <= PRINT_TOL else "not reproduced"))
    out.append(_per_agent(report, "follower.regulator", "residual", "Sec. 5, Assumption 3",
                          "X_i >= 0, U_i >= 0 solve the regulator equations"))
    out.append(_per_agent(report, "graph.assumption2", "lambda_min(H_p) =", "Sec. 5, Assumption 2",
                          "G1 and G2 have a spanning tree rooted at the leader; follower subgraphs bidirected, connected"))
    mu = report.get("mu", {})
    pb = _checks(report, "mu.paper_bound")
    out.append(Claim("Sec. 5, Lemma 2", "mu = 0.3 is admissible, 0 < mu < 1/(N+1)",
                     f"mu = {_fmt(mu.get('value'))}, 1/(N+1) = {_fmt(mu.get('paper_bound'))}; exact nonnegativity "
                     f"bound {_fmt(mu.get('nonnegativity_bound'))}, convergence bound {_fmt(mu.get('convergence_bound'))}",
                     ("holds" if pb and pb[0]["passed"] else "fails (the Lemma's condition); the exact bounds "
                      + ("hold" if all(c["passed"] for c in _checks(report, "mu.nonnegativity") + _checks(report, "mu.convergence"))
                         else "fail too")) if pb else "not checked"))
    for cid, text in (("gains.closed_loop_nonnegative", "published K1: A_i + B_i K1_i >= 0"),
                      ("gains.closed_loop_schur", "published K1: A_i + B_i K1_i Schur"),
                      ("gains.K1_nonpositive", "published K1_i <= 0"),
                      ("gains.K2_nonnegative", "K2_i = U_i - K1_i X_i >= 0"),
                      ("gains.observer_nonnegative", "published K3: A_i - K3_i C_i >= 0"),
                      ("gains.observer_schur", "published K3: A_i - K3_i C_i Schur"),
                      ("gains.K3_nonnegative", "published K3_i >= 0")):
        out.append(_per_agent(report, cid, "value", "Sec. 5, Algorithm 1", text))
    if sc is not None:
        alg = algorithm1_identity_gains(sc)
        same = [fid for fid, (K, _) in alg.items() if np.abs(K - sc.follower(fid).K1).max() <= PRINT_TOL]
        worst = min((m for fid, (_, m) in alg.items() if fid in same), default=float("nan"))
        out.append(Claim("Sec. 5, Algorithm 1", "K1 was chosen by Algorithm 1 (step a: a feasible diagonal Q)",
                         f"the published K1 of followers {', '.join(map(str, same)) or '-'} equals Algorithm 1's "
                         f"formula with Q = I to 4 decimals; with that Q, min entry of A + B K1 = {_fmt(worst)}",
                         "Q = I does not satisfy condition (a)" if same and worst < 0 else
                         ("holds" if same else "not reproduced")))
    theorems_hold = all(c["passed"] for c in report["checks"] if not c["id"].startswith("lyapunov.common_linear"))
    out.append(Claim("Sec. 5", "Theorems 1 and 2 apply to the example",
                     "every hypothesis and gain property above" + (" holds" if theorems_hold else " must hold; some fail"),
                     "holds" if theorems_hold else "fails: the theorems do not cover this example"))
    sim = runs["output"]
    f2 = sim["followers"].get("2", {})
    out.append(Claim("Sec. 5, Fig. 2a", "the observer errors ||w~_i|| converge to 0 quickly",
                     "||w~_i(T)||: " + ", ".join(f"{i}: {_fmt(f['final_observer_error'])}" for i, f in sim["followers"].items())
                     + f" at T = {sim['steps']}",
                     "holds" if all(f["final_observer_error"] is not None and f["final_observer_error"] < OBSERVER_SETTLED
                                    for f in sim["followers"].values()) else "fails"))
    out.append(Claim("Sec. 5, Fig. 2b", "w_2(k) stays nonnegative",
                     f"min entry of w_2 = {_fmt(f2.get('min_observer_entry'))}",
                     "holds" if f2.get("min_observer_entry") is not None and f2["min_observer_entry"] >= -POSITIVITY_TOL else "fails"))
    tol = sim["tolerances"]["convergence_abs"]
    rate, last = decay(traj) if traj is not None else (float("nan"), float("nan"))
    more = (np.log(tol / last) / np.log(rate)) if 0 < rate < 1 and last > tol else 0.0
    out.append(Claim("Sec. 5, Fig. 3", "the tracking errors e_i converge to 0 (output feedback)",
                     f"max |e_i(T)| = {_fmt(last)} at T = {sim['steps']}, shrinking by {rate:.4f} per step over "
                     f"the last 50 steps" + (f": about {more:.0f} more steps to reach {tol:.2g}" if more else ""),
                     "holds" if sim["converged"] else ("converging (exponentially), not yet within tolerance at T"
                                                       if rate < 1 else "fails")))
    mc2 = mc["followers"].get("2", {})
    out.append(Claim("Sec. 5, Fig. 4", "x_2(k) stays nonnegative",
                     f"seed {sim.get('seed')}: first negative step {_fmt(f2.get('first_negative_step'))}, min "
                     f"{_fmt(f2.get('min_state'))}; Monte Carlo: negative in {100 * mc2.get('negative_fraction', 0):.1f}% "
                     f"of {mc['runs']} runs (worst {_fmt(mc2.get('worst_min_state'))})",
                     "holds" if f2.get("first_negative_step") is None and mc2.get("negative_runs", 1) == 0 else "fails"))
    out.append(Claim("Sec. 5", "all follower states stay nonnegative (output feedback / state feedback)",
                     f"output feedback: {'ok' if runs['output']['positivity_ok'] else 'negative states'}; state feedback: "
                     f"{'ok' if runs['state']['positivity_ok'] else 'negative states'}; Monte Carlo (output): "
                     f"{100 * mc['any_negative_fraction']:.1f}% of runs have a negative follower state",
                     "holds" if runs["output"]["positivity_ok"] and runs["state"]["positivity_ok"]
                     and mc["any_negative_fraction"] == 0 else "fails"))
    cc = _checks(cop, "lyapunov.common_linear_copositive")
    out.append(Claim("Sec. 4.1", "no common linear copositive Lyapunov function exists for the example",
                     (cc[0]["detail"] if cc else "not checked"),
                     ("holds (none exists)" if not cc[0]["passed"] else "fails (one exists)") if cc else "not checked"))
    cq = _checks(cop, "lyapunov.common_quadratic")
    out.append(Claim("Sec. 4.1", "the common quadratic Lyapunov function of Lemma 2 works there",
                     (f"decrease factor {_fmt(cq[0]['value'])}: {cq[0]['detail']}" if cq else "not checked"),
                     ("holds" if cq[0]["passed"] else "fails") if cq else "not checked"))
    out.append(Claim("contrast", "paper-repaired (followers 3, 4 replaced, every gain designed by poscon)",
                     f"positivity {'ok' if repaired['positivity_ok'] else 'VIOLATED'}, max |e_i(T)| = "
                     f"{_fmt(repaired['max_final_abs_error'])}, V monotone: {repaired['lyapunov_monotone']}",
                     "holds" if repaired["positivity_ok"] and repaired["converged"] else "fails"))
    return out


def write_report(path: Path, claims: list[Claim], extras: dict[str, str]) -> None:
    lines = ["# poscon reproduce paper", "",
             "Every claim of the paper's Sections 4-5 beside what poscon measured. Verdicts are computed from "
             "the numbers by `poscon reproduce paper`; rerun it to regenerate this file.", "",
             "| where | the paper says | poscon measured | verdict |", "|---|---|---|---|"]
    esc = lambda s: s.replace("|", "\\|").replace("\n", " ")  # noqa: E731
    for c in claims:
        lines.append(f"| {esc(c.where)} | {esc(c.claim)} | {esc(c.measured)} | **{esc(c.verdict)}** |")
    lines += [""]
    for title, body in extras.items():
        lines += [f"## {title}", "", body, ""]
    atomic.write_text(path, "\n".join(lines) + "\n")


def reproduce(what: str = "paper", *, out: "str | Path | None" = None, runs: int = 200,
              echo: Callable[[str], None] | None = None,
              progress: Callable[[int, int], None] | None = None) -> Reproduction:
    """Check ``paper`` and ``paper-copositive``, audit the published gains, simulate both
    controllers with them, run ``runs`` Monte Carlo runs, simulate ``paper-repaired`` for contrast,
    and write REPORT.md with the figures into ``out`` (default runs/reproduce-paper-<time>).
    ``echo(text)`` is told each result as it is known; ``progress`` follows the Monte Carlo runs."""
    if what != "paper":
        raise ScenarioError("reproduce", f"only 'paper' can be reproduced, not {what!r}")
    _inputs.at_least("runs", runs, 1)
    from poscon._check import check
    from poscon._montecarlo import format_result, study, write_histogram
    from poscon._simulate import simulate, write
    from poscon.shared.record.rundir import default_run_dir
    from poscon.shared.record.summary import format_summary

    say = echo or (lambda _text: None)
    where = Path(out) if out is not None else default_run_dir("reproduce", "paper")
    where.mkdir(parents=True, exist_ok=True)
    sc = _inputs.scenario("paper")
    design = _inputs.run_design(None, sc)
    report = check(sc).to_dict()
    atomic.write_json(where / "checks-paper.json", report)
    cop = check("paper-copositive").to_dict()
    atomic.write_json(where / "checks-paper-copositive.json", cop)
    say(f"checks: paper {'all pass' if report['ok'] else 'some FAIL'}; "
        f"paper-copositive {'all pass' if cop['ok'] else 'some FAIL'}")

    results: dict[str, dict[str, Any]] = {}
    trajs = {}
    for ctrl in ("output", "state"):
        traj = trajs[ctrl] = write(simulate(sc, design=design, controller=ctrl), where / f"simulate-{ctrl}",
                                   title=f"paper ({ctrl} feedback, published gains)")
        results[ctrl] = {**traj.summary(), "seed": traj.scenario.seed}
        say(f"\n{ctrl} feedback, published gains:\n{format_summary(results[ctrl])}")
    mc = study(sc, design, runs, seed=0, progress=progress)
    atomic.write_json(where / "montecarlo.json", mc)
    write_histogram(mc, where / "montecarlo.png")
    say("\n" + format_result(mc))
    repaired = simulate("paper-repaired", out=where / "simulate-repaired").summary()

    claims = claims_for(report, cop, design, results, mc, repaired, sc=sc, traj=trajs["output"])
    figs = "\n".join(f"![{name}](simulate-output/figures/{name}.png)" for name in
                     ("observer_error", "observer_state", "tracking_error", "plant_state", "min_state"))
    write_report(where / "REPORT.md", claims, {
        "Figures (output feedback, published gains, seed %d)" % sc.seed: figs,
        "Monte Carlo over initial conditions": "```\n" + format_result(mc) + "\n```\n\n![histogram](montecarlo.png)",
        "paper-repaired for contrast": "![x](simulate-repaired/figures/plant_state.png)\n"
                                        "![e](simulate-repaired/figures/tracking_error.png)",
        "Checks": "`checks-paper.json` and `checks-paper-copositive.json` hold every check with its evidence.",
    })
    return Reproduction(out=where, claims=tuple(claims))
