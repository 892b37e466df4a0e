"""Inputs of the public API, coerced and checked once, at the entry (python-control's ``_ssmatrix``
idea): a scenario given as a name, a path or a Scenario; a design as a Design or a design.json
path; small integers and choices. Every problem is a ``ScenarioError`` naming the argument as
the caller wrote it: the keyword here, the flag on the command line (``named_as``)."""

from __future__ import annotations

import numbers
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

from poscon.shared.errors import ScenarioError

if TYPE_CHECKING:
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario


def scenario(spec: Any) -> "Scenario":
    """A Scenario as given, or loaded from a built-in name or a TOML file."""
    from poscon.shared.model.scenario import Scenario

    if isinstance(spec, Scenario):
        return spec
    if not isinstance(spec, (str, Path)):
        raise ScenarioError("scenario", f"expected a Scenario, a built-in name or a TOML path, found "
                                        f"{type(spec).__name__}")
    from poscon.shared.model.load import load_scenario

    return load_scenario(spec)


def design_file(spec: Any) -> Path | None:
    """The path of a design given as a file, None for a Design object or None."""
    return Path(spec) if isinstance(spec, (str, Path)) else None


def given_design(spec: Any, sc: "Scenario") -> "Design | None":
    """A Design as given, read from a design.json path (validated against ``sc``), or None."""
    from poscon.shared.model.gains import Design, read_design

    if spec is None or isinstance(spec, Design):
        return spec
    path = design_file(spec)
    if path is None:
        raise ScenarioError("design", f"expected a Design or a design.json path, found {type(spec).__name__}")
    return read_design(path, sc)


def run_design(spec: Any, sc: "Scenario") -> "Design":
    """The design a run uses: the one given, else the scenario's given gains where it has them and
    designed ones (best effort where impossible) elsewhere (``resolve_design``)."""
    d = given_design(spec, sc)
    if d is not None:
        return d
    from poscon.shared.theory.design import resolve_design

    return resolve_design(sc)


def at_least(name: str, value: Any, minimum: int, found: bool = True) -> int | None:
    """``value`` (None passes through) as an int >= ``minimum``; ``found`` adds the value to the
    message, as each command always has."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):  # numpy integers pass
        raise ScenarioError(name, f"expected an integer, found {value!r}")
    if value < minimum:
        raise ScenarioError(name, f"must be >= {minimum}" + (f", found {value}" if found else ""))
    return int(value)


def one_of(name: str, value: Any, choices: Iterable[str]) -> Any:
    """``value`` if it is one of ``choices`` (None passes through)."""
    options = tuple(choices)
    if value is not None and value not in options:
        raise ScenarioError(name, f"expected one of {', '.join(map(repr, options))}, found {value!r}")
    return value


def with_controller(sc: "Scenario", controller: str | None) -> "Scenario":
    one_of("controller", controller, ("state", "output"))
    return sc if controller is None or controller == sc.controller else sc.with_changes(controller=controller)


@contextmanager
def named_as(names: Mapping[str, str]) -> Iterator[None]:
    """An argument error raised inside names the argument as the caller wrote it, with the same
    problem text: a command maps ``steps`` to ``--steps``, ``poscon.run`` the launcher's
    ``--window`` to ``window``."""
    try:
        yield
    except ScenarioError as e:
        if e.where in names:
            raise ScenarioError(names[e.where], e.problem) from None
        raise
