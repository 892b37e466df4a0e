"""A run's record streamed to disk while the run goes: ``trajectory.stream`` in the run directory.

The clock's recorder appends every range of complete steps as one *frame*; at the end of the run
``trajectory.npz`` is written from the frames (member by member, a frame at a time: memory does
not grow with T) and the stream file is removed. A run directory without ``trajectory.npz`` but
with a stream (a run still going, or a clock that was killed) reads as the record of the steps
flushed so far: ``StreamRecord`` gives the ``trajectory.npz`` keys of those steps.

Why one append-only file of checksummed frames (and not one atomic file per chunk): a long run
flushes thousands of times; one ``write(2)`` per flush to one open file costs no file creation,
rename or directory entry, the directory stays four files, and the npz is assembled by reading
one file in order. Crash safety without renames: a frame is written with a single ``write`` after
all earlier ones, so a SIGKILL at any instant leaves every earlier frame intact and at most the
last one torn; the reader takes frames while each is whole (its length fits the file) and its
CRC-32 matches, and stops at the first that is not. A SIGKILL does not lose what ``write``
returned (the kernel holds it); ``fsync`` guards against a machine crash and is done at most
every ``FSYNC_PERIOD`` seconds and at the end.

Layout (little-endian)::

    header  b"POSCONST" | u32 version | u32 n | n bytes of JSON | u32 CRC-32 of the JSON
            JSON: {"T", "graph_names", "controller", "keys": [[name, dtype, tail, kind], ...]}
    frame   b"FRME" | i64 first | i64 stop | i64 D | i64 E | i64 A | i64 flags | u32 CRC-32
            then, for each key in order, its rows of the frame as C-order bytes: kind "state"
            has the rows of steps first .. stop-1, kind "step" (sigma, u) those of steps
            first .. min(stop, T)-1; then the fault rows of those steps: D drop rows [k, j, i],
            E delay rows [k, j, i, d], A absence rows [i, start, stop] cut to the frame's steps
            (all int64). flags bit 0: the record has fault arrays. The CRC covers the frame
            header before it and the payload. Frames are contiguous: first = previous stop.

A record of frames up to ``stop`` holds steps 0 .. K = stop - 1 (state rows 0..K, step rows
0..K-1), as ``trajectory_from_rows`` cuts a partial record.
"""

from __future__ import annotations

import json
import os
import struct
import time
import zipfile
import zlib
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from poscon.shared import atomic
from poscon.shared.errors import ScenarioError
from poscon.shared.model.fault_realization import RECORD_COLUMNS, RECORD_KEYS, cut_record
from poscon.shared.record.faultlog import merge_absent
from poscon.shared.record.rows import Shapes
from poscon.shared.record.trajectory import Trajectory, chunk_arrays, trajectory_from_arrays

STREAM_NAME = "trajectory.stream"
MAGIC, FRAME_MAGIC, VERSION = b"POSCONST", b"FRME", 1
_HEAD = struct.Struct("<8sII")
_CRC = struct.Struct("<I")
_FRAME = struct.Struct("<4sqqqqqqI")
HAS_FAULTS = 1
"""Frame flag: the record has fault arrays (a plan, or faults found during the run)."""
FSYNC_PERIOD = 1.0
"""Seconds between two fsyncs of the stream at most (a SIGKILL needs none: see the docstring)."""
NPZ_ORDER = ("k", "sigma", "x0", "y0", "graph_names", "controller")
"""The first keys of ``trajectory.npz``, as ``Trajectory.arrays`` orders them (then per follower)."""


def stream_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / STREAM_NAME


@dataclass(frozen=True)
class Key:
    name: str
    dtype: np.dtype
    tail: tuple[int, ...]
    state: bool
    """True: one row per step 0..K; False: per step 0..K-1 (sigma, u)."""

    def row_bytes(self) -> int:
        return int(np.prod(self.tail, dtype=np.int64)) * self.dtype.itemsize


