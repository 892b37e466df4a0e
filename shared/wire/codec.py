"""Encode and decode wire messages. The only module that calls msgpack.

A payload is a msgpack array ``[VERSION, TAG, run_id, ...fields]``; vectors travel as ``bin``
holding little-endian float64 (exact: no decimal round trip). Decoding is strict and bounded:

- the payload size is checked before unpacking (``MAX_PAYLOAD``), and msgpack's own length
  limits reject long strings, bins, arrays and maps inside it;
- the array length and every field's type are exact (``True`` is not an int, a float is not an int);
- vector lengths equal the scenario's (``Shapes``), and every entry is finite;
- step numbers are in [0, MAX_STEPS], agent ids in [0, 2**31);
- a Grant's link masks (one ``bin`` per step, little-endian, no trailing zero byte) hold bits of
  the links of each step's graph only (given the graphs' link counts), one delay per delayed link
  with 1 <= d <= min(k, MAX_DELAY), and no link both dropped and delayed.

Every failure is a ``ProtocolError`` whose ``reason`` is one of ``messages.DROP_REASONS``
("malformed", "non_finite", "version", "foreign_run", "wrong_sender").
"""

from __future__ import annotations

import struct
import threading
from math import isfinite as _isfinite
from typing import Any, Callable, TypeVar

import msgpack
import numpy as np

from poscon.shared.errors import ProtocolError
from poscon.shared.model.faults import MAX_DELAY
from poscon.shared.record.rows import Shapes
from poscon.shared.wire.messages import (MAX_LOST, MAX_STEPS, MAX_WINDOW, VERSION, Drops, End, Grant, LeaderBlock,
                                         ObserverState, Ready, RecordBlock, Rejoin, Report, Seen, Tag)

_M = TypeVar("_M")

MAX_PAYLOAD = 1 << 20
"""Largest payload accepted, bytes (above any real message: a 256-step record block of a
follower with 64 states, a 64-state leader and 8 inputs and outputs is 460 kB)."""
MAX_STR = 512
MAX_REASONS = 64
"""Most entries of a Report's drop counts (there are len(DROP_REASONS) reasons today), and of a
Ready's digest."""
MAX_ITEMS = max(4 * MAX_WINDOW, 2 * MAX_LOST)
MAX_VEC = 4096
"""Largest vector length, entries."""

_F8 = np.dtype("<f8")
_UNPACK = dict(raw=False, use_list=True, strict_map_key=True, max_str_len=MAX_STR,
               max_bin_len=8 * MAX_VEC * MAX_WINDOW, max_array_len=MAX_ITEMS, max_map_len=MAX_REASONS,
               max_ext_len=0)


_PACKERS = threading.local()


def _pack(body: list) -> bytes:
    """``msgpack.packb(body, use_bin_type=True)``, the same bytes, by a ``Packer`` of this thread's
    own kept for the next call (``packb`` makes one per call: half the cost of a small message;
    a Packer is not to be shared by threads). A failed pack leaves it empty for the next one."""
    p = getattr(_PACKERS, "p", None)
    if p is None:
        p = _PACKERS.p = msgpack.Packer(use_bin_type=True)
    return p.pack(body)


def _vec(a: np.ndarray | None) -> bytes | None:
    if a is None:
        return None
    return np.ascontiguousarray(a, dtype=_F8).tobytes()


