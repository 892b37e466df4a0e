"""``poscon.design``: certified gains for every follower, or the reason there are none."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Callable

from poscon import _inputs

if TYPE_CHECKING:
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario


def design(scenario: "Scenario | str | Path", *, method: str = "lp", keep_given: bool = False,
           out: "str | Path | None" = None, progress: Callable[[int, int], None] | None = None) -> "Design":
    """Per follower X, U (regulator equations), K1 <= 0 with A + B K1 >= 0 and Schur, K3 >= 0 with
    A - K3 C >= 0 and Schur, K2 = U - K1 X >= 0; mu the scenario's (or the automatic one).

    ``method``: "lp" (exact LP and bisection, the default) or "paper-lmi" (the paper's Algorithm 1);
    ``keep_given``: keep the scenario's K1/K3 where it gives them. Raises DesignError naming the
    follower, the condition and the number when a follower cannot be designed. ``out``: also
    write design.json there (atomically, and only when every follower was designed).
    ``progress(done, N)``: called as followers are designed."""
    from poscon.shared.theory.design import METHODS, design_scenario

    _inputs.one_of("method", method, METHODS)
    sc = _inputs.scenario(scenario)
    d = design_scenario(sc, method=method, keep_given=keep_given, progress=progress)
    if out is not None:
        from poscon.shared.model.gains import write_design

        write_design(d, out)
    return d