def stream_keys(shapes: Shapes) -> list[Key]:
    """The keys a frame holds, in order (those of ``chunk_arrays``)."""
    f8, i8 = np.dtype(np.float64), np.dtype(np.int64)
    q = () if shapes.q == 1 else (shapes.q,)
    keys = [Key("sigma", i8, (), False), Key("x0", f8, (shapes.n0,), True), Key("y0", f8, q, True)]
    for fid in sorted(shapes.followers):
        n, m = shapes.followers[fid]
        keys += [Key(f"x_{fid}", f8, (n,), True), Key(f"w_{fid}", f8, (shapes.n0,), True),
                 Key(f"y_{fid}", f8, q, True), Key(f"e_{fid}", f8, q, True),
                 Key(f"u_{fid}", f8, () if m == 1 else (m,), False)]
        if shapes.output_feedback:
            keys.append(Key(f"eta_{fid}", f8, (n,), True))
    return keys


FIRST, STOP, OFFSET, DROPS, DELAYS, ABSENT, FLAGS = range(7)
"""Columns of a frame index row: its steps [first, stop), where its payload starts in the file, its
fault row counts, its flags. An index is a flat ``array("q")`` of such rows (7 int64 a frame:
what a long run's index costs, not a Python object per frame)."""


class _Layout:
    """Where each key's rows sit in a frame's payload: a key's offset is a sum of the row bytes of
    the keys before it, per state row and per step row."""

    def __init__(self, keys: Sequence[Key]) -> None:
        self.before: dict[str, tuple[int, int]] = {}
        s = t = 0
        for k in keys:
            self.before[k.name] = (s, t)
            s, t = (s + k.row_bytes(), t) if k.state else (s, t + k.row_bytes())
        self.state_bytes, self.step_bytes = s, t

    def signals(self, n_state: int, n_step: int) -> int:
        return self.state_bytes * n_state + self.step_bytes * n_step

    def at(self, name: str, n_state: int, n_step: int) -> int:
        s, t = self.before[name]
        return s * n_state + t * n_step


def _steps(first: int, stop: int, T: int) -> tuple[int, int]:
    """(state rows, step rows) of a frame of steps [first, stop)."""
    return stop - first, max(0, min(stop, T) - first)


def _fault_bytes(nd: int, ne: int, na: int) -> int:
    return 8 * sum(c * n for c, n in zip(RECORD_COLUMNS, (nd, ne, na)))


