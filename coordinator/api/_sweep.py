"""Studies under faults: one parameter of a fault plan swept over values (``poscon montecarlo
--sweep``, ``poscon.montecarlo(..., sweep=)``), R seeded runs per value.

A sweep is ``NAME=start:stop:step`` (stop included when it is a whole number of steps from start,
within rounding) or ``NAME=v1,v2,...``. NAME is a field of a link fault, and the sweep sets it in
every fault of the plan that has it (``NAME#N``: in fault #N only):

    p                               bernoulli   loss probability per link and step, in [0, 1]
    p_enter, p_exit, loss, loss_good gilbert    the chain's and the states' probabilities, in [0, 1]
    d                               delay       steps of staleness, an integer in [1, MAX_DELAY]

Every value runs the same seeds (run r: seed S + r for the initial states and the plan's draws),
so the values are compared on common random numbers: a Bernoulli link lost at p is lost at every
larger p too (its draw is the same uniform).

Per value (``point``): the fraction of runs converged (the summary's definition), quantiles of the
run's convergence step (the step from which every follower's |e_i| stays within the summary's
tolerance; runs that never settle counted apart), the worst minimum state, and the certified bound
(``theory.fault_checks.fault_summary`` of the run) beside the measured ||w~(T)||_P0 of every run.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from poscon.shared.errors import ScenarioError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from poscon.shared.model.faults import FaultPlan

FIELDS: Mapping[str, str] = {"p": "bernoulli", "p_enter": "gilbert", "p_exit": "gilbert", "loss": "gilbert",
                             "loss_good": "gilbert", "d": "delay"}
"""Sweepable field -> the kind of fault that has it."""

FIGURE = "montecarlo-sweep.png"
"""The sweep's figure in the output directory (beside montecarlo.json)."""

MAX_VALUES = 1000
"""Values a sweep may have at most: a range with a tiny step is a typo, not a study."""

RANGE_SLACK = 1e-9
"""stop counts as included when (stop - start) / step is within this of a whole number."""

DECIMALS = 12
"""Range values are rounded to this many decimals: 0:0.6:0.1 gives 0.3, not 0.30000000000000004."""

QUANTILES = {"p50": 0.5, "p90": 0.9, "max": 1.0}
"""The convergence-step quantiles of a point."""

_NAME = re.compile(r"^(?P<field>[a-z_]+)(?:#(?P<fault>[0-9]+))?$")


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A sweep as written, before it meets a plan."""

    field: str
    """The fault field set (a key of FIELDS)."""
    fault: int | None
    """Only fault #fault (``NAME#N``); None: every fault of the plan with that field."""
    values: tuple[float, ...]
    """The values, in the order given."""

    @property
    def name(self) -> str:
        return self.field if self.fault is None else f"{self.field}#{self.fault}"


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A sweep checked against a plan: which faults it sets, to which values."""

    field: str
    name: str
    """As written: ``p`` or ``p#2``."""
    targets: tuple[int, ...]
    """Numbers of the faults it sets."""
    values: tuple[float | int, ...]
    """Probabilities as floats, delays as ints."""
    plan: "FaultPlan"
    """The plan as given (the other faults and fields stay as they are)."""

    def plan_at(self, value: float | int) -> "FaultPlan":
        """The plan with the swept field of every target set to ``value``."""
        faults = tuple(dataclasses.replace(f, **{self.field: value}) if f.number in self.targets else f
                       for f in self.plan.faults)
        return dataclasses.replace(self.plan, faults=faults)


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ScenarioError("sweep", f"{text.strip()!r} is not a number") from None
    if not math.isfinite(v):
        raise ScenarioError("sweep", f"{text.strip()!r} is not a finite number")
    return v


def _range(text: str) -> tuple[float, ...]:
    parts = text.split(":")
    if len(parts) != 3:
        raise ScenarioError("sweep", f"range {text!r}: expected start:stop:step")
    start, stop, step = (_number(t) for t in parts)
    if step <= 0:
        raise ScenarioError("sweep", f"range {text!r}: the step must be > 0, found {step:g}")
    if stop < start:
        raise ScenarioError("sweep", f"range {text!r} is empty: stop {stop:g} < start {start:g}")
    n = math.floor((stop - start) / step + RANGE_SLACK) + 1
    if n > MAX_VALUES:
        raise ScenarioError("sweep", f"range {text!r} has {n} values, more than {MAX_VALUES}")
    return tuple(round(start + i * step, DECIMALS) for i in range(n))


_GRAMMAR = f"NAME=start:stop:step or NAME=v1,v2,... (NAME: {', '.join(FIELDS)}, or NAME#N for fault #N only)"


