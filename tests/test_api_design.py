"""``poscon.design``: certified gains with the properties the theorems need, or a DesignError
naming the follower, the condition and the number, as the command line says it."""

from __future__ import annotations

import json

import numpy as np
import pytest

import poscon
from poscon.coordinator.cli import main as cli

SCHUR = 1.0  # spectral radius strictly below this


def rho(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def test_designed_gains_have_the_required_properties():
    sc = poscon.load("paper-repaired")
    d = poscon.design(sc)
    assert isinstance(d, poscon.Design) and sorted(d.followers) == list(sc.ids) and d.mu == sc.mu
    A0, C0 = sc.leader.A, sc.leader.C
    for f in sc.followers:
        g = d.followers[f.id]
        assert (g.K1 <= 0).all() and (f.A + f.B @ g.K1 >= 0).all() and rho(f.A + f.B @ g.K1) < SCHUR
        assert (g.K3 >= 0).all() and (f.A - g.K3 @ f.C >= -1e-12).all() and rho(f.A - g.K3 @ f.C) < SCHUR
        np.testing.assert_allclose(g.K2, g.U - g.K1 @ g.X)
        # the regulator equations A X + B U = X A0, C X = C0, with X, U >= 0
        np.testing.assert_allclose(f.A @ g.X + f.B @ g.U, g.X @ A0, atol=1e-9)
        np.testing.assert_allclose(f.C @ g.X, C0, atol=1e-9)
        assert (g.X >= -1e-12).all() and (g.U >= -1e-12).all()


def test_impossible_design_names_follower_condition_and_number(capsys, tmp_path):
    with pytest.raises(poscon.DesignError) as e:
        poscon.design("paper")
    err = e.value
    assert err.agent == 3 and "not positively stabilizable" in err.condition and err.value == pytest.approx(1.0)
    assert "follower 4" in err.detail  # the other impossible follower is named too
    out = tmp_path / "d.json"
    assert cli(["design", "paper", "-o", str(out)]) == 1
    assert capsys.readouterr().err.strip() == f"poscon design: {err}"
    assert not out.exists()


def test_paper_lmi_fails_on_follower_1():
    with pytest.raises(poscon.DesignError) as e:
        poscon.design("paper", method="paper-lmi")
    assert e.value.agent == 1 and "(a')" in e.value.condition


def test_out_is_the_file_the_command_line_writes(tmp_path):
    d = poscon.design("paper-repaired", out=tmp_path / "api.json")
    assert cli(["design", "paper-repaired", "-o", str(tmp_path / "cli.json")]) == 0
    assert (tmp_path / "api.json").read_bytes() == (tmp_path / "cli.json").read_bytes()
    assert json.loads((tmp_path / "api.json").read_text())["mu"] == d.mu


def test_a_failed_design_leaves_an_existing_file_alone(tmp_path):
    out = tmp_path / "d.json"
    out.write_text("keep me", encoding="utf-8")
    with pytest.raises(poscon.DesignError):
        poscon.design("paper", out=out)
    assert out.read_text(encoding="utf-8") == "keep me" and not list(tmp_path.glob("*.tmp"))


def test_keep_given_keeps_the_published_gains():
    sc = poscon.load("paper")
    d = poscon.design(sc, keep_given=True)
    assert {g.source for g in d.followers.values()} == {"given"}
    np.testing.assert_array_equal(d.followers[1].K1, sc.follower(1).K1)


def test_unknown_method_is_bad_input():
    with pytest.raises(poscon.ScenarioError, match="method: expected one of 'lp', 'paper-lmi', found 'newton'"):
        poscon.design("paper-repaired", method="newton")