class StreamWriter:
    """Appends frames to ``trajectory.stream`` (created, or truncated, here)."""

    def __init__(self, path: str | Path, shapes: Shapes, C0: np.ndarray, graph_names: Sequence[str],
                 controller: str, T: int) -> None:
        self.path, self.shapes, self.C0, self.T = Path(path), shapes, np.asarray(C0, dtype=float), T
        self.keys = stream_keys(shapes)
        self.graph_names, self.controller = tuple(graph_names), controller
        meta = json.dumps({"T": T, "graph_names": list(self.graph_names), "controller": controller,
                           "keys": [[k.name, k.dtype.str, list(k.tail), "state" if k.state else "step"]
                                    for k in self.keys]}).encode()
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.size = 0
        self._write(_HEAD.pack(MAGIC, VERSION, len(meta)) + meta + _CRC.pack(zlib.crc32(meta)))
        os.fsync(self.fd)
        self.synced = time.monotonic()
        self.index = array("q")
        """The frames written (``FIRST`` ... ``FLAGS`` rows)."""
        self.stop = 0
        """Steps 0 .. stop-1 are on disk."""

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
        self.size += len(data)

    def append(self, first: int, sigma: np.ndarray, x0: np.ndarray, rows: Mapping[int, np.ndarray],
               faults: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> None:
        """Steps first .. first+S-1 (S = len(x0), first = the steps on disk so far): sigma of those
        < T, x0 (S, n0), each follower's rows (S, width), and their fault rows (drops, delays,
        absences cut to the steps; None: the record has no fault arrays)."""
        assert first == self.stop, f"frames are contiguous: {first} != {self.stop}"
        stop = first + len(x0)
        z = chunk_arrays(self.shapes, self.C0, sigma, x0, rows, min(stop, self.T) - first)
        parts = [np.ascontiguousarray(z[k.name], dtype=k.dtype) for k in self.keys]
        f = [np.zeros((0, c), np.int64) for c in RECORD_COLUMNS] if faults is None else \
            [np.ascontiguousarray(a, dtype=np.int64).reshape(-1, c) for a, c in zip(faults, RECORD_COLUMNS)]
        payload = b"".join([p.tobytes() for p in parts] + [a.tobytes() for a in f])
        flags = 0 if faults is None else HAS_FAULTS
        head = _FRAME.pack(FRAME_MAGIC, first, stop, *(len(a) for a in f), flags, 0)[:-_CRC.size]
        offset = self.size + _FRAME.size
        self._write(head + _CRC.pack(zlib.crc32(payload, zlib.crc32(head))) + payload)
        self.index.extend((first, stop, offset, *(len(a) for a in f), flags))
        self.stop = stop
        if time.monotonic() - self.synced >= FSYNC_PERIOD:
            os.fsync(self.fd)
            self.synced = time.monotonic()

    def close(self) -> None:
        if self.fd >= 0:
            try:
                os.fsync(self.fd)
            finally:
                os.close(self.fd)
                self.fd = -1

    def record(self, upto: int | None = None) -> "StreamRecord":
        """The record written so far, up to step ``upto`` (from this writer's own index: nothing is
        scanned)."""
        return StreamRecord(self.path, upto, _known=(self.T, self.graph_names, self.controller, self.keys, self.index))


def _read_header(fh: Any, where: str) -> tuple[int, tuple[str, ...], str, list[Key]]:
    head = fh.read(_HEAD.size)
    if len(head) < _HEAD.size or head[:8] != MAGIC:
        raise ScenarioError(where, "not a poscon record stream")
    _, version, n = _HEAD.unpack(head)
    if version != VERSION:
        raise ScenarioError(where, f"record stream version {version}, this poscon reads {VERSION}")
    meta, crc = fh.read(n), fh.read(_CRC.size)
    if len(meta) < n or len(crc) < _CRC.size or _CRC.unpack(crc)[0] != zlib.crc32(meta):
        raise ScenarioError(where, "the record stream's header is incomplete or damaged")
    m = json.loads(meta)
    keys = [Key(name, np.dtype(dt), tuple(tail), kind == "state") for name, dt, tail, kind in m["keys"]]
    return int(m["T"]), tuple(m["graph_names"]), str(m["controller"]), keys


def _scan(fh: Any, size: int, T: int, layout: _Layout) -> array:
    """The index of the whole frames, in order, up to the first torn, damaged or out-of-order one."""
    index = array("q")
    at, expect = fh.tell(), 0
    while at + _FRAME.size <= size:
        head = fh.read(_FRAME.size)
        magic, first, stop, nd, ne, na, flags, crc = _FRAME.unpack(head)
        if magic != FRAME_MAGIC or first != expect or stop <= first or min(nd, ne, na) < 0:
            break
        offset = at + _FRAME.size
        length = layout.signals(*_steps(first, stop, T)) + _fault_bytes(nd, ne, na)
        if offset + length > size:
            break
        if zlib.crc32(fh.read(length), zlib.crc32(head[:-_CRC.size])) != crc:
            break
        index.extend((first, stop, offset, nd, ne, na, flags))
        at, expect = offset + length, stop
    return index


class StreamRecord(Mapping[str, np.ndarray]):
    """The ``trajectory.npz`` keys of a streamed record (steps 0..K of its whole frames), read
    from the file when asked for. A context manager, as ``np.load``'s NpzFile."""

    def __init__(self, path: str | Path, upto: int | None = None, _known: tuple | None = None) -> None:
        """``upto``: read steps 0 .. min(upto, the last flushed) only."""
        self.path = Path(path)
        where = str(self.path)
        try:
            self.fh = open(self.path, "rb")
        except OSError as e:
            raise ScenarioError(where, f"cannot read the record stream: {e}") from None
        if _known is not None:
            self.T, self.graph_names, self.controller, keys, index = _known
            self.layout = _Layout(keys)
        else:
            self.T, self.graph_names, self.controller, keys = _read_header(self.fh, where)
            self.layout = _Layout(keys)
            index = _scan(self.fh, os.fstat(self.fh.fileno()).st_size, self.T, self.layout)
        self.index = np.array(index, dtype=np.int64).reshape(-1, 7)
        if upto is not None:
            self.index = self.index[self.index[:, FIRST] <= upto]
        if not len(self.index):
            self.close()
            raise ScenarioError(where, "the run recorded no step yet (its clock ended before its first flush)")
        self.keys_ = {k.name: k for k in keys}
        last = int(self.index[-1, STOP]) - 1
        self.K = last if upto is None else min(last, upto)
        self.has_faults = bool((self.index[:, FLAGS] & HAS_FAULTS).any())

    def _frame(self, f: int) -> tuple[int, int, int, int, int]:
        """(first, state rows, step rows, payload offset, where its fault rows start) of frame f."""
        first, stop, offset = (int(v) for v in self.index[f, :3])
        n_state, n_step = _steps(first, stop, self.T)
        return first, n_state, n_step, offset, offset + self.layout.signals(n_state, n_step)

    def _rows_of(self, k: Key, f: int, lo: int, hi: int, into: memoryview) -> None:
        """Rows lo .. hi-1 (steps, inside frame f) of key ``k`` into ``into``."""
        first, n_state, n_step, offset, _ = self._frame(f)
        rb = k.row_bytes()
        self.fh.seek(offset + self.layout.at(k.name, n_state, n_step) + (lo - first) * rb)
        if self.fh.readinto(into) != (hi - lo) * rb:
            raise ScenarioError(str(self.path), "the record stream is shorter than its frames say")

    # -- Mapping ----------------------------------------------------------------------------

    def _names(self) -> list[str]:
        return [*NPZ_ORDER, *(n for n in self.keys_ if n not in NPZ_ORDER), *(RECORD_KEYS if self.has_faults else ())]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())

    def __contains__(self, name: object) -> bool:
        return name in self._names()

    def __getitem__(self, name: str) -> np.ndarray:
        if name == "k":
            return np.arange(self.K + 1)
        if name == "graph_names":
            return np.array(self.graph_names, dtype=str)
        if name == "controller":
            return np.array(self.controller)
        if name in RECORD_KEYS and self.has_faults:
            return self.faults()[name]
        k = self.keys_.get(name)
        if k is None:
            raise KeyError(name)
        return self._read(k, 0, self.total(k))

    def total(self, k: Key) -> int:
        """Rows of key ``k`` in steps 0..K."""
        return self.K + 1 if k.state else min(self.K, self.T)

    def _read(self, k: Key, start: int, count: int) -> np.ndarray:
        """Rows start .. start+count-1 of key ``k`` (frames found by search: no pass over all)."""
        out = np.empty((count, *k.tail), dtype=k.dtype)
        if not out.size:
            return out
        flat, rb, done = memoryview(out.reshape(-1).view(np.uint8)), k.row_bytes(), 0
        f = max(0, int(np.searchsorted(self.index[:, FIRST], start, side="right")) - 1)
        while done < count and f < len(self.index):
            first, n_state, n_step, _, _ = self._frame(f)
            lo, hi = max(start + done, first), min(start + count, first + (n_state if k.state else n_step))
            if hi > lo:
                self._rows_of(k, f, lo, hi, flat[done * rb:(done + hi - lo) * rb])
                done += hi - lo
            f += 1
        if done != count:
            raise ScenarioError(str(self.path), f"the record stream holds {done} rows of {k.name}, not {count}")
        return out

    def raw(self, k: Key) -> Iterator[bytes]:
        """The bytes of key ``k``'s rows of steps 0..K, a frame at a time."""
        left, rb = self.total(k), k.row_bytes()
        for f in range(len(self.index)):
            first, n_state, n_step, offset, _ = self._frame(f)
            n = min(n_state if k.state else n_step, left)
            if n <= 0:
                break
            self.fh.seek(offset + self.layout.at(k.name, n_state, n_step))
            yield self.fh.read(n * rb)
            left -= n

    def faults(self) -> dict[str, np.ndarray]:
        """The fault record of steps < K (``cut_record``), absences put back together."""
        parts: dict[str, list[np.ndarray]] = {key: [] for key in RECORD_KEYS}
        for f in np.flatnonzero(self.index[:, DROPS:ABSENT + 1].any(axis=1)).tolist():
            at = self._frame(f)[4]
            for key, c, n in zip(RECORD_KEYS, RECORD_COLUMNS, self.index[f, DROPS:ABSENT + 1].tolist()):
                if n:
                    self.fh.seek(at)
                    parts[key].append(np.frombuffer(self.fh.read(8 * c * n), dtype="<i8").reshape(n, c))
                at += 8 * c * n
        rows = [np.concatenate(parts[key] + [np.zeros((0, c), np.int64)]).astype(np.int64)
                for key, c in zip(RECORD_KEYS, RECORD_COLUMNS)]
        rows[2] = merge_absent(rows[2])
        return cut_record(dict(zip(RECORD_KEYS, rows)), self.K)

    def pieces(self) -> Iterator[Trajectory]:
        """Steps 0..K a frame at a time, each as a Trajectory of its rows (``k`` its step numbers;
        step signals of its steps < K), without fault arrays: what an incremental summary reads."""
        controller = self["controller"]
        for f in range(len(self.index)):
            first, n_state, n_step, _, _ = self._frame(f)
            n = min(n_state, self.K + 1 - first)
            z: dict[str, np.ndarray] = {"k": np.arange(first, first + n), "controller": controller}
            for k in self.keys_.values():
                z[k.name] = self._read(k, first, max(0, min(n_state if k.state else n_step, self.total(k) - first)))
            yield trajectory_from_arrays(z, str(self.path))

    def ends(self) -> "RecordEnds":
        """What ``theory.fault_checks.fault_summary`` reads of the record: sigma (K,), x0 of steps 0
        and K, each follower's w of step K, the fault record."""
        x0 = self.keys_["x0"]
        return RecordEnds(sigma=self["sigma"],
                          x0=np.concatenate([self._read(x0, 0, 1), self._read(x0, self.K, 1)]),
                          followers={int(n[2:]): _Last(self._read(k, self.K, 1)) for n, k in self.keys_.items()
                                     if n.startswith("w_")},
                          faults=self.faults() if self.has_faults else None)

    def close(self) -> None:
        self.fh.close()

    def __enter__(self) -> "StreamRecord":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True, eq=False)