def _named(name: str, values: tuple[float, ...], text: str) -> SweepSpec:
    m = _NAME.match(name.strip())
    if m is None:
        raise ScenarioError("sweep", f"{text!r}: expected {_GRAMMAR}")
    return SweepSpec(m["field"], None if m["fault"] is None else int(m["fault"]), values)


def parse_spec(text: str) -> SweepSpec:
    """``NAME=start:stop:step`` or ``NAME=v1,v2,...`` (module docstring), values not yet checked
    against the field's range."""
    name, eq, body = text.partition("=")
    if not eq:
        raise ScenarioError("sweep", f"{text!r}: expected {_GRAMMAR}")
    body = body.strip()
    if not body:
        raise ScenarioError("sweep", f"{text!r}: no values after '='")
    values = _range(body) if ":" in body else tuple(_number(t) for t in body.split(","))
    return _named(name, values, text)


def spec(value: Any) -> SweepSpec:
    """A sweep as the API takes it: the command line's text, or a pair (NAME, values)."""
    if isinstance(value, str):
        return parse_spec(value)
    if not (isinstance(value, (tuple, list)) and len(value) == 2 and isinstance(value[0], str)):
        raise ScenarioError("sweep", f"expected 'NAME=start:stop:step', 'NAME=v1,v2,...' or a pair "
                                     f"(NAME, values), found {value!r}")
    name, values = value
    try:
        items = list(values)
    except TypeError:
        raise ScenarioError("sweep", f"the values of {name!r} are not a sequence: {values!r}") from None
    numbers = []
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ScenarioError("sweep", f"{v!r} is not a finite number")
        numbers.append(float(v))
    return _named(name, tuple(numbers), name)


def _checked_values(s: SweepSpec) -> tuple[float | int, ...]:
    from poscon.shared.model.faults import MAX_DELAY

    if not s.values:
        raise ScenarioError("sweep", f"{s.name}: no values")
    seen = set()
    out: list[float | int] = []
    for v in s.values:
        if v in seen:
            raise ScenarioError("sweep", f"{s.name} = {v:g} is given twice")
        seen.add(v)
        if s.field == "d":
            if not float(v).is_integer() or not 1 <= v <= MAX_DELAY:
                raise ScenarioError("sweep", f"d = {v:g}: a delay is an integer in [1, MAX_DELAY = {MAX_DELAY}]")
            out.append(int(v))
        else:
            if not 0.0 <= v <= 1.0:
                raise ScenarioError("sweep", f"{s.name} = {v:g} is outside [0, 1] (a probability)")
            out.append(float(v))
    return tuple(out)


def resolve(s: SweepSpec, plan: "FaultPlan | None") -> Sweep:
    """The sweep against the plan: refused when there is no plan, when no fault of the plan has
    the field (or fault #N does not), or when a value is outside the field's range."""
    if s.field not in FIELDS:
        raise ScenarioError("sweep", f"unknown parameter {s.field!r}: a sweep sets a fault's "
                                     f"{', '.join(f'{k} ({v})' for k, v in FIELDS.items())}")
    if plan is None:
        raise ScenarioError("sweep", f"{s.name}: no fault plan to vary (give a fault plan, or a scenario "
                                     "with [[fault]] tables)")
    kind = FIELDS[s.field]
    have = tuple(f.number for f in plan.faults if f.kind == kind)
    targets = have if s.fault is None else tuple(n for n in have if n == s.fault)
    if not targets:
        which = "no fault" if s.fault is None else f"fault #{s.fault}"
        kinds = ", ".join(f"#{f.number} {f.kind}" for f in plan.faults)
        raise ScenarioError("sweep", f"{s.name}: {which} of {plan.source} has {s.field} (a {kind} field; "
                                     f"the plan's faults: {kinds})")
    return Sweep(field=s.field, name=s.name, targets=targets, values=_checked_values(s), plan=plan)


# ---- one value's statistics ------------------------------------------------------------------

def _ratio(measured: float, bound: float, log10_bound: float | None) -> float | None:
    """measured / bound; from the logarithms where the bound underflowed to 0."""
    if bound > 0:
        return measured / bound
    if measured == 0:
        return 0.0
    if log10_bound is None:
        return None
    log = math.log10(measured) - log10_bound
    return 10.0 ** log if log < 308 else None


def _median(values: Sequence[float]) -> float | None:
    import numpy as np

    return float(np.median(values)) if len(values) else None


