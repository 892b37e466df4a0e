"""poscon: leader-following positive consensus of heterogeneous discrete-time multi-agent systems.

The public API, one flat namespace (README "Python API" lists every name)::

    import poscon
    sc = poscon.load("paper")                    # a frozen Scenario (built-in name or TOML file)
    print(poscon.check(sc))                      # every hypothesis, with its evidence
    sc = poscon.load("paper-repaired")           # or sc.replace(...) for a what-if study
    d = poscon.design(sc)                        # certified gains, or DesignError naming the follower
    traj = poscon.simulate(sc, design=d, steps=600)
    traj.x[2], traj.e[2], traj.sigma             # named access; traj.to_pandas(), traj.plot()

Everything the ``poscon`` command line does goes through these functions; the modules behind
them (``poscon._simulate`` ...) and the sub-packages (``poscon.shared``, ``poscon.agents``,
``poscon.coordinator``) are private: their names and signatures are not promised.

Importing ``poscon`` is cheap: the exception tree is imported at once (it has no dependencies),
every other name on first use (PEP 562), so an agent process, which imports ``poscon.agents``
and with it this file, loads no numpy, scipy, cvxpy, matplotlib or rerun through it.

Errors (``poscon.shared.errors``; each also subclasses the matching builtin)::

    PosconError
    ├── ScenarioError(ValueError)      bad input: names the file, field, argument or agent
    ├── DesignError                    a follower cannot be designed: agent, condition, number
    ├── SolverError(RuntimeError)      a solver failed or its answer did not re-verify
    ├── ProtocolError(ValueError)      a wire message that cannot be decoded
    └── RunError(RuntimeError)         a distributed run (or replay) that could not complete
"""

from __future__ import annotations

import importlib

from poscon.shared.errors import DesignError, PosconError, ProtocolError, RunError, ScenarioError, SolverError

_LAZY: dict[str, tuple[str, str]] = {
    "load": ("poscon._scenario", "load"),
    "generate": ("poscon._scenario", "generate"),
    "Scenario": ("poscon.shared.model.scenario", "Scenario"),
    "check": ("poscon._check", "check"),
    "CheckReport": ("poscon.shared.theory.checks", "CheckReport"),
    "CheckResult": ("poscon.shared.theory.checks", "CheckResult"),
    "design": ("poscon._design", "design"),
    "Design": ("poscon.shared.model.gains", "Design"),
    "simulate": ("poscon._simulate", "simulate"),
    "Trajectory": ("poscon._trajectory", "Trajectory"),
    "montecarlo": ("poscon._montecarlo", "montecarlo"),
    "MonteCarloResult": ("poscon._montecarlo", "MonteCarloResult"),
    "run": ("poscon._run", "run"),
    "replay": ("poscon._run", "replay"),
    "open_run": ("poscon._run", "open_run"),
    "reproduce": ("poscon._reproduce", "reproduce"),
}
"""public name -> (module, attribute), imported on first use."""

__all__ = [
    *_LAZY,
    "PosconError", "ScenarioError", "DesignError", "SolverError", "ProtocolError", "RunError",
]


def __getattr__(name: str) -> object:
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'poscon' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
