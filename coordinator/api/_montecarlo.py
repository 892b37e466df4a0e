"""``poscon.montecarlo``: R seeded runs over the initial-condition range, on every core (or on a
Dask cluster: ``_executor``).

Run r draws its initial states with seed S + r (``model.seeded.initial_states``); the switching
signal is the scenario's own for every run (resolved once), so runs differ only in x0(0) and
x_i(0). Per follower: the fraction of runs in which a state entry went negative, the worst minimum
over all runs, and quantiles of the convergence step (first step from which |e_i| stays within
the summary's tolerance; runs that never settle are counted apart). With a sweep of a fault plan's
parameter (``_sweep``), the same seeds at every value, all values' runs in one pool.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping

from poscon import _executor, _faults, _inputs, _sweep
from poscon.shared.errors import ScenarioError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario

QUANTILES = (0.5, 0.9, 0.99, 1.0)


def _chunk(args: tuple[str, dict, list[int], int, bool]) -> list[dict[str, Any]]:
    """Worker: simulate a list of seeds; returns one small record per run (no arrays). ``bounds``:
    also what a sweep reports of the run (``_sweep_record``)."""
    scenario_text, design_dict, seeds, steps, bounds = args
    from poscon.shared.model.gains import design_from_dict
    from poscon.shared.model.load import loads_scenario
    from poscon.shared.record.summary import summarize
    from poscon.shared.model.fault_realization import realize_scenario
    from poscon.shared.sim.simulator import simulate

    sc = loads_scenario(scenario_text, "montecarlo")
    design = design_from_dict(design_dict, sc)
    out = []
    for s in seeds:
        traj = simulate(sc, design, steps=steps, seed=s, faults=realize_scenario(sc, steps, s))
        summ = summarize(traj)
        rec = {"seed": s, "followers": {fid: {"min_state": f["min_state"], "negative": f["first_negative_step"]
                                              is not None, "convergence_step": f["convergence_step"]}
                                        for fid, f in summ["followers"].items()}}
        out.append({**rec, **_sweep_record(traj, summ, sc, design)} if bounds else rec)
    return out


def _sweep_record(traj: Any, summ: Mapping[str, Any], sc: "Scenario", design: "Design") -> dict[str, Any]:
    """Convergence of the run (all followers settled: the latest follower's step) and the certified
    bound of its realization beside its measured error (``fault_checks.fault_summary``)."""
    from poscon.shared.theory.fault_checks import fault_summary

    rep = fault_summary(traj, sc, design.mu, design.P0)
    assert rep is not None  # a sweep always runs a plan
    b = rep["error_bound"]
    steps = [f["convergence_step"] for f in summ["followers"].values()]
    return {"converged": summ["converged"], "convergence_step": None if None in steps else max(steps),
            "drop_share": rep["drop_share"], "positivity": rep["positivity"]["certified"],
            "certified": b["certified"], "measured": b["measured"], "bound": b.get("bound"),
            "log10_bound": b.get("log10_bound"), "within_bound": b.get("within_bound"),
            "reasons": b.get("reasons", [])}


def _fixed(sc: "Scenario", T: int) -> "Scenario":
    """The scenario with its switching signal over T steps written out: every run uses that one."""
    from poscon.shared.model.scenario import Switching
    from poscon.shared.model.seeded import switching_signal

    sig = switching_signal(sc, T)
    return sc.with_changes(switching=Switching(kind="sequence", dwell=1, order=tuple(sc.graphs[p].name for p in sig)))


def _execute(executor: "_executor.ExecutorSpec", total: int, jobs_for: Callable[[int], list[tuple]],
             progress: Callable[[int, int], None] | None) -> list[dict[str, Any]]:
    """Every job's records, in job order (so the result depends on neither executor nor workers)."""
    return [rec for part in _executor.run(executor, _chunk, total, jobs_for, progress) for rec in part]


def _spec(executor: "_executor.ExecutorSpec | str | None", workers: int | None) -> "_executor.ExecutorSpec":
    return executor if isinstance(executor, _executor.ExecutorSpec) else _executor.parse(executor, workers)


def _runs(sc: "Scenario", design: "Design", seeds: list[int], T: int, size: int, bounds: bool) -> list[tuple]:
    """The worker tasks of one scenario (and plan): ``size`` seeds each."""
    from poscon.shared.model.dump import dumps_scenario
    from poscon.shared.model.gains import design_to_dict

    text, d = dumps_scenario(sc, steps=T), design_to_dict(design)
    return [(text, d, seeds[i:i + size], T, bounds) for i in range(0, len(seeds), size)]


def _header(sc: "Scenario", design: "Design", runs: int, seed: int, T: int) -> dict[str, Any]:
    return {"scenario": sc.name, "runs": runs, "seed": seed, "steps": T, "controller": sc.controller,
            "mu": design.mu, "initial_range": list(sc.initial_range)}


def _aggregate(sc: "Scenario", results: list[dict[str, Any]]) -> dict[str, Any]:
    """Per follower and per run, over the runs' records (the no-sweep ``montecarlo.json`` body)."""
    import numpy as np

    per: dict[str, Any] = {}
    for f in sc.followers:
        key = str(f.id)
        mins = np.array([r["followers"][key]["min_state"] for r in results], dtype=float)
        neg = np.array([r["followers"][key]["negative"] for r in results])
        conv = np.array([r["followers"][key]["convergence_step"] for r in results], dtype=object)
        settled = np.array([c for c in conv if c is not None], dtype=float)
        per[key] = {
            "negative_fraction": float(neg.mean()),
            "negative_runs": int(neg.sum()),
            "worst_min_state": float(mins.min()),
            "worst_seed": int(results[int(mins.argmin())]["seed"]),
            "convergence_step_quantiles": {str(q): (float(np.quantile(settled, q)) if settled.size else None)
                                           for q in QUANTILES},
            "not_settled_runs": int(sum(c is None for c in conv)),
        }
    any_neg = np.array([any(f["negative"] for f in r["followers"].values()) for r in results])
    return {"any_negative_fraction": float(any_neg.mean()), "followers": per,
            "min_state_per_run": [min(f["min_state"] for f in r["followers"].values()) for r in results]}


def study(sc: "Scenario", design: "Design", runs: int, seed: int, steps: int | None = None,
          workers: int | None = None, progress: Callable[[int, int], None] | None = None,
          executor: "_executor.ExecutorSpec | str | None" = None) -> dict[str, Any]:
    """Run the study and aggregate it: the ``montecarlo.json`` content. Under the scenario's fault
    plan, run r draws its faults from seed S + r too."""
    T = sc.steps if steps is None else steps
    fixed, seeds = _fixed(sc, T), [seed + r for r in range(runs)]
    results = _execute(_spec(executor, workers), runs,
                       lambda size: _runs(fixed, design, seeds, T, size, bounds=False), progress)
    return {**_header(sc, design, runs, seed, T), **_aggregate(sc, results)}


def sweep_study(sc: "Scenario", design: "Design", sw: "_sweep.Sweep", runs: int, seed: int, steps: int | None = None,
                workers: int | None = None, progress: Callable[[int, int], None] | None = None,
                executor: "_executor.ExecutorSpec | str | None" = None) -> dict[str, Any]:
    """The study at every value of the sweep (``_sweep``), the same seeds S..S+R-1 at each, all
    values' runs in one pool: the ``montecarlo.json`` content with a ``"sweep"`` object."""
    T = sc.steps if steps is None else steps
    total = runs * len(sw.values)
    fixed, seeds = _fixed(sc, T), [seed + r for r in range(runs)]

    def jobs_for(size: int) -> list[tuple]:
        return [job for v in sw.values
                for job in _runs(fixed.with_changes(faults=sw.plan_at(v)), design, seeds, T, size, bounds=True)]

    results = _execute(_spec(executor, workers), total, jobs_for, progress)
    parts = [results[n * runs:(n + 1) * runs] for n in range(len(sw.values))]
    points = [_sweep.point(v, part, _aggregate(sc, part)) for v, part in zip(sw.values, parts)]
    positivity = all(r["positivity"] for r in results)
    return {**_header(sc, design, runs, seed, T), "sweep": _sweep.sweep_json(sw, points, positivity)}


def format_result(r: Mapping[str, Any]) -> str:
    """The terminal table of a study (``montecarlo.json`` content)."""
    lines = [f"{r['scenario']}: {r['runs']} runs (seeds {r['seed']}..{r['seed'] + r['runs'] - 1}), "
             f"{r['steps']} steps, {r['controller']} feedback, mu = {r['mu']:g}",
             f"{'follower':>8} {'neg. runs':>10} {'worst min x':>12} {'conv. p50':>10} {'p90':>7} {'max':>7} {'unsettled':>9}"]
    for fid, f in r["followers"].items():
        q = f["convergence_step_quantiles"]
        fmt = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
        lines.append(f"{fid:>8} {100 * f['negative_fraction']:>9.1f}% {f['worst_min_state']:>12.4g} "
                     f"{fmt(q['0.5']):>10} {fmt(q['0.9']):>7} {fmt(q['1.0']):>7} {f['not_settled_runs']:>9}")
    lines.append(f"runs with any negative follower state: {100 * r['any_negative_fraction']:.1f}%")
    return "\n".join(lines)


def histogram(r: Mapping[str, Any]) -> "Figure":
    """The smallest follower state entry of each run, as a histogram (a Figure on an Agg canvas)."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.hist(np.array(r["min_state_per_run"]), bins=40, color="tab:blue")
    ax.axvline(0, color="red", lw=1.2, label="0")
    ax.set(xlabel="smallest follower state entry over the run", ylabel="runs",
           title=f"{r['scenario']}: {r['runs']} runs, {100 * r['any_negative_fraction']:.1f}% with a negative state")
    ax.legend()
    fig.tight_layout()
    return fig


def write_histogram(r: Mapping[str, Any], path: Path) -> None:
    from poscon.shared import atomic

    with atomic.atomic_target(path) as tmp:  # the temporary keeps ".png": matplotlib picks the format by it
        histogram(r).savefig(tmp, dpi=110)


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """A Monte Carlo study over initial conditions (``poscon.montecarlo``): ``str()`` is the table,
    ``to_dict()`` the ``montecarlo.json`` content, ``plot()`` the histogram of ``montecarlo.png``
    (of a sweep: the table and figure of ``montecarlo-sweep.png``; ``at(value)`` one value's study)."""

    data: Mapping[str, Any]
    """The ``montecarlo.json`` content (README "Monte Carlo")."""
    run_dir: Path | None = None
    """Where montecarlo.json and its figure were written, if anywhere."""

    @property
    def runs(self) -> int:
        """Runs (per value, for a sweep)."""
        return int(self.data["runs"])

    @property
    def sweep(self) -> Mapping[str, Any] | None:
        """The ``"sweep"`` object (parameter, faults, values, points: README "Studies under
        faults"), None for a study without a sweep."""
        return self.data.get("sweep")

    def _study(self) -> Mapping[str, Any]:
        if self.sweep is not None:
            raise ScenarioError("sweep", f"this study swept {self.sweep['parameter']}: per-follower results "
                                         "are per value, in .at(value)")
        return self.data

    @property
    def any_negative_fraction(self) -> float:
        """Fraction of runs in which some follower state entry went negative."""
        return float(self._study()["any_negative_fraction"])

    @property
    def followers(self) -> Mapping[int, Mapping[str, Any]]:
        """Per follower id: negative_fraction, negative_runs, worst_min_state, worst_seed,
        convergence_step_quantiles, not_settled_runs."""
        return {int(k): v for k, v in self._study()["followers"].items()}

    @property
    def min_state_per_run(self) -> list[float]:
        return list(self._study()["min_state_per_run"])

    def at(self, value: float) -> "MonteCarloResult":
        """A sweep's study at one of its values, in the format of a study without a sweep."""
        if self.sweep is None:
            raise ScenarioError("sweep", "this study has no sweep")
        for p in self.sweep["points"]:
            if p["value"] == value:
                head = {k: v for k, v in self.data.items() if k != "sweep"}
                return MonteCarloResult({**head, **{k: p[k] for k in _NO_SWEEP_BODY}})
        raise ScenarioError("sweep", f"{value!r} is not a value of the sweep ({self.sweep['values']})")

    def to_dict(self) -> dict[str, Any]:
        import copy

        return copy.deepcopy(dict(self.data))

    def plot(self) -> "Figure":
        if self.sweep is not None:
            return _sweep.sweep_figure(self.data)
        return histogram(self.data)

    def __str__(self) -> str:
        if self.sweep is not None:
            return _sweep.format_sweep(self.data)
        return format_result(self.data)

    def __repr__(self) -> str:
        if self.sweep is not None:
            return (f"<MonteCarloResult {self.data['scenario']}: {self.sweep['parameter']} swept over "
                    f"{len(self.sweep['values'])} values, {self.runs} runs each>")
        return (f"<MonteCarloResult {self.data['scenario']}: {self.runs} runs, "
                f"{100 * self.any_negative_fraction:.1f}% with a negative follower state>")


_NO_SWEEP_BODY = ("any_negative_fraction", "followers", "min_state_per_run")
"""What a sweep's point shares with a study without a sweep (``_aggregate``)."""


def montecarlo(scenario: "Scenario | str | Path", runs: int, *, seed: int = 0, steps: int | None = None,
               design: "Design | str | Path | None" = None, controller: str | None = None, faults: Any = None,
               sweep: Any = None, workers: int | None = None, executor: str | None = None,
               out: "str | Path | None" = None, progress: Callable[[int, int], None] | None = None) -> MonteCarloResult:
    """``runs`` seeded simulations, run r with initial states (and the draws of a fault plan)
    from seed ``seed + r`` (the switching signal is the scenario's for every run), on ``workers``
    processes (default: every core). design, controller, faults: as ``simulate``. sweep: one
    parameter of the fault plan over values, ``"p=0:0.6:0.1"``, ``"p=0,0.2,0.5"`` or
    ``("p", values)`` (``_sweep``): the runs at every value. executor: where the runs go (``_executor``):
    ``"local"`` (the default: ``workers`` processes here), ``"dask://HOST:PORT"`` (the workers of
    that Dask scheduler; ``workers`` must then be None) or ``"dask://local"`` (a Dask cluster of
    ``workers`` processes started here for the study); Dask needs ``pip install 'poscon[cluster]'``
    and, on every worker, the same poscon and numpy; the result is the local one exactly. out:
    also write montecarlo.json and montecarlo.png (montecarlo-sweep.png with a sweep) into that
    directory."""
    _inputs.at_least("runs", runs, 1)
    _inputs.at_least("seed", seed, 0)
    _inputs.at_least("steps", steps, 1)
    _inputs.at_least("workers", workers, 1)
    ex = _executor.parse(executor, workers)
    sw_spec = None if sweep is None else _sweep.spec(sweep)
    sc = _inputs.with_controller(_inputs.scenario(scenario), controller)
    if faults is not None:
        sc = sc.with_changes(faults=_faults.plan(faults, sc))
    sw = None if sw_spec is None else _sweep.resolve(sw_spec, sc.faults)
    d = _inputs.run_design(design, sc)
    if sw is None:
        data = study(sc, d, runs, seed, steps, progress=progress, executor=ex)
    else:
        data = sweep_study(sc, d, sw, runs, seed, steps, progress=progress, executor=ex)
    if out is None:
        return MonteCarloResult(data)
    from poscon.shared import atomic

    where = Path(out)
    where.mkdir(parents=True, exist_ok=True)
    atomic.write_json(where / "montecarlo.json", data)
    if sw is None:
        write_histogram(data, where / "montecarlo.png")
    else:
        _sweep.write_sweep_figure(data, where / _sweep.FIGURE)
    return MonteCarloResult(data, where)
