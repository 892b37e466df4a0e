"""shared.atomic: a reader sees the old file or the new one, never half of one, and no temporary stays."""

from __future__ import annotations

import json

import numpy as np
import pytest

from poscon.shared import atomic


def test_write_text_and_json_replace_the_file(tmp_path):
    p = tmp_path / "a.json"
    atomic.write_text(p, "old\n")
    atomic.write_json(p, {"x": [1, 2]})
    assert p.read_text() == '{\n  "x": [\n    1,\n    2\n  ]\n}\n' and json.loads(p.read_text()) == {"x": [1, 2]}
    assert [q.name for q in tmp_path.iterdir()] == ["a.json"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "t.npz"
    atomic.write_text(p, "previous")
    with pytest.raises(RuntimeError):
        with atomic.atomic_target(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    assert p.read_text() == "previous" and [q.name for q in tmp_path.iterdir()] == ["t.npz"]
    with pytest.raises(TypeError):
        atomic.write_json(p, {"x": object()})  # fails while serialising: nothing written
    assert p.read_text() == "previous" and [q.name for q in tmp_path.iterdir()] == ["t.npz"]


def test_the_temporary_keeps_the_suffix(tmp_path):
    """np.savez appends .npz to a name without it: the temporary name must end as the target does."""
    p = tmp_path / "t.npz"
    with atomic.atomic_target(p) as tmp:
        assert tmp.suffix == ".npz" and tmp.parent == tmp_path
        np.savez(tmp, a=np.arange(3))
    np.testing.assert_array_equal(np.load(p)["a"], np.arange(3))
    assert [q.name for q in tmp_path.iterdir()] == ["t.npz"]