def error_bound(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The bound against the measured error over one value's runs (``point``'s ``error_bound``)."""
    certified = [r for r in runs if r["certified"]]
    finite = [r["measured"] for r in runs if r["measured"] is not None]
    ratios = [_ratio(r["measured"], r["bound"], r["log10_bound"]) for r in certified
              if r["measured"] is not None and r["bound"] is not None]
    return {
        "certified_runs": len(certified),
        "reasons": sorted({why for r in runs for why in r["reasons"]}),
        "median_measured": _median(finite),
        "median_bound": _median([r["bound"] for r in certified if r["bound"] is not None]),
        "max_ratio": None if not ratios or None in ratios else max(ratios),
        "within_bound": all(r["within_bound"] for r in certified) if certified else None,
        "runs_within": sum(bool(r["within_bound"]) for r in certified),
        "measured_per_run": [r["measured"] for r in runs],
        "bound_per_run": [r["bound"] for r in runs],
    }


def point(value: float | int, runs: Sequence[Mapping[str, Any]], study: Mapping[str, Any]) -> dict[str, Any]:
    """One value of the sweep: its statistics, then ``study`` (the per-follower aggregate of the
    no-sweep format: any_negative_fraction, followers, min_state_per_run).

    runs: per run (seed order) ``seed``, ``followers`` (each with ``min_state``), ``converged``,
    ``convergence_step`` (None: never settled), ``drop_share`` and the bound fields of ``error_bound``."""
    import numpy as np

    steps = [r["convergence_step"] for r in runs]
    settled = np.array([s for s in steps if s is not None], dtype=float)
    mins = np.asarray(study["min_state_per_run"], dtype=float)  # the same runs, in the same order
    worst = int(np.argmin(mins))
    return {
        "value": value,
        "converged_fraction": sum(r["converged"] for r in runs) / len(runs),
        "converged_runs": sum(bool(r["converged"]) for r in runs),
        "convergence_step": {k: float(np.quantile(settled, q)) if settled.size else None for k, q in QUANTILES.items()},
        "not_settled_runs": sum(s is None for s in steps),
        "convergence_step_per_run": steps,
        "worst_min_state": float(mins[worst]),
        "worst_seed": int(runs[worst]["seed"]),
        "drop_share": float(np.mean([r["drop_share"] for r in runs])),
        "error_bound": error_bound(runs),
        **study,
    }


def sweep_json(sw: Sweep, points: list[dict[str, Any]], positivity: bool) -> dict[str, Any]:
    """The ``"sweep"`` object of ``montecarlo.json``."""
    return {"parameter": sw.name, "field": sw.field, "faults": list(sw.targets), "kind": FIELDS[sw.field],
            "plan": sw.plan.source, "values": list(sw.values), "positivity_certified": positivity,
            "points": points}


# ---- the table and the figure ----------------------------------------------------------------

def _g(v: float | None, spec: str = ".3g") -> str:
    return "-" if v is None else format(v, spec)


def _within(b: Mapping[str, Any], runs: int) -> str:
    if not b["certified_runs"]:
        return "not certified (" + ", ".join(b["reasons"]) + ")"
    part = "" if b["certified_runs"] == runs else f" ({b['certified_runs']}/{runs} certified)"
    return ("yes" if b["within_bound"] else f"NO ({b['certified_runs'] - b['runs_within']} runs)") + part


def format_sweep(r: Mapping[str, Any]) -> str:
    """The terminal table of a sweep (``montecarlo.json`` content with a ``"sweep"``)."""
    s = r["sweep"]
    name = s["parameter"]
    faults = ", ".join(f"#{n}" for n in s["faults"])
    w = max(8, len(name))
    lines = [f"{r['scenario']}: {name} of fault {faults} ({s['kind']}) in {s['plan']}; {r['runs']} runs per value "
             f"(seeds {r['seed']}..{r['seed'] + r['runs'] - 1}), {r['steps']} steps, {r['controller']} feedback, "
             f"mu = {r['mu']:g}",
             f"{name:>{w}} {'drops':>6} {'converged':>9} {'conv. p50':>9} {'p90':>6} {'max':>6} {'unsettled':>9} "
             f"{'worst min x':>11} {'|w~(T)| p50':>11} {'bound p50':>9} {'max ratio':>9}  within bound"]
    for p in s["points"]:
        q, b = p["convergence_step"], p["error_bound"]
        lines.append(f"{p['value']:>{w}g} {100 * p['drop_share']:>5.1f}% {100 * p['converged_fraction']:>8.1f}% "
                     f"{_g(q['p50'], '.0f'):>9} {_g(q['p90'], '.0f'):>6} {_g(q['max'], '.0f'):>6} "
                     f"{p['not_settled_runs']:>9} {p['worst_min_state']:>11.4g} {_g(b['median_measured']):>11} "
                     f"{_g(b['median_bound']):>9} {_g(b['max_ratio']):>9}  {_within(b, r['runs'])}")
    lines.append("drops: share of the link-steps in use that were dropped; conv.: the step from which every "
                 "|e_i| stays within tolerance (runs that never settle: unsettled)")
    lines.append("|w~(T)|: observer error in the P0 norm; bound: ||Phi(T)||_2 ||S A0^T S^-1||_2 ||w~(0)|| from "
                 "each run's effective graphs; within: measured <= bound up to rounding")
    lines.append("w >= 0 under any drop pattern: " + ("certified (mu within the nonnegativity bound of the "
                                                      "original graphs)" if s["positivity_certified"] else
                                                      "NOT certified (mu above the nonnegativity bound)"))
    return "\n".join(lines)


def _per_run(pts: Sequence[Mapping[str, Any]], f: Any) -> tuple[list[float], list[float]]:
    """(x, y) of every run's f(measured, bound) that is a positive number, for a scatter."""
    xs, ys = [], []
    for p in pts:
        b = p["error_bound"]
        for m, bd in zip(b["measured_per_run"], b["bound_per_run"]):
            y = None if m is None else f(m, bd)
            if y is not None and y > 0:
                xs.append(p["value"])
                ys.append(y)
    return xs, ys


