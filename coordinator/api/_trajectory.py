"""``poscon.Trajectory``: a run's record with named access, summary, pandas and figures.

The record's own :class:`poscon.shared.record.trajectory.Trajectory` (the arrays, as
``trajectory.npz`` holds them) with what the run was made of: its scenario and design, and where
it is on disk. The same arrays, never a copy: ``Trajectory.of(record, ...)`` wraps them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from poscon.shared.record import trajectory as _record

if TYPE_CHECKING:
    import pandas
    from matplotlib.figure import Figure

    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario

PANDAS_EXTRA = "pip install 'poscon[pandas]'"
SIGNALS = ("x", "w", "y", "e", "u", "eta")
"""Per-follower signals, in the order ``to_pandas`` lists them."""


class PerFollower(Mapping[int, np.ndarray]):
    """One signal of every follower: ``traj.x[2]`` is follower 2's (T+1, n_2) state."""

    def __init__(self, followers: Mapping[int, _record.FollowerTrace], signal: str) -> None:
        self._followers = followers
        self._signal = signal

    def __getitem__(self, fid: int) -> np.ndarray:
        try:
            value = getattr(self._followers[fid], self._signal)
        except KeyError:
            raise KeyError(f"no follower {fid!r} (followers: {sorted(self._followers)[:20]})") from None
        if value is None:
            raise KeyError(f"follower {fid} has no {self._signal}: it exists under output feedback only")
        return value

    def __iter__(self) -> Iterator[int]:
        return (fid for fid, f in sorted(self._followers.items()) if getattr(f, self._signal) is not None)

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def __repr__(self) -> str:
        shapes = ", ".join(f"{fid}: {self[fid].shape}" for fid in list(self)[:8])
        return f"<{self._signal} of {len(self)} followers: {shapes}{', ...' if len(self) > 8 else ''}>"


def _signal(name: str, doc: str) -> property:
    return property(lambda self: PerFollower(self.followers, name), doc=f"Per follower id: {doc}.")


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory(_record.Trajectory):
    """Every recorded signal of one run, step by step (step 0 holds the initial conditions).

    Leader: ``k`` (T+1,), ``sigma`` (T,) graph index used at step k, ``x0`` (T+1, n0), ``y0``.
    Followers by id: ``x[i]`` (T+1, n_i), ``w[i]`` (T+1, n0), ``y[i]``, ``e[i]`` = y_i - y0,
    ``u[i]`` (T,), ``eta[i]`` (output feedback only); scalar outputs and inputs are 1-D.
    ``summary()``, ``to_pandas()``, ``plot()``; ``runtime`` for a distributed run."""

    scenario: "Scenario | None" = None
    """The scenario as run: its ``steps``, ``seed`` and ``controller`` are this run's."""
    design: "Design | None" = None
    """The gains and mu the run used."""
    run_dir: Path | None = None
    """The run directory this record was written to or read from, if any."""
    record: Mapping[str, Any] | None = None
    """``summary.json`` as written in ``run_dir`` (for a distributed run, with its ``runtime``)."""

    @classmethod
    def of(cls, rec: _record.Trajectory, **context: Any) -> "Trajectory":
        """``rec``'s arrays (not copied) with the given context fields."""
        own = {f.name: getattr(rec, f.name) for f in dataclasses.fields(_record.Trajectory)}
        return cls(**own, **context)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(sorted(self.followers))

    x = _signal("x", "(T+1, n_i) plant state")
    w = _signal("w", "(T+1, n0) distributed observer's estimate of the leader's state")
    y = _signal("y", "(T+1,) or (T+1, q) output")
    e = _signal("e", "tracking error y_i - y0, shaped as y")
    u = _signal("u", "(T,) or (T, m) input")
    eta = _signal("eta", "(T+1, n_i) local observer state (output feedback only)")

    @property
    def runtime(self) -> Mapping[str, Any] | None:
        """The distributed run's own summary (speed, window, mode, drops ...), None for a simulation."""
        return None if self.record is None else self.record.get("runtime")

    def summary(self) -> dict[str, Any]:
        """The ``summary.json`` content: positivity, convergence, the Lyapunov function per follower
        (README "Run records"). As written on disk when the run has a directory, else computed."""
        if self.record is not None:
            return dict(self.record)
        return self._computed_summary()

    def _computed_summary(self, planned_steps: int | None = None) -> dict[str, Any]:
        """The summary of these arrays (``planned_steps``: the T asked for, if more were planned)."""
        from poscon.shared.record.summary import run_labels, summarize

        P0 = self.design.P0 if self.design is not None else None
        out = summarize(self, None if P0 is None else np.diag(P0), planned_steps)
        return {**out, **run_labels(self.scenario, self.design), **self._faults_summary()}

    def _faults_summary(self) -> dict[str, Any]:
        """``{"faults": ...}`` (``fault_checks.fault_summary``) for a run under faults, else empty."""
        if self.faults is None or self.scenario is None or self.design is None:
            return {}
        from poscon.shared.theory.fault_checks import fault_summary

        return {"faults": fault_summary(self, self.scenario, self.design.mu, self.design.P0)}

    def to_pandas(self) -> "pandas.DataFrame":
        """Every signal in long format, one row per value: columns ``step``, ``agent`` (0 = the
        leader), ``signal`` (x, y for the leader; x, w, y, e, u, eta for a follower), ``component``
        (0-based) and ``value``. Needs pandas (``pip install 'poscon[pandas]'``)."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError(f"Trajectory.to_pandas needs pandas, an optional extra: {PANDAS_EXTRA}",
                              name="pandas") from None
        blocks = [(0, "x", self.x0), (0, "y", self.y0)]
        for fid, f in sorted(self.followers.items()):
            blocks += [(fid, s, getattr(f, s)) for s in SIGNALS if getattr(f, s) is not None]
        cols: dict[str, list[np.ndarray]] = {"step": [], "agent": [], "signal": [], "component": [], "value": []}
        for agent, signal, a in blocks:
            v = np.asarray(a, dtype=float).reshape(len(a), -1)
            steps, comps = v.shape
            cols["step"].append(np.repeat(np.arange(steps, dtype=np.int64), comps))
            cols["agent"].append(np.full(v.size, agent, dtype=np.int64))
            cols["signal"].append(np.full(v.size, SIGNALS.index(signal), dtype=np.int8))
            cols["component"].append(np.tile(np.arange(comps, dtype=np.int64), steps))
            cols["value"].append(v.ravel())
        data = {name: np.concatenate(parts) for name, parts in cols.items()}
        data["signal"] = pd.Categorical.from_codes(data["signal"], categories=list(SIGNALS))
        return pd.DataFrame(data)

    def plot(self, names: tuple[str, ...] | None = None, *, focus: int | None = None,
             title: str | None = None) -> dict[str, "Figure"]:
        """The figures ``poscon simulate`` writes, as matplotlib Figures by name: observer_error,
        observer_state, tracking_error, plant_state, outputs, min_state (or the given ``names``).
        ``focus``: the follower whose w and x are drawn (default 2, as in the paper)."""
        from poscon.coordinator.viz import figures

        name = title if title is not None else (self.scenario.name if self.scenario is not None else "")
        return figures.make_figures(self, name, focus, figures.NAMES if names is None else tuple(names))

    def __repr__(self) -> str:
        who = f"{self.scenario.name}, " if self.scenario is not None else ""
        where = f", {self.run_dir}" if self.run_dir is not None else ""
        return (f"<Trajectory {who}{len(self.followers)} followers, steps 0..{self.steps}, "
                f"{self.controller} feedback{where}>")
