"""``poscon.check`` and ``CheckReport``: the command line's report, iterable, with ``failed()``,
``to_dict()``, a readable repr and an HTML table."""

from __future__ import annotations

import json
from html.parser import HTMLParser

import pytest

import poscon
from poscon.coordinator.cli import main as cli


@pytest.fixture(scope="module")
def paper_report() -> poscon.CheckReport:
    return poscon.check("paper")


class Table(HTMLParser):
    """Rows of cells of the first table in an HTML fragment, and every bold text."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self.bold: list[str] = []
        self._cell: list[str] | None = None
        self._in_b = False

    def handle_starttag(self, tag, attrs):
        if tag == "tr":
            self.rows.append([])
        elif tag in ("td", "th"):
            self._cell = []
        elif tag == "b":
            self._in_b = True

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self.rows[-1].append("".join(self._cell))
            self._cell = None
        elif tag == "b":
            self._in_b = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        if self._in_b:
            self.bold.append(data)


def test_report_is_iterable_and_failed_is_a_method(paper_report):
    r = paper_report
    assert list(r) == list(r.checks) and len(r) == len(r.checks) == 64
    assert not r.ok
    failed = r.failed()
    assert isinstance(failed, tuple) and len(failed) == 9
    assert failed == tuple(c for c in r if c.required and not c.passed)
    assert {(c.id, c.agent) for c in failed} >= {("follower.positively_stabilizable", 3),
                                                ("follower.positively_stabilizable", 4)}
    repaired = poscon.check("paper-repaired")
    assert repaired.ok and repaired.failed() == ()


def test_to_dict_is_the_json_of_the_command_line(paper_report, capsys):
    assert cli(["check", "paper", "--json"]) == 1
    assert json.loads(capsys.readouterr().out) == paper_report.to_dict()
    json.dumps(paper_report.to_dict(), allow_nan=False)


def test_str_is_the_table_of_the_command_line(paper_report, capsys):
    assert cli(["check", "paper"]) == 1
    assert capsys.readouterr().out == str(paper_report) + "\n"


def test_repr_names_every_failure(paper_report):
    text = repr(paper_report)
    first, *rest = text.splitlines()
    assert first == "<CheckReport paper: FAILED: 55 of 64 checks passed or informational, 9 failed>"
    assert len(rest) == 9 and all(line.startswith("  FAIL ") for line in rest)
    assert "  FAIL follower.positively_stabilizable f3: best spectral radius" in text
    assert "  FAIL mu.paper_bound: mu = 0.3" in text


def test_html_table_has_every_check_escaped(paper_report):
    t = Table()
    t.feed(paper_report._repr_html_())
    head, *rows = t.rows
    assert head == ["", "check", "agent", "graph", "value", "detail"]
    assert len(rows) == len(paper_report)
    assert [r[1] for r in rows] == [c.id for c in paper_report]
    assert [r[5] for r in rows] == [c.detail for c in paper_report]  # escaped, and read back intact
    assert sum(r[0] == "FAIL" for r in rows) == len(paper_report.failed()) == t.bold.count("FAIL")
    odd = poscon.check(poscon.load("paper-copositive").replace(name="a<b>&c"))._repr_html_()
    assert "a&lt;b&gt;&amp;c" in odd and "a<b>" not in odd


def test_a_design_file_or_object_is_audited(tmp_path):
    d = poscon.design("paper-repaired", out=tmp_path / "d.json")
    by_file = poscon.check("paper-repaired", tmp_path / "d.json")
    by_object = poscon.check("paper-repaired", d)
    assert by_file.gains_from == f"design file {tmp_path / 'd.json'}"
    assert [(c.id, c.agent, c.passed, c.value) for c in by_file] == [(c.id, c.agent, c.passed, c.value) for c in by_object]
    assert "gains.regulator" in {c.id for c in by_file} and by_file.ok


def test_method_and_design_errors():
    with pytest.raises(poscon.ScenarioError, match="method: expected one of 'lp', 'paper-lmi'"):
        poscon.check("paper", method="newton")
    with pytest.raises(poscon.ScenarioError, match="design: expected a Design or a design.json path"):
        poscon.check("paper", design=0.3)


def test_a_fault_plan_adds_its_checks(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text('[[fault]]\nkind = "bernoulli"\nlinks = "all"\np = 0.3\n', encoding="utf-8")
    plain = poscon.check("paper-repaired")
    faulty = poscon.check("paper-repaired", faults=plan)
    assert [c.id for c in faulty][:len(plain)] == [c.id for c in plain]
    added = {c.id: c for c in list(faulty)[len(plain):]}
    assert set(added) == {"faults.positivity", "faults.bound"}
    # mu = 0.165 is within the exact nonnegativity bound 1/3: positivity survives any drop pattern
    assert added["faults.positivity"].passed and faulty.ok
    assert added["faults.positivity"].value == pytest.approx(1 / 3)
