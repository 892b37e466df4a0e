"""model.fields: the one validator of matrices, vectors and numbers, for scenario and design files alike."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from poscon.shared.errors import ScenarioError
from poscon.shared.model import fields
from poscon.shared.model.gains import design_from_dict, design_to_dict, read_design

from .conftest import hand_design


def problem(fn, *args) -> ScenarioError:
    with pytest.raises(ScenarioError) as e:
        fn(*args)
    return e.value


@pytest.mark.parametrize("value,shape,needle", [
    (True, (1, 1), "found a boolean"),
    ([1, 2], (1, 2), "list of rows"),
    ([], (None, None), "list of rows"),
    ([[1, 2], [3]], (2, 2), "different or zero lengths"),
    ([[1, "x"]], (1, 2), "entry [0][1] is 'x', not a number"),
    ([[1, False]], (1, 2), "entry [0][1] is False, not a number"),
    ([[float("nan")]], (1, 1), "entry [0][0] is nan, not finite"),
    ([[1.0, 2.0]], (2, "m"), "expected shape (2, m) but found (1, 2)"),
    ([[1.0, 2.0]], (None, 3), "expected shape (_, 3) but found (1, 2)"),
])
def test_matrix_problems_name_the_place(value, shape, needle):
    e = problem(fields.matrix, "f.toml: follower 3: B", value, shape)
    assert e.where == "f.toml: follower 3: B" and needle in e.problem, e.problem


def test_matrix_values_are_frozen_floats():
    a = fields.matrix("w", [[1, 2], [3, 4]], (2, None))
    assert a.dtype == float and not a.flags.writeable
    assert_array_equal(a, [[1.0, 2.0], [3.0, 4.0]])
    assert_array_equal(fields.matrix("w", 2.5, (1, 1)), [[2.5]])
    assert "must be square" in problem(fields.square, "w", [[1, 2]]).problem


def test_vector_integer_positive():
    assert_array_equal(fields.vector("w", [0, 1.5], 2, nonnegative=True), [0.0, 1.5])
    assert "initial states must be nonnegative" in problem(fields.vector, "w", [-1.0], 1, True).problem
    assert "expected length 3 but found 2" in problem(fields.vector, "w", [1, 2], 3).problem
    assert fields.integer("w", 4, 1) == 4
    assert ">= 1, found 0" in problem(fields.integer, "w", 0, 1).problem
    assert "expected an integer" in problem(fields.integer, "w", True, 0).problem
    assert fields.positive("w", 3) == 3.0 and isinstance(fields.positive("w", 3), float)
    for bad in (0, -1, float("inf"), True, "x"):
        assert "must be a positive number" in problem(fields.positive, "w", bad).problem
    assert 'or "auto"' in problem(fields.positive, "w", -1, '"auto"').problem


def test_design_file_uses_the_same_messages(tmp_path, paper):
    good = design_to_dict(hand_design(paper, 0.3))
    back = design_from_dict(json.loads(json.dumps(good)), paper, "d.json")
    for fid, g in hand_design(paper, 0.3).followers.items():
        assert_array_equal(back.followers[fid].K2, g.K2)
    bad = json.loads(json.dumps(good))
    bad["followers"]["3"]["K1"] = [[0.0]]
    e = problem(design_from_dict, bad, paper, "d.json")
    assert e.where == "d.json: follower 3: K1" and "expected shape (1, 2) but found (1, 1)" in e.problem
    bad = json.loads(json.dumps(good))
    bad["followers"]["2"]["X"][0][0] = "a"
    assert "not a number" in problem(design_from_dict, bad, paper, "d.json").problem
    bad = json.loads(json.dumps(good))
    del bad["followers"]["4"]["U"]
    e = problem(design_from_dict, bad, paper, "d.json")
    assert e.where == "d.json: follower 4: U" and "list of rows" in e.problem
    e = problem(design_from_dict, {**good, "mu": 0}, paper, "d.json")
    assert e.where == "d.json: mu" and "positive number" in e.problem
    e = problem(design_from_dict, {**good, "P0": [1.0, -1.0, 1.0]}, paper, "d.json")
    assert e.where == "d.json: P0" and "positive" in e.problem
    p = tmp_path / "design.json"
    p.write_text(json.dumps({**good, "mu": float("nan")}))
    e = problem(read_design, p, paper)
    assert e.where == f"{p}: mu"
    np.testing.assert_array_equal(design_from_dict({**good, "P0": [1, 2, 3]}, paper).P0, [1.0, 2.0, 3.0])
