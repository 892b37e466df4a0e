"""A one-line progress bar on stderr, shown only when stderr is a terminal.

``ProgressBar(label)`` is a ``progress(done, total)`` callback (the simulator's, montecarlo's,
``design``'s). Nothing is written when the stream is not a terminal, nor before ``delay`` seconds
have passed (a command that answers at once prints no bar), and at most every ``min_interval``
seconds. The line shows the fraction, the count, the rate and the time left; it is ended with a
newline when ``done`` reaches ``total`` or on ``close()`` (``with ProgressBar(...) as bar:`` closes
it on an error too), and only if something was drawn. A stream that fails (closed, broken pipe)
silences the bar instead of failing the command.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Callable, TextIO

BAR_WIDTH = 30
"""Characters of the bar itself."""


def format_duration(seconds: float) -> str:
    """0:07, 12:34, 1:02:03 (hours only when needed); "?" when unknown."""
    if not (seconds >= 0) or seconds == float("inf"):
        return "?"
    s = int(seconds + 0.5)
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def format_line(label: str, done: int, total: int, elapsed: float, unit: str = "", width: int = BAR_WIDTH) -> str:
    """The bar's text, without the carriage return: label, bar, percent, count, rate, ETA."""
    frac = min(max(done / total, 0.0), 1.0) if total > 0 else 1.0
    filled = int(width * frac)
    rate = done / elapsed if elapsed > 0 else 0.0
    if done >= total:
        tail = f"in {format_duration(elapsed)}"
    else:
        tail = "ETA " + (format_duration((total - done) / rate) if rate > 0 else "?")
    per = f" {unit}/s" if unit else "/s"
    return (f"{label} [{'#' * filled}{'.' * (width - filled)}] {100 * frac:5.1f}% {done}/{total} "
            f"({rate:,.0f}{per}) {tail}")


class ProgressBar:
    """A ``progress(done, total)`` callback drawing one line; see the module docstring."""

    def __init__(self, label: str, enabled: bool | None = None, stream: TextIO | None = None,
                 min_interval: float = 0.1, delay: float = 0.5, unit: str = "",
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = _is_terminal(self.stream) if enabled is None else enabled
        self.min_interval = min_interval
        self.delay = delay
        self.unit = unit
        self._clock = clock
        self._start = clock()
        self._last = -float("inf")
        self._width = 0
        """Length of the line on screen (0: nothing drawn, or the line was ended)."""
        self._done = False

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or self._done:
            return
        now = self._clock()
        finished = done >= total
        if not finished and (now - self._start < self.delay or now - self._last < self.min_interval):
            return
        if finished and self._width == 0 and now - self._start < self.delay:
            self._done = True  # finished before it was worth showing: stay silent
            return
        self._last = now
        text = format_line(self.label, done, total, now - self._start, self.unit)
        cols = _columns(self.stream)
        if cols is not None and len(text) > cols - 1:
            text = text[: max(cols - 1, 0)]
        pad = " " * max(self._width - len(text), 0)
        self._write("\r" + text + pad)
        self._width = len(text)
        if finished:
            self._done = True
            self._end_line()

    def close(self) -> None:
        """End the line if one is on screen (idempotent)."""
        self._done = True
        self._end_line()

    def _end_line(self) -> None:
        if self._width:
            self._width = 0
            self._write("\n")

    def _write(self, s: str) -> None:
        try:
            self.stream.write(s)
            self.stream.flush()
        except (OSError, ValueError):
            self.enabled = False  # closed or broken stream: stop drawing, never fail the command
            self._width = 0


def _is_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty()) and os.environ.get("TERM") != "dumb"
    except (AttributeError, ValueError, OSError):
        return False


def _columns(stream: TextIO) -> int | None:
    """The terminal's width, or None when unknown."""
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, ValueError, OSError):
        return None