def _mask(m: int) -> bytes:
    """A link mask as little-endian bytes, as few as hold it (0: no byte)."""
    return m.to_bytes((m.bit_length() + 7) // 8, "little")


def _grant_faults(msg: Grant) -> tuple[list[bytes], list[list[bytes]]]:
    """The wire form of a Grant's masks: a bin per step; per step a pair [mask, one byte per d]."""
    try:
        return [_mask(m) for m in msg.drops], [[_mask(m), bytes(ds)] for m, ds in msg.delays]
    except (OverflowError, TypeError, ValueError, AttributeError) as e:  # a negative mask, a d > 255
        raise ProtocolError("malformed", f"cannot encode the Grant's link masks: {e}") from None


def encode_observer_state(run_id: str, sender: int, step: int, w: np.ndarray) -> bytes:
    """``encode(ObserverState(run_id, sender, step, w))``, the same bytes, without building the
    record: the one message a follower sends every step. ``w`` (n0,) float64."""
    try:
        return _pack([VERSION, Tag.OBSERVER_STATE, run_id, sender, step, _vec(w)])
    except (OverflowError, TypeError, ValueError) as e:
        raise ProtocolError("malformed", f"cannot encode ObserverState: {e}") from None


def encode(msg: object) -> bytes:
    """The payload of ``msg`` (any record of ``messages``)."""
    if isinstance(msg, ObserverState):
        body = [VERSION, Tag.OBSERVER_STATE, msg.run_id, msg.sender, msg.step, _vec(msg.w)]
    elif isinstance(msg, RecordBlock):
        body = [VERSION, Tag.RECORD_BLOCK, msg.run_id, msg.sender, msg.first, _vec(msg.rows),
                [v for kj in msg.lost for v in kj], [] if msg.wait is None else [msg.wait[0], *msg.wait[1]]]
    elif isinstance(msg, LeaderBlock):
        body = [VERSION, Tag.LEADER_BLOCK, msg.run_id, msg.first, _vec(msg.x0), _vec(msg.y0)]
    elif isinstance(msg, Grant):
        body = [VERSION, Tag.GRANT, msg.run_id, msg.upto, msg.first, list(msg.sigma), msg.window,
                *_grant_faults(msg), list(msg.gone)]
    elif isinstance(msg, End):
        body = [VERSION, Tag.END, msg.run_id, msg.ok, msg.step, msg.agent, msg.message]
    elif isinstance(msg, Ready):
        body = [VERSION, Tag.READY, msg.run_id, msg.sender, msg.pid, dict(msg.digest), msg.rejoin]
    elif isinstance(msg, Rejoin):
        body = [VERSION, Tag.REJOIN, msg.run_id, msg.sender, msg.step, _vec(msg.row)]
    elif isinstance(msg, Seen):
        body = [VERSION, Tag.SEEN, msg.run_id, msg.sender, msg.agent]
    elif isinstance(msg, Report):
        body = [VERSION, Tag.REPORT, msg.run_id, msg.sender, msg.last_step, dict(msg.dropped)]
    else:
        raise TypeError(f"not a wire message: {type(msg).__name__}")
    try:
        return _pack(body)
    except (OverflowError, TypeError, ValueError) as e:  # ints >= 2**64 raise OverflowError
        raise ProtocolError("malformed", f"cannot encode {type(msg).__name__}: {e}") from None


# -- decoding ----------------------------------------------------------------------------------


def _bad(detail: str) -> ProtocolError:
    return ProtocolError("malformed", detail)


def _show(v: object) -> str:
    """A value of an untrusted payload, for an error message: repr of a scalar, else its type
    (the repr of an array nested 1000 deep raises RecursionError)."""
    if v is None or type(v) in (bool, int, float):
        return repr(v)
    if type(v) is str:
        return repr(v[:40])
    return type(v).__name__


_SMALL_PAYLOAD = 256
"""Payloads up to this size (an observer state is ~45 bytes) are unpacked with msgpack's default
limits, which derive from the payload's length and cost less than passing ours: in so few
bytes nothing fits that ours would reject and the exact checks of the decoders would not (a long
string, bin or array cannot fit; maps and exts are checked by type and size where a record has them)."""


def _unpack(buf: bytes, tag: int, length: int, run_id: str | None) -> list:
    """The body of a ``tag`` record of ``length`` fields, with version and run id checked."""
    if len(buf) > MAX_PAYLOAD:
        raise _bad(f"payload of {len(buf)} bytes exceeds {MAX_PAYLOAD}")
    try:
        body = msgpack.unpackb(buf) if len(buf) <= _SMALL_PAYLOAD else msgpack.unpackb(buf, **_UNPACK)
    except Exception as e:  # msgpack raises many types (ExtraData, ValueError, FormatError, ...)
        raise _bad(f"not msgpack: {type(e).__name__}") from None
    if type(body) is not list or len(body) < 3:
        raise _bad("not a poscon record")
    if body[0] != VERSION or type(body[0]) is not int:
        raise ProtocolError("version", f"protocol version {_show(body[0])}, expected {VERSION}")
    if body[1] != tag or type(body[1]) is not int:
        raise _bad(f"record type {_show(body[1])}, expected {tag}")
    if len(body) != length:
        raise _bad(f"record of {len(body)} fields, expected {length}")
    if type(body[2]) is not str:
        raise _bad("run id is not a string")
    if run_id is not None and body[2] != run_id:
        raise ProtocolError("foreign_run", f"run {_show(body[2])}, expected {run_id!r}")
    return body


def _int(v: object, what: str, lo: int, hi: int) -> int:
    if type(v) is not int or not lo <= v <= hi:
        raise _bad(f"{what} {_show(v)} is not an int in [{lo}, {hi}]")
    return v


_SMALL = 32
"""Up to this many entries, the finiteness check runs in Python: on a few entries a numpy call
costs more than the loop (bench_follower_step.py measures the hot path)."""


def _all_finite(a: np.ndarray) -> bool:
    if a.size <= _SMALL:
        return all(map(_isfinite, a.tolist()))
    return bool(np.isfinite(a).all())


_ROW_STRUCTS: dict[int, struct.Struct] = {}
"""n -> the ``struct`` of n little-endian float64 (n <= _SMALL): a short bin's floats as a tuple,
for the finiteness check of the hot path, without a numpy call."""


def _row_struct(n: int) -> struct.Struct:
    st = _ROW_STRUCTS.get(n)
    if st is None:
        st = _ROW_STRUCTS[n] = struct.Struct(f"<{n}d")
    return st


def _floats(v: object, what: str, n: int) -> np.ndarray:
    """Exactly n finite float64 from a bin field (read-only view on the payload copy)."""
    if type(v) is not bytes:
        raise _bad(f"{what} is not binary")
    if len(v) != 8 * n:
        raise _bad(f"{what} holds {len(v)} bytes, expected {8 * n} ({n} float64)")
    a = np.frombuffer(v, dtype=_F8)
    if not _all_finite(a):
        raise ProtocolError("non_finite", f"{what} has a non-finite entry")
    return a


def _sender(v: object, sender: int | None, lo: int = 1) -> int:
    fid = _int(v, "sender", lo, 2**31 - 1)
    if sender is not None and fid != sender:
        raise ProtocolError("wrong_sender", f"payload sender {fid} on the key of agent {sender}")
    return fid


def _follower(v: object, sender: int | None, shapes: Shapes) -> int:
    fid = _sender(v, sender)
    if fid not in shapes.followers:
        raise _bad(f"unknown follower {fid}")
    return fid


def decode_observer(buf: bytes, shapes: Shapes, run_id: str | None, sender: int | None) -> tuple[str, int, int, np.ndarray]:
    """(run id, sender, step, w) of an ObserverState, w a read-only (1, n0) row: the one path of
    its checks, and the follower's hot path (one per neighbour and step), which needs no record.
    So the field checks of ``_follower``, ``_int`` and ``_floats`` are written out as one guard
    each; a payload that fails one goes to the helper, which raises with the reason."""
    b = _unpack(buf, Tag.OBSERVER_STATE, 6, run_id)
    fid, step, w = b[3], b[4], b[5]
    if type(fid) is not int or fid not in shapes.followers or (sender is not None and fid != sender):
        _follower(fid, sender, shapes)
    if type(step) is not int or not 0 <= step <= MAX_STEPS:
        _int(step, "step", 0, MAX_STEPS)
    n0 = shapes.n0
    if type(w) is not bytes or len(w) != 8 * n0:
        _floats(w, "w", n0)
    a = np.ndarray((1, n0), _F8, w)  # read-only, on the payload's bytes (as np.frombuffer, in one call)
    if not (all(map(_isfinite, _row_struct(n0).unpack(w))) if n0 <= _SMALL else np.isfinite(a).all()):
        raise ProtocolError("non_finite", "w has a non-finite entry")
    return b[2], fid, step, a


def decode_observer_state(buf: bytes, shapes: Shapes, run_id: str | None = None,
                          sender: int | None = None) -> ObserverState:
    """An ObserverState; ``sender`` (from the key) must match the payload's."""
    rid, fid, step, w = decode_observer(buf, shapes, run_id, sender)
    return ObserverState(run_id=rid, sender=fid, step=step, w=w[0])


def decode_record_block(buf: bytes, shapes: Shapes, run_id: str | None = None,
                        sender: int | None = None) -> RecordBlock:
    """A RecordBlock of 0..MAX_WINDOW rows of exactly ``shapes.row_width(sender)`` entries (0 only
    with a wait), at most MAX_LOST lost links (k, j) of steps up to its last row, and what its
    follower waits for, if it says."""
    b = _unpack(buf, Tag.RECORD_BLOCK, 8, run_id)
    fid = _follower(b[3], sender, shapes)
    first = _int(b[4], "first", 0, MAX_STEPS)
    width = shapes.row_width(fid)
    if type(b[5]) is not bytes:
        raise _bad("rows are not binary")
    S, rem = divmod(len(b[5]), 8 * width)
    if rem or not 0 <= S <= MAX_WINDOW:
        raise _bad(f"rows hold {len(b[5])} bytes: not 0..{MAX_WINDOW} rows of {width} float64")
    rows = _floats(b[5], "rows", S * width).reshape(S, width)
    flat = b[6]
    if type(flat) is not list or len(flat) % 2 or len(flat) > 2 * MAX_LOST:
        raise _bad(f"lost is not a flat list of at most {MAX_LOST} (step, sender) pairs")
    last = first + S - 1
    lost = tuple((_int(flat[n], "lost step", 0, last), _int(flat[n + 1], "lost sender", 0, 2**31 - 1))
                 for n in range(0, len(flat), 2))
    w = b[7]
    if type(w) is not list or len(w) > MAX_LOST + 1:
        raise _bad("wait is not a list [step, senders...]")
    wait = None
    if w:
        wait = (_int(w[0], "wait step", 0, MAX_STEPS), tuple(_int(j, "wait sender", 0, 2**31 - 1) for j in w[1:]))
    if S == 0 and wait is None:
        raise _bad("a record block without rows says what its follower waits for")
    return RecordBlock(run_id=b[2], sender=fid, first=first, rows=rows, lost=lost, wait=wait)


def decode_leader_block(buf: bytes, shapes: Shapes, run_id: str | None = None) -> LeaderBlock:
    b = _unpack(buf, Tag.LEADER_BLOCK, 6, run_id)
    first = _int(b[3], "first", 0, MAX_STEPS)
    if type(b[4]) is not bytes or type(b[5]) is not bytes:
        raise _bad("x0 / y0 are not binary")
    S, rem = divmod(len(b[4]), 8 * shapes.n0)
    if rem or not 1 <= S <= MAX_WINDOW:
        raise _bad(f"x0 holds {len(b[4])} bytes: not 1..{MAX_WINDOW} steps of {shapes.n0} float64")
    x0 = _floats(b[4], "x0", S * shapes.n0).reshape(S, shapes.n0)
    y0 = _floats(b[5], "y0", S * shapes.q).reshape(S, shapes.q)
    return LeaderBlock(run_id=b[2], first=first, x0=x0, y0=y0)


def _entries(v: object, what: str, n: int) -> list:
    """A Grant's list of per-step entries: empty, or one per step of sigma."""
    if type(v) is not list or (v and len(v) != n):
        raise _bad(f"{what} is not a list of one entry per step of sigma")
    return v


def _mask_of(b: object, what: str) -> int:
    if type(b) is not bytes or (b and b[-1] == 0):
        raise _bad(f"{what}: a mask is not minimal little-endian binary")
    return int.from_bytes(b, "little")


def _grant_masks(b: list, first: int, sigma: tuple[int, ...], links: tuple[int, ...] | None
                 ) -> tuple[tuple[int, ...], tuple[tuple[int, tuple[int, ...]], ...]]:
    """(drops, delays) of a Grant body (module docstring)."""
    n = len(sigma)
    drops = tuple(_mask_of(m, "drops") for m in _entries(b[7], "drops", n))
    delays = []
    for s, pair in enumerate(_entries(b[8], "delays", n)):
        if type(pair) is not list or len(pair) != 2 or type(pair[1]) is not bytes:
            raise _bad("delays: an entry is not [mask, d bytes]")
        m, ds = _mask_of(pair[0], "delays"), tuple(pair[1])
        k = first + s
        if m.bit_count() != len(ds):
            raise _bad(f"delays: {m.bit_count()} links delayed at step {k} with {len(ds)} delays")
        if ds and not 1 <= min(ds) <= max(ds) <= min(k, MAX_DELAY):
            raise _bad(f"delays: a delay at step {k} outside 1..min(k, MAX_DELAY = {MAX_DELAY})")
        if drops and m & drops[s]:
            raise _bad(f"delays: a link both dropped and delayed at step {k}")
        delays.append((m, ds))
    if links is not None:
        for s, p in enumerate(sigma):
            if (drops and drops[s] >> links[p]) or (delays and delays[s][0] >> links[p]):
                raise _bad(f"a link mask of step {first + s} has a bit beyond the {links[p]} links of graph {p}")
    return drops, tuple(delays)


def decode_grant(buf: bytes, run_id: str | None = None, n_graphs: int | None = None,
                 links: tuple[int, ...] | None = None) -> Grant:
    """A Grant; ``links`` (each graph's number of links, ``fault_realization.graph_link_rows``)
    bounds its link masks and, when given, the number of graphs."""
    b = _unpack(buf, Tag.GRANT, 10, run_id)
    upto = _int(b[3], "upto", 0, MAX_STEPS)
    first = _int(b[4], "first", 0, MAX_STEPS)
    if type(b[5]) is not list or len(b[5]) > MAX_WINDOW + 1:
        raise _bad("sigma is not a list of at most MAX_WINDOW + 1 graph indices")
    if links is not None:
        n_graphs = len(links)
    hi = (n_graphs - 1) if n_graphs is not None else 2**31 - 1
    sigma = tuple(_int(p, "sigma entry", 0, hi) for p in b[5])
    window = _int(b[6], "window", 1, MAX_WINDOW)
    if first + len(sigma) - 1 > upto:
        raise _bad(f"sigma runs to step {first + len(sigma) - 1}, beyond upto {upto}")
    drops, delays = _grant_masks(b, first, sigma, links)
    if type(b[9]) is not list:
        raise _bad("gone is not a list")
    gone = tuple(_int(i, "gone follower", 1, 2**31 - 1) for i in b[9])
    return Grant(run_id=b[2], upto=upto, first=first, sigma=sigma, window=window, drops=drops, delays=delays,
                 gone=gone)


def decode_end(buf: bytes, run_id: str | None = None) -> End:
    b = _unpack(buf, Tag.END, 7, run_id)
    if type(b[3]) is not bool:
        raise _bad("ok is not a boolean")
    step = _int(b[4], "step", -1, MAX_STEPS)
    if b[5] is not None and type(b[5]) is not str:
        raise _bad("agent is not a string")
    if type(b[6]) is not str:
        raise _bad("message is not a string")
    return End(run_id=b[2], ok=b[3], step=step, agent=b[5], message=b[6])


def decode_ready(buf: bytes, run_id: str | None = None, sender: int | None = None) -> Ready:
    b = _unpack(buf, Tag.READY, 7, run_id)
    fid = _sender(b[3], sender, 0)
    if type(b[5]) is not dict or len(b[5]) > MAX_REASONS:
        raise _bad(f"digest is not a map of at most {MAX_REASONS} items")
    for k, v in b[5].items():
        if type(k) is not str or len(k) > 32 or type(v) is not str or len(v) > 128:
            raise _bad("digest has a bad item")
    if type(b[6]) is not bool:
        raise _bad("rejoin is not a boolean")
    return Ready(run_id=b[2], sender=fid, pid=_int(b[4], "pid", 0, 2**31 - 1),
                 digest=tuple(sorted(b[5].items())), rejoin=b[6])


def decode_seen(buf: bytes, run_id: str | None = None, sender: int | None = None) -> Seen:
    """A Seen of agent ``sender`` (the id in its key; 0 is the leader) about follower ``agent``."""
    b = _unpack(buf, Tag.SEEN, 5, run_id)
    who = _sender(b[3], sender, 0)
    return Seen(run_id=b[2], sender=who, agent=_int(b[4], "agent", 1, 2**31 - 1))


def decode_rejoin(buf: bytes, shapes: Shapes, run_id: str | None = None, sender: int | None = None) -> Rejoin:
    """A Rejoin for follower ``sender`` (the id in its key): the resume step and one record row."""
    b = _unpack(buf, Tag.REJOIN, 6, run_id)
    fid = _follower(b[3], sender, shapes)
    step = _int(b[4], "step", 1, MAX_STEPS)
    row = _floats(b[5], "row", shapes.row_width(fid))
    return Rejoin(run_id=b[2], sender=fid, step=step, row=row)


def decode_report(buf: bytes, run_id: str | None = None, sender: int | None = None) -> Report:
    b = _unpack(buf, Tag.REPORT, 6, run_id)
    fid = _sender(b[3], sender, 0)
    last = _int(b[4], "last_step", -1, MAX_STEPS)
    if type(b[5]) is not dict or len(b[5]) > MAX_REASONS:
        raise _bad(f"dropped is not a map of at most {MAX_REASONS} reasons")
    dropped = {}
    for k, v in b[5].items():
        if type(k) is not str or len(k) > 32:
            raise _bad("dropped has a bad reason key")
        dropped[k] = _int(v, f"dropped[{k}]", 0, 2**62)
    return Report(run_id=b[2], sender=fid, last_step=last, dropped=dropped)


def decode_or_drop(drops: Drops, decode: Callable[..., _M], payload: bytes, *args: Any) -> _M | None:
    """``decode(payload, *args)``, or None after counting the ``ProtocolError``'s reason in
    ``drops``: what every subscriber does with a payload that does not belong."""
    try:
        return decode(payload, *args)
    except ProtocolError as e:
        drops.add(e.reason)
        return None
