"""The worked example users run (examples/paper_walkthrough.py) and README's ten lines run as
written, through ``import poscon`` alone."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIGURES = {"observer_error", "observer_state", "tracking_error", "plant_state", "outputs", "min_state"}


def test_walkthrough_runs_and_writes_its_figures(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "paper_walkthrough.py"), str(tmp_path / "figs"),
                          "--steps", "80"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "paper: 9 of 64 checks fail" in text
    assert "no certified design: follower 3: not positively stabilizable" in text
    assert "negative states in followers 1 " in text
    assert "paper-repaired: every check passes" in text and "positivity ok" in text
    rows = re.findall(r"^ +([\d.]+) +(ok|FAIL) ", text, flags=re.MULTILINE)
    assert [mu for mu, _ in rows] == ["0.05", "0.165", "0.3", "0.45", "0.7"]
    assert dict(rows)["0.165"] == "ok" and dict(rows)["0.7"] == "FAIL"
    pngs = {p.name for p in (tmp_path / "figs").glob("*.png")}
    assert pngs == {f"repaired_{n}.png" for n in FIGURES} | {"mu_comparison.png"}


def test_readme_python_section_runs_as_written(tmp_path):
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    section = readme.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    assert code.startswith("import poscon\n") and len(code.strip().splitlines()) <= 12
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "FAILED: 55 of 64 checks passed or informational, 9 failed" in out.stdout
    assert (tmp_path / "x2.png").stat().st_size > 0
    last = out.stdout.strip().splitlines()[-3:]
    assert [line.split()[0] for line in last] == ["0.05", "0.165", "0.3"]
