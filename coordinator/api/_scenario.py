"""``poscon.load`` and ``poscon.generate``: where a Scenario comes from."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from poscon._inputs import at_least, one_of
from poscon.shared.errors import ScenarioError

if TYPE_CHECKING:
    from poscon.shared.model.scenario import Scenario

MAX_SIZE = 20
"""Largest follower state size ``generate`` draws (``sizes``)."""


def load(name_or_path: "str | Path") -> "Scenario":
    """The scenario of a TOML file, or a built-in one by name (``paper``, ``paper-repaired``,
    ``paper-copositive``), validated into a frozen :class:`Scenario`.

    Raises ScenarioError naming the file, field and agent of the first problem."""
    from poscon._inputs import scenario

    return scenario(name_or_path)


def generate(followers: int, *, seed: int = 0, sizes: Sequence[int] = (1, 2, 3, 4), graphs: int = 2,
             steps: int = 200, dwell: int = 10, switching: str = "periodic", controller: str = "output",
             violate: str | None = None, out: "str | Path | None" = None) -> "Scenario":
    """A random scenario with ``followers`` followers of the given state ``sizes`` that satisfies
    every hypothesis by construction (``violate``: break this one on purpose, for testing checks).

    Seeded: the same arguments give the same scenario. ``out``: also write it as TOML there
    (atomically)."""
    for name, value in (("followers", followers), ("graphs", graphs), ("steps", steps), ("dwell", dwell)):
        at_least(name, value, 1, found=False)
    at_least("seed", seed, 0, found=False)
    try:
        sizes = tuple(int(s) for s in sizes)
    except (TypeError, ValueError):
        raise ScenarioError("sizes", f"expected integers, found {sizes!r}") from None
    if not sizes or min(sizes) < 1 or max(sizes) > MAX_SIZE:
        raise ScenarioError("sizes", f"each size must be between 1 and {MAX_SIZE}")
    one_of("switching", switching, ("periodic", "random"))
    one_of("controller", controller, ("state", "output"))
    from poscon.shared.theory.generate import VIOLATIONS, generate_scenario

    one_of("violate", violate, VIOLATIONS)

    sc = generate_scenario(followers, seed=seed, sizes=sizes, n_graphs=graphs, steps=steps, dwell=dwell,
                           controller=controller, switching=switching, violate=violate)
    if out is not None:
        from poscon.shared import atomic
        from poscon.shared.model.dump import dumps_scenario

        atomic.write_text(out, dumps_scenario(sc))
    return sc
