"""The one validator of input values: matrices, vectors and numbers read from TOML or JSON.

Scenario files (``model.load``) and design files (``model.gains``) both come through here, so a
matrix is checked the same way wherever it is read and every message has one form. ``where`` is
the full location of the value (``paper.toml: follower 3: B``); a problem raises
``ScenarioError(where, problem)``. Accepted arrays come back as read-only float arrays.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from poscon.shared.errors import ScenarioError

Size = int | str | None
"""One entry of an expected shape: a required size, or a name (or None) for a free one."""


def frozen(a: Any) -> np.ndarray:
    """A read-only float copy of ``a``: the records hold arrays nobody can change behind them."""
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def is_number(v: Any) -> bool:
    """An int or a float, not a bool (TOML and JSON booleans are ints to Python)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def is_int(v: Any) -> bool:
    """An int, not a bool."""
    return isinstance(v, int) and not isinstance(v, bool)


def _entry(where: str, index: str, v: Any) -> None:
    if not is_number(v):
        raise ScenarioError(where, f"entry {index} is {v!r}, not a number")
    if not math.isfinite(v):
        raise ScenarioError(where, f"entry {index} is {v}, not finite")


def matrix(where: str, value: Any, shape: tuple[Size, Size]) -> np.ndarray:
    """A 2-D finite float matrix from nested lists (a bare number is a 1x1 matrix).

    A size that is a name (or None) is free and is shown as such in the message ("expected shape
    (2, m) but found (1, 2)")."""
    if isinstance(value, bool):
        raise ScenarioError(where, "expected a matrix (list of rows), found a boolean")
    if is_number(value):
        value = [[value]]
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise ScenarioError(where, "expected a matrix written as a list of rows, e.g. [[1, 0], [0, 1]]")
    lengths = {len(r) for r in value}
    if len(lengths) != 1 or 0 in lengths:
        raise ScenarioError(where, f"rows have different or zero lengths {sorted(lengths)}")
    for r, row in enumerate(value):
        for c, v in enumerate(row):
            _entry(where, f"[{r}][{c}]", v)
    a = np.array(value, dtype=float)
    if any(isinstance(s, int) and s != a.shape[i] for i, s in enumerate(shape)):
        shown = ", ".join(str(s) if s is not None else "_" for s in shape)
        raise ScenarioError(where, f"expected shape ({shown}) but found {a.shape}")
    return frozen(a)


def square(where: str, value: Any) -> np.ndarray:
    """A square matrix (a state matrix A)."""
    a = matrix(where, value, (None, None))
    if a.shape[0] != a.shape[1]:
        raise ScenarioError(where, f"must be square, found shape {a.shape}")
    return a


def vector(where: str, value: Any, length: int, nonnegative: bool = False) -> np.ndarray:
    """A 1-D finite float vector of ``length`` entries (a bare number is a 1-vector).

    ``nonnegative``: for initial states, which the problem asks to be nonnegative."""
    if is_number(value):
        value = [value]
    if not isinstance(value, list):
        raise ScenarioError(where, "expected a list of numbers")
    for c, v in enumerate(value):
        _entry(where, f"[{c}]", v)
        if nonnegative and v < 0:
            raise ScenarioError(where, f"entry [{c}] is {v}: initial states must be nonnegative")
    if len(value) != length:
        raise ScenarioError(where, f"expected length {length} but found {len(value)}")
    return frozen(value)


def integer(where: str, value: Any, minimum: int) -> int:
    if not is_int(value):
        raise ScenarioError(where, f"expected an integer, found {value!r}")
    if value < minimum:
        raise ScenarioError(where, f"must be >= {minimum}, found {value}")
    return value


def positive(where: str, value: Any, alternative: str = "") -> float:
    """A finite number > 0; ``alternative`` names the one other accepted value, for the message."""
    if not is_number(value) or not math.isfinite(value) or value <= 0:
        also = f" or {alternative}" if alternative else ""
        raise ScenarioError(where, f"must be a positive number{also}, found {value!r}")
    return float(value)


def name(where: str, value: Any) -> str:
    """A non-empty string."""
    if not isinstance(value, str) or not value:
        raise ScenarioError(where, f"expected a non-empty string, found {value!r}")
    return value