class _Last:
    w: np.ndarray


@dataclass(frozen=True, eq=False)
class RecordEnds:
    sigma: np.ndarray
    x0: np.ndarray
    followers: dict[int, _Last]
    faults: dict[str, np.ndarray] | None


def write_npz(rec: StreamRecord, path: str | Path) -> None:
    """``trajectory.npz`` of the record (atomically), every big member written a frame at a time
    with its shape known in advance: memory holds one frame, not the run."""
    from numpy.lib import format as npf

    def header(fh: Any, dtype: np.dtype, shape: tuple[int, ...]) -> None:
        npf.write_array_header_1_0(fh, {"descr": npf.dtype_to_descr(dtype), "fortran_order": False, "shape": shape})

    with atomic.atomic_target(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name in rec:
            with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                k = rec.keys_.get(name)
                if k is not None:
                    header(fh, k.dtype, (rec.total(k), *k.tail))
                    for data in rec.raw(k):
                        fh.write(data)
                elif name == "k":
                    header(fh, np.dtype(np.int64), (rec.K + 1,))
                    for first, stop in rec.index[:, FIRST:STOP + 1].tolist():
                        fh.write(np.arange(first, min(stop, rec.K + 1), dtype=np.int64).tobytes())
                else:
                    npf.write_array(fh, np.asanyarray(rec[name]), allow_pickle=False)
