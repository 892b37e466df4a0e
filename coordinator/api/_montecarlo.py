"""``poscon.montecarlo``: R seeded runs over the initial-condition range, on every core.

Run r draws its initial states with seed S + r (``model.seeded.initial_states``); the switching
signal is the scenario's own for every run (resolved once), so runs differ only in x0(0) and
x_i(0). Per follower: the fraction of runs in which a state entry went negative, the worst minimum
over all runs, and quantiles of the convergence step (first step from which |e_i| stays within
the summary's tolerance; runs that never settle are counted apart).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping

from poscon import _faults, _inputs

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from poscon.shared.model.fault_realization import FaultRealization
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario

QUANTILES = (0.5, 0.9, 0.99, 1.0)
CHUNK_MAX = 64
"""Seeds per worker task at most: small enough to spread over the cores and report progress."""


def _chunk(args: tuple[str, dict, list[int], int]) -> list[dict[str, Any]]:
    """Worker: simulate a list of seeds; returns one small record per run (no arrays)."""
    scenario_text, design_dict, seeds, steps = args
    from poscon.shared.model.gains import design_from_dict
    from poscon.shared.model.load import loads_scenario
    from poscon.shared.record.summary import summarize
    from poscon.shared.sim.simulator import simulate

    sc = loads_scenario(scenario_text, "montecarlo")
    design = design_from_dict(design_dict, sc)
    out = []
    for s in seeds:
        summ = summarize(simulate(sc, design, steps=steps, seed=s, faults=_realized(sc, steps, s)))
        out.append({"seed": s, "followers": {fid: {"min_state": f["min_state"], "negative": f["first_negative_step"]
                                                   is not None, "convergence_step": f["convergence_step"]}
                                             for fid, f in summ["followers"].items()}})
    return out


def _realized(sc: "Scenario", steps: int, seed: int) -> "FaultRealization | None":
    """Run ``seed``'s draw of the scenario's fault plan (None without one)."""
    if sc.faults is None:
        return None
    from poscon.shared.model.fault_realization import realize
    from poscon.shared.model.seeded import switching_signal

    return realize(sc.faults, sc, switching_signal(sc, steps, seed), seed)


def study(sc: "Scenario", design: "Design", runs: int, seed: int, steps: int | None = None,
          workers: int | None = None, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run the study and aggregate it: the ``montecarlo.json`` content. Under the scenario's fault
    plan, run r draws its faults from seed S + r too."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    import numpy as np

    from poscon.shared.model.dump import dumps_scenario
    from poscon.shared.model.gains import design_to_dict
    from poscon.shared.model.scenario import Switching
    from poscon.shared.model.seeded import switching_signal

    T = sc.steps if steps is None else steps
    sig = switching_signal(sc, T)
    fixed = sc.with_changes(switching=Switching(kind="sequence", dwell=1, order=tuple(sc.graphs[p].name for p in sig)))
    text = dumps_scenario(fixed, steps=T)
    seeds = [seed + r for r in range(runs)]
    workers = workers or min(os.cpu_count() or 1, max(1, runs // 4))
    size = max(1, min(CHUNK_MAX, runs // (4 * workers) or 1))
    jobs = [(text, design_to_dict(design), seeds[i:i + size], T) for i in range(0, runs, size)]
    results: list[dict[str, Any]] = []
    if workers == 1:
        for j in jobs:
            results += _chunk(j)
            if progress:
                progress(len(results), runs)
    else:
        # spawn, not fork: nothing of the parent's state (or a future session) is inherited
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
            for part in ex.map(_chunk, jobs):
                results += part
                if progress:
                    progress(len(results), runs)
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
    return {"scenario": sc.name, "runs": runs, "seed": seed, "steps": T, "controller": sc.controller,
            "mu": design.mu, "initial_range": list(sc.initial_range),
            "any_negative_fraction": float(any_neg.mean()), "followers": per,
            "min_state_per_run": [min(f["min_state"] for f in r["followers"].values()) for r in results]}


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
    ``to_dict()`` the ``montecarlo.json`` content, ``plot()`` the histogram of ``montecarlo.png``."""

    data: Mapping[str, Any]
    """The ``montecarlo.json`` content (README "Monte Carlo")."""
    run_dir: Path | None = None
    """Where montecarlo.json and montecarlo.png were written, if anywhere."""

    @property
    def runs(self) -> int:
        return int(self.data["runs"])

    @property
    def any_negative_fraction(self) -> float:
        """Fraction of runs in which some follower state entry went negative."""
        return float(self.data["any_negative_fraction"])

    @property
    def followers(self) -> Mapping[int, Mapping[str, Any]]:
        """Per follower id: negative_fraction, negative_runs, worst_min_state, worst_seed,
        convergence_step_quantiles, not_settled_runs."""
        return {int(k): v for k, v in self.data["followers"].items()}

    @property
    def min_state_per_run(self) -> list[float]:
        return list(self.data["min_state_per_run"])

    def to_dict(self) -> dict[str, Any]:
        import copy

        return copy.deepcopy(dict(self.data))

    def plot(self) -> "Figure":
        return histogram(self.data)

    def __str__(self) -> str:
        return format_result(self.data)

    def __repr__(self) -> str:
        return (f"<MonteCarloResult {self.data['scenario']}: {self.runs} runs, "
                f"{100 * self.any_negative_fraction:.1f}% with a negative follower state>")


def montecarlo(scenario: "Scenario | str | Path", runs: int, *, seed: int = 0, steps: int | None = None,
               design: "Design | str | Path | None" = None, controller: str | None = None, faults: Any = None,
               workers: int | None = None, out: "str | Path | None" = None,
               progress: Callable[[int, int], None] | None = None) -> MonteCarloResult:
    """``runs`` seeded simulations, run r with initial states (and the draws of a fault plan)
    from seed ``seed + r`` (the switching signal is the scenario's for every run), on ``workers``
    processes (default: every core). design, controller, faults: as ``simulate``. out: also
    write montecarlo.json and montecarlo.png into that directory."""
    _inputs.at_least("runs", runs, 1)
    _inputs.at_least("seed", seed, 0)
    _inputs.at_least("steps", steps, 1)
    _inputs.at_least("workers", workers, 1)
    sc = _inputs.with_controller(_inputs.scenario(scenario), controller)
    if faults is not None:
        sc = sc.with_changes(faults=_faults.plan(faults, sc))
    d = _inputs.run_design(design, sc)
    data = study(sc, d, runs, seed, steps, workers, progress=progress)
    if out is None:
        return MonteCarloResult(data)
    from poscon.shared import atomic

    where = Path(out)
    where.mkdir(parents=True, exist_ok=True)
    atomic.write_json(where / "montecarlo.json", data)
    write_histogram(data, where / "montecarlo.png")
    return MonteCarloResult(data, where)
