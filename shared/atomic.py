"""Atomic file writes: the one way poscon writes a file a reader may look at meanwhile.

A file is written under a temporary name in its own directory and renamed over the target
(``os.replace`` is atomic on POSIX), so a reader never sees half a file, and a failure (bad input
found late, Ctrl-C, a full disk) leaves any previous file untouched and no temporary behind.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


@contextmanager
def atomic_target(path: str | Path) -> Iterator[Path]:
    """A temporary path to write ``path``'s new content to; renamed over ``path`` on success.

    The temporary name keeps the suffix (``np.savez`` adds ``.npz`` to a name without it)."""
    target = Path(path)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}{target.suffix}")
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_target(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as indented JSON with a final newline (every JSON file poscon writes) atomically."""
    write_text(path, json.dumps(data, indent=2) + "\n")