_BELOW: dict[str, Any] = {"loc": "upper center", "bbox_to_anchor": (0.5, -0.16), "fontsize": 8, "frameon": False}
"""Legends under their panel: no place inside is free of curves at every sweep."""


def sweep_figure(r: Mapping[str, Any]) -> "Figure":
    """Three panels against the swept value: fraction of runs converged and convergence step; the
    measured ||w~(T)||_P0 of every run beside the certified bound, on a log axis; measured / bound
    of every run (how tight the bound is; <= 1 is the certificate)."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    s = r["sweep"]
    pts = sorted(s["points"], key=lambda p: p["value"])
    x = np.array([p["value"] for p in pts], dtype=float)
    nan = lambda v: np.nan if v is None or v <= 0 else v  # noqa: E731  (also: a log axis shows no zeros)
    fig = Figure(figsize=(15, 5.2))
    FigureCanvasAgg(fig)
    ax, ax_err, ax_ratio = fig.subplots(1, 3)
    ax.plot(x, [100 * p["converged_fraction"] for p in pts], "o-", color="tab:blue", label="runs converged")
    ax.set(xlabel=s["parameter"], ylabel="runs converged (%)", ylim=(-5, 105),
           title=f"convergence ({r['runs']} runs per value, T = {r['steps']})")
    ax_step = ax.twinx()
    for key, style, alpha in (("p50", "s--", 1.0), ("p90", "^:", 0.6)):
        ax_step.plot(x, [np.nan if p["convergence_step"][key] is None else p["convergence_step"][key] for p in pts],
                     style, color="tab:orange", alpha=alpha, label=f"convergence step, {key} of settled runs")
    ax_step.set(ylabel="convergence step", ylim=(0, 1.05 * r["steps"]))
    handles = ax.get_legend_handles_labels()[0] + ax_step.get_legend_handles_labels()[0]
    ax.legend(handles, [h.get_label() for h in handles], **_BELOW)

    ax_err.plot(*_per_run(pts, lambda m, b: m), ".", color="tab:green", alpha=0.3, ms=4)
    ax_err.plot(x, [nan(p["error_bound"]["median_measured"]) for p in pts], "o-", color="tab:green",
                label="measured ||w~(T)||, median (dots: runs)")
    ax_err.plot(x, [nan(p["error_bound"]["median_bound"]) for p in pts], "x--", color="tab:red", ms=8,
                label="certified bound, median")
    ax_err.set_yscale("log")
    ax_err.set(xlabel=s["parameter"], ylabel="observer error at T (P0 norm)", title="certified bound vs measured")
    ax_err.legend(**_BELOW)

    rx, ry = _per_run(pts, lambda m, b: None if b is None or b <= 0 else m / b)
    ax_ratio.plot(rx, ry, ".", color="tab:purple", alpha=0.4, ms=5, label="measured / bound, one run")
    ax_ratio.axhline(1.0, color="tab:red", lw=1, ls="--", label="the certificate: <= 1")
    ax_ratio.set(xlabel=s["parameter"], ylabel="measured / bound", ylim=(0, max([1.1, *ry]) * 1.02),
                 title="tightness of the bound")
    ax_ratio.legend(**_BELOW)
    if not any(p["error_bound"]["certified_runs"] for p in pts):
        why = "not certified (" + ", ".join(pts[0]["error_bound"]["reasons"]) + ")"
        for a in (ax_err, ax_ratio):
            a.text(0.5, 0.5, why, transform=a.transAxes, ha="center", color="tab:red")
    fig.suptitle(f"{r['scenario']}: {s['kind']} {s['parameter']} swept ({s['plan']})", fontsize=10)
    fig.tight_layout()
    return fig


def write_sweep_figure(r: Mapping[str, Any], path: Path) -> None:
    from poscon.shared import atomic

    with atomic.atomic_target(path) as tmp:  # the temporary keeps ".png": matplotlib picks the format by it
        sweep_figure(r).savefig(tmp, dpi=110)
