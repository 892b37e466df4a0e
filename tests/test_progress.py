"""The progress bar: silent off a terminal and for quick jobs, one line with rate and ETA, ended by
exactly one newline; and the design's progress callback."""

from __future__ import annotations

import io

import pytest

from poscon.coordinator.commands.progress import ProgressBar, format_duration, format_line
from poscon.shared.model.load import load_scenario
from poscon.shared.theory.design import design_scenario, resolve_design
from poscon.shared.theory.generate import generate_scenario


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def bar(stream, clock, **kw) -> ProgressBar:
    return ProgressBar("simulate paper", stream=stream, clock=clock, **kw)


def test_nothing_is_written_when_stderr_is_not_a_terminal():
    s, c = io.StringIO(), Clock()
    b = bar(s, c)
    assert b.enabled is False
    for k in range(0, 101, 10):
        c.t += 1.0
        b(k, 100)
    b.close()
    assert s.getvalue() == ""


def test_a_long_job_draws_one_line_with_rate_and_eta_and_ends_it_once():
    s, c = Terminal(), Clock()
    b = bar(s, c, unit="steps")
    b(10, 1000)  # before the delay: nothing
    assert s.getvalue() == ""
    c.t += 2.0
    b(500, 1000)
    first = s.getvalue()
    assert first.startswith("\rsimulate paper [###############...............]  50.0% 500/1000")
    assert "(250 steps/s)" in first and "ETA 0:02" in first and "\n" not in first
    c.t += 0.01
    b(510, 1000)  # within min_interval: not redrawn
    assert s.getvalue() == first
    c.t += 1.99
    b(1000, 1000)
    out = s.getvalue()
    assert out.endswith("100.0% 1000/1000 (250 steps/s) in 0:04\n") and out.count("\n") == 1
    b(1000, 1000)  # the simulator reports the end again: ignored
    b.close()
    assert s.getvalue() == out


def test_a_shorter_line_blanks_the_rest_of_the_longer_one():
    s, c = Terminal(), Clock()
    b = ProgressBar("x", stream=s, clock=c, delay=0.0, min_interval=0.0)
    c.t += 1.0
    b(1, 10_000_000)  # tiny rate: a long ETA
    long_len = len(s.getvalue()) - 1
    c.t += 1e6
    b(9_999_999, 10_000_000)
    last = s.getvalue().rsplit("\r", 1)[1]
    assert len(last) >= long_len


def test_a_quick_job_stays_silent_and_writes_no_newline():
    s, c = Terminal(), Clock()
    b = bar(s, c)
    c.t += 0.2
    b(50, 100)
    c.t += 0.1
    b(100, 100)
    b.close()
    assert s.getvalue() == ""


def test_close_ends_an_interrupted_line_with_a_newline_once():
    s, c = Terminal(), Clock()
    with bar(s, c) as b:
        c.t += 1.0
        b(3, 10)
    assert s.getvalue().endswith("3/10 (3/s) ETA 0:02\n") and s.getvalue().count("\n") == 1
    b.close()
    assert s.getvalue().count("\n") == 1


def test_a_broken_stream_silences_the_bar_instead_of_failing():
    s, c = Terminal(), Clock()
    b = bar(s, c)
    s.close()
    c.t += 1.0
    b(1, 2)  # ValueError: I/O operation on closed file, swallowed
    b(2, 2)
    b.close()
    assert b.enabled is False


def test_zero_total_and_formats():
    assert format_line("x", 0, 0, 0.0).startswith("x [" + "#" * 30 + "] 100.0% 0/0")
    assert format_duration(7.4) == "0:07" and format_duration(754) == "12:34"
    assert format_duration(3723) == "1:02:03" and format_duration(float("inf")) == "?"
    assert "ETA ?" in format_line("x", 0, 10, 5.0)


@pytest.mark.parametrize("strict", [False, True])
def test_design_reports_progress_over_followers(strict):
    sc = load_scenario("paper-repaired")
    calls: list[tuple[int, int]] = []
    (design_scenario if strict else resolve_design)(sc, progress=lambda d, t: calls.append((d, t)))
    assert calls == [(i, sc.N) for i in range(1, sc.N + 1)]


def test_design_progress_of_a_large_pooled_scenario_reaches_the_end():
    sc = generate_scenario(300, seed=3)
    seen: list[tuple[int, int]] = []
    design_scenario(sc, progress=lambda d, t: seen.append((d, t)))
    assert len(seen) == 300 and seen[-1] == (300, 300) and [d for d, _ in seen] == list(range(1, 301))
