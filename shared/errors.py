"""The poscon exception tree. Every error poscon raises on purpose is one of these.

    PosconError
    ├── ScenarioError(ValueError)      bad scenario / design / run-record input: names file, field, agent
    ├── DesignError                    a follower cannot be designed: names agent, condition, number
    ├── SolverError(RuntimeError)      a solver failed or returned an answer that did not re-verify
    ├── ProtocolError(ValueError)      a wire message that cannot be decoded or does not belong
    └── RunError(RuntimeError)         a distributed run that cannot complete: names agent and step

Each subclasses the matching builtin too, so callers may catch either. The CLI maps ScenarioError
to exit code 2 and DesignError / RunError to exit code 1, printing the message without traceback.
"""

from __future__ import annotations


class PosconError(Exception):
    """Base of every error poscon raises deliberately."""


class ScenarioError(PosconError, ValueError):
    """Invalid input file or field. ``where`` is e.g. ``paper.toml: follower 3: B``."""

    def __init__(self, where: str, problem: str) -> None:
        self.where = where
        self.problem = problem
        super().__init__(f"{where}: {problem}" if where else problem)


class DesignError(PosconError):
    """A follower for which no gain with the required properties exists (or was found)."""

    def __init__(self, agent: int | None, condition: str, value: float | None, detail: str = "") -> None:
        self.agent = agent
        self.condition = condition
        self.value = value
        self.detail = detail
        who = f"follower {agent}" if agent is not None else "scenario"
        num = f" (value {value:.6g})" if value is not None else ""
        super().__init__(f"{who}: {condition}{num}" + (f": {detail}" if detail else ""))


class SolverError(PosconError, RuntimeError):
    """A numerical solver failed, or its answer failed re-verification in numpy."""


class ProtocolError(PosconError, ValueError):
    """A wire message that is malformed or does not belong. ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


class RunError(PosconError, RuntimeError):
    """A distributed run that cannot complete."""

    def __init__(self, message: str, agent: str | None = None, step: int | None = None) -> None:
        self.agent = agent
        self.step = step
        super().__init__(message)
