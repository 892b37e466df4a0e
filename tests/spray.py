"""Garbage sprayer for a running, unsecured run (issue 12: "resource exhaustion by garbage").

    python -m tests.spray --run-id R --connect tcp/127.0.0.1:PORT [--scenario S] [--steps T] [-n N]

A Zenoh session of its own joins the run's mesh (peer mode: gossip links it to every process),
waits for the liveliness token of every process of the run, and puts N messages spread over
every key of the run (``targets``; built only by ``poscon.shared.wire.keys``): each kind of
``KINDS`` on each key it applies to, in turn. Payloads start from real encodings
(``codec.encode`` of ``messages`` records) and are then broken: random bytes, truncated msgpack,
huge fields and arrays (under and over the codec's size limit), NaN/inf vectors, wrong lengths,
other run ids, other protocol versions, ints of 64 bits and more, wrong types, deep nesting,
wrong senders, steps far in the past or future, another record type on the key, Grants, Ends
and Reports whose fields break the decoder's rules, and replays of an earlier run's messages
(``Capture``). No default kind is a well-formed state of the current run that a step could
use: impersonation is a separate case (``FORGED``, only on request).

Every message carries its ``Expect``: what each listener of its key (``listeners``: the
processes that subscribe to it in a run without delays) must count, under which reason of
``messages.DROP_REASONS``, how many times (a block is counted once per step it holds). ``Tally``
sums what was sent into the counts ``summary.json`` must show (``Tally.expected``); what a
listener is expected not to count is tallied apart (``Tally.uncounted``).

Kinds in ``KNOWN`` are garbage that the runtime lets through uncounted today (their ``Expect``
says what it should count); ``FORGED`` forges valid states. Neither is sprayed by default.
Steps "far in the past" (0..9) are dropped as such only once every process is past step 265
(sigma of older steps is forgotten): start the spray after the clock reports progress 300.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Mapping

import msgpack
import numpy as np

from poscon.shared.model.graphs import out_neighbours, possible_neighbours
from poscon.shared.model.scenario import Scenario, agent_name
from poscon.shared.record.rows import Shapes
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import (MAX_STEPS, MAX_WINDOW, VERSION, End, Grant, LeaderBlock, ObserverState,
                                         Ready, RecordBlock, Rejoin, Report, Seen)

Expect = Mapping[str, tuple[str | None, int]]
"""listener role ("clock", "leader", "follower") -> (reason it counts, or None: none; times)."""

HUGE = 900_000
"""Bytes of a huge field: under the codec's MAX_PAYLOAD (1 MiB)."""
OVER_CODEC = codec.MAX_PAYLOAD + 100_000
OVER_ZENOH = 3_000_000
"""Over poscon's Zenoh cap (``zenoh_bus.MAX_MESSAGE_SIZE``, 2 MiB), which Zenoh 1.10.2 does not
enforce reliably: such payloads reach the decoder (then "malformed") or are lost in Zenoh."""
STRANGER = 99
"""An agent id of no agent (keys ready/99, report/99 reach the clock's wildcards)."""
PAST_STEPS = range(0, 10)


def every(reason: str | None, times: int = 1) -> dict[str, tuple[str | None, int]]:
    return {role: (reason, times) for role in ("clock", "leader", "follower")}


@dataclass(frozen=True)
class Target:
    """One key of the run and who listens to it."""

    kind: str
    """obs, leader, record, grant, end, ready, seen, report, rejoin."""
    key: str
    agent: int | None = None
    graph: int | None = None
    listeners: tuple[str, ...] = ()
    """summary.json names ("clock", "leader", "follower i") of the processes subscribed to it."""


def role(listener: str) -> str:
    return listener.split()[0]


def targets(sc: Scenario, run_id: str) -> tuple[Target, ...]:
    """Every key of the run (obs/I/P of every follower and graph, leader, record/I, ctl/grant,
    ctl/end, ready/I, seen/I and report/I of every agent and of STRANGER, ctl/rejoin/I), with its
    listeners."""
    fol = [agent_name(i) for i in sc.ids]
    agents = (agent_name(keys.LEADER_ID), *fol)
    out = [Target("obs", keys.observer(run_id, j, p), j, p, tuple(agent_name(i) for i in sorted(out_neighbours(g, j))))
           for j in sc.ids for p, g in enumerate(sc.graphs)]
    hear = tuple(agent_name(i) for i in sc.ids if keys.LEADER_ID in possible_neighbours(sc, i))
    out.append(Target("leader", keys.leader(run_id), listeners=("clock", *hear)))
    out += [Target("record", keys.record(run_id, i), i, listeners=("clock",)) for i in sc.ids]
    out += [Target("grant", keys.grant(run_id), listeners=agents), Target("end", keys.end(run_id), listeners=agents)]
    for kind, make in (("ready", keys.ready), ("seen", keys.seen), ("report", keys.report)):
        out += [Target(kind, make(run_id, a), a, listeners=("clock",)) for a in (keys.LEADER_ID, *sc.ids, STRANGER)]
    # a follower listens to its ctl/rejoin/I only when restarted with --rejoin: no listener here
    out += [Target("rejoin", keys.rejoin(run_id, i), i) for i in sc.ids]
    return tuple(out)


@dataclass
class Context:
    """What the kinds build from: the run's scenario, id and length, a seeded generator, and
    the earlier run's captured payloads (``Capture.got``) for replays."""

    sc: Scenario
    run_id: str
    T: int
    rng: random.Random
    replays: Mapping[tuple[str, int | None, int | None], list[bytes]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.shapes = Shapes.of(self.sc)
        self.other_run = ("x" + self.run_id)[:64] if self.run_id[0] != "x" else ("y" + self.run_id)[:64]


def real(ctx: Context, t: Target, run_id: str | None = None, step: int = 5, rows: int = 2,
         sender: int | None = None) -> bytes:
    """A well-formed message of ``t``'s kind (finite values, exact lengths), of ``run_id``."""
    rid, sh = run_id or ctx.run_id, ctx.shapes
    who = t.agent if sender is None else sender
    if t.kind == "obs":
        msg: object = ObserverState(run_id=rid, sender=who, step=step, w=np.linspace(0.1, 0.3, sh.n0))
    elif t.kind == "leader":
        msg = LeaderBlock(run_id=rid, first=step, x0=np.full((rows, sh.n0), 0.5), y0=np.full((rows, sh.q), 0.5))
    elif t.kind == "record":
        width = sh.row_width(who) if who in sh.followers else sh.row_width(t.agent)
        msg = RecordBlock(run_id=rid, sender=who, first=step, rows=np.full((rows, width), 0.5))
    elif t.kind == "grant":
        msg = Grant(run_id=rid, upto=step + 1, first=step, sigma=(0, 0), window=2)
    elif t.kind == "end":
        msg = End(run_id=rid, ok=True, step=step, agent=None, message="done")
    elif t.kind == "ready":
        msg = Ready(run_id=rid, sender=who, pid=4242)
    elif t.kind == "seen":
        msg = Seen(run_id=rid, sender=who, agent=ctx.sc.ids[0])
    elif t.kind == "rejoin":
        msg = Rejoin(run_id=rid, sender=who, step=step, row=np.full(sh.row_width(t.agent), 0.5))
    else:
        msg = Report(run_id=rid, sender=who, last_step=step, dropped={"malformed": 1})
    return codec.encode(msg)


def body(payload: bytes) -> list:
    return msgpack.unpackb(payload, raw=False, strict_map_key=False)


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _fields(b: list, types: tuple[type, ...]) -> list[int]:
    """Indices >= 3 (after version, tag, run id) of the fields of exactly these types."""
    return [i for i in range(3, len(b)) if type(b[i]) in types]


# -- the kinds: (ctx, target) -> (payload, Expect), or None where a kind does not apply ----------

Made = tuple[bytes, Expect] | None


def k_random(ctx: Context, t: Target) -> Made:
    while True:  # bytes that are not msgpack at all (random ones rarely are)
        b = ctx.rng.randbytes(ctx.rng.randint(1, 300))
        try:
            msgpack.unpackb(b)
        except Exception:  # noqa: BLE001 -- any failure is what we want
            return b, every("malformed")


def k_empty(ctx: Context, t: Target) -> Made:
    return b"", every("malformed")


def k_truncated(ctx: Context, t: Target) -> Made:
    p = real(ctx, t)
    return p[: ctx.rng.randint(1, len(p) - 1)], every("malformed")


def k_huge_field(ctx: Context, t: Target) -> Made:
    b = body(real(ctx, t))
    b[-1] = bytes(HUGE)
    return pack(b), every("malformed")


def k_huge_array(ctx: Context, t: Target) -> Made:
    b = body(real(ctx, t))
    b[-1] = [bytes(800)] * (codec.MAX_ITEMS - 1)  # within msgpack's limits, not a field of any record
    return pack(b), every("malformed")


def k_over_codec(ctx: Context, t: Target) -> Made:
    return pack([VERSION, 0, ctx.run_id, bytes(OVER_CODEC)]), every("malformed")


def k_over_zenoh(ctx: Context, t: Target) -> Made:
    return pack([VERSION, 0, ctx.run_id, bytes(OVER_ZENOH)]), every(None)  # at most "malformed": lower bound


def _vectors(ctx: Context, t: Target, change: Callable[[np.ndarray], np.ndarray], reason: str) -> Made:
    if t.kind not in ("obs", "leader", "record") or t.agent == STRANGER:
        return None
    b = body(real(ctx, t))
    i = ctx.rng.choice(_fields(b, (bytes,)))
    b[i] = change(np.frombuffer(b[i], dtype="<f8").copy()).astype("<f8").tobytes()
    return pack(b), every(reason)


def k_non_finite(ctx: Context, t: Target) -> Made:
    def poison(a: np.ndarray) -> np.ndarray:
        a[ctx.rng.randrange(a.size)] = ctx.rng.choice([np.nan, np.inf, -np.inf])
        return a
    return _vectors(ctx, t, poison, "non_finite")


def k_wrong_length(ctx: Context, t: Target) -> Made:
    # one entry more or fewer: never a whole number of rows of a block (rows hold >= 2 entries)
    return _vectors(ctx, t, lambda a: np.append(a, 1.0) if ctx.rng.random() < 0.5 or a.size < 2 else a[:-1],
                    "malformed")


def k_other_run(ctx: Context, t: Target) -> Made:
    return real(ctx, t, run_id=ctx.other_run), every("foreign_run")


def k_replay(ctx: Context, t: Target) -> Made:
    got = ctx.replays.get((t.kind, t.agent, t.graph))
    return (ctx.rng.choice(got), every("foreign_run")) if got else None


def k_version(ctx: Context, t: Target) -> Made:
    b = body(real(ctx, t))
    b[0] = ctx.rng.choice([VERSION + 1, VERSION - 1, 0, -1, 2**64 - 1, float(VERSION), str(VERSION), None])
    return pack(b), every("version")


def k_bigint(ctx: Context, t: Target) -> Made:
    b = body(real(ctx, t))
    b[ctx.rng.choice(_fields(b, (int,)))] = ctx.rng.choice([2**64 - 1, 2**63, -2**63, 2**32])
    return pack(b), every("malformed")


def k_wrong_type(ctx: Context, t: Target) -> Made:
    b = body(real(ctx, t))
    i = ctx.rng.randrange(2, len(b))
    # a list becomes an int, not another list: [1, 2] is a valid RecordBlock.lost
    b[i] = (ctx.rng.choice(["7", 1.5]) if type(b[i]) is int else 7 if type(b[i]) is list
            else ctx.rng.choice([7, [1, 2]]))
    shape = ctx.rng.random()
    out = {"v": b} if shape < 0.1 else b[:2] if shape < 0.2 else b
    return pack(out), every("malformed")


def k_deep(ctx: Context, t: Target) -> Made:
    if ctx.rng.random() < 0.5:
        return b"\x91" * ctx.rng.choice([200, 1025, 5000]) + b"\xc0", every("malformed")
    b = body(real(ctx, t))
    nest: object = None
    for _ in range(ctx.rng.choice([50, 200, 500])):  # msgpack packs at most 511 levels
        nest = [nest]
    b[ctx.rng.randrange(3, len(b))] = nest
    return pack(b), every("malformed")


def _steps(ctx: Context, t: Target, step: int, rows: int, clock: str) -> Made:
    if t.kind == "obs":
        return real(ctx, t, step=step), every("wrong_step")
    if t.kind == "record" and t.agent != STRANGER:
        return real(ctx, t, step=step, rows=rows), every(clock, rows)
    return None


def k_far_future(ctx: Context, t: Target) -> Made:
    # w(T) is never sent; a block of step T would be a record the clock awaits: T + 1 and on
    rows = ctx.rng.randint(1, 4)
    low = ctx.T if t.kind == "obs" else ctx.T + 1
    return _steps(ctx, t, ctx.rng.choice([low, low + 1, MAX_STEPS - rows + 1]), rows, "wrong_step")


def k_far_past(ctx: Context, t: Target) -> Made:
    rows = ctx.rng.randint(1, 4)
    return _steps(ctx, t, ctx.rng.choice(PAST_STEPS[: len(PAST_STEPS) - rows + 1]), rows, "duplicate")


def k_wrong_sender(ctx: Context, t: Target) -> Made:
    if t.kind not in ("obs", "record", "ready", "seen", "report"):
        return None
    other = [i for i in ctx.sc.ids if i != t.agent] + [STRANGER + 1]
    return real(ctx, t, sender=ctx.rng.choice(other)), every("wrong_sender")


def k_wrong_record_type(ctx: Context, t: Target) -> Made:
    """A message of the current run of another kind than the key's (its tag differs)."""
    kinds = ("obs", "leader", "record", "grant", "end", "ready", "seen", "report", "rejoin")
    kind = ctx.rng.choice([k for k in kinds if k != t.kind])
    return real(ctx, Target(kind, t.key, agent=ctx.sc.ids[-1])), every("malformed")


def _grant_body(ctx: Context) -> list:
    """A valid Grant of the current run (link 0 of graph 0 dropped at step 10), as a body."""
    return body(codec.encode(Grant(run_id=ctx.run_id, upto=12, first=10, sigma=(0, 0), window=4,
                                   drops=(1, 0), delays=((0, b""), (0, b"")))))


def k_bad_grant(ctx: Context, t: Target) -> Made:
    """A Grant of the current run that breaks one of the decoder's rules."""
    if t.kind != "grant":
        return None
    b = _grant_body(ctx)
    n_graphs = len(ctx.sc.graphs)
    bad = ctx.rng.choice([
        lambda: b.__setitem__(5, [n_graphs, 0]),                   # a graph that does not exist
        lambda: b.__setitem__(6, ctx.rng.choice([0, MAX_WINDOW + 1])),  # window out of range
        lambda: b.__setitem__(3, 9),                               # sigma beyond upto
        lambda: b.__setitem__(5, [0] * (MAX_WINDOW + 2)),          # too many steps
        lambda: b.__setitem__(7, [b"\x00", b""]),                  # a mask with a trailing zero byte
        lambda: b.__setitem__(7, [b"\xff" * 64, b""]),              # links beyond the graph's links
        lambda: b.__setitem__(8, [[b"\x02", bytes([0])], [b"", b""]]),  # delay 0 (and on a dropped link)
        lambda: b.__setitem__(8, [[b"\x02", b""], [b"", b""]]),    # a delayed link without its delay
        lambda: b.__setitem__(7, [b"\x01"]),                       # one mask for two steps
    ])
    bad()
    return pack(b), every("malformed")


def k_bad_end(ctx: Context, t: Target) -> Made:
    if t.kind != "end":
        return None
    b = body(real(ctx, t))
    i, v = ctx.rng.choice([(3, 1), (4, -2), (5, 5), (6, None), (6, "x" * (codec.MAX_STR + 1))])
    b[i] = v
    return pack(b), every("malformed")


def k_bad_report(ctx: Context, t: Target) -> Made:
    if t.kind != "report":
        return None
    b = body(real(ctx, t))
    b[5] = ctx.rng.choice([{1: 2}, {"x" * 40: 1}, {"malformed": -1}, {"malformed": 2**63},
                           {f"r{i}": 1 for i in range(codec.MAX_REASONS + 1)}])
    return pack(b), every("malformed")


# -- known gaps (uncounted today; Expect = what should be counted) and forgeries ---------------


def k_leader_far_step(ctx: Context, t: Target) -> Made:
    """W1: a LeaderBlock of steps long past or beyond T: the clock counts each step, the followers
    that hear the leader let the past ones go uncounted (``follower._on_leader``)."""
    if t.kind != "leader":
        return None
    rows = ctx.rng.randint(1, 4)
    past = ctx.rng.random() < 0.5
    step = ctx.rng.choice(PAST_STEPS[: len(PAST_STEPS) - rows + 1]) if past else ctx.rng.choice(
        [ctx.T + 1, MAX_STEPS - rows + 1])
    return real(ctx, t, step=step, rows=rows), {"clock": ("duplicate" if past else "wrong_step", rows),
                                                "follower": ("wrong_step", 1)}


def k_stranger(ctx: Context, t: Target) -> Made:
    """W2: a well-formed Ready or Report of an agent that is not in the run, on its own key:
    the clock ignores it uncounted (``clock._on_ready``, ``_on_report``)."""
    if t.kind not in ("ready", "report") or t.agent != STRANGER:
        return None
    return real(ctx, t), every("wrong_sender")


def k_stale_grant(ctx: Context, t: Target) -> Made:
    """W3: a Grant of the current run for steps long complete (a replay of its first grant):
    every agent files it uncounted, and it counts as word from the clock (``base._on_grant``)."""
    if t.kind != "grant":
        return None
    return codec.encode(Grant(run_id=ctx.run_id, upto=1, first=0, sigma=(0, 0), window=MAX_WINDOW)), every("wrong_step")


def k_record_lost(ctx: Context, t: Target) -> Made:
    """W4: a RecordBlock of steps long complete (or beyond every grant) that names lost links:
    the clock counts its rows, yet files the losses first (``clock._on_record``): phantom drops
    in the run's fault record (trajectory.npz gets fault arrays), kept for ever for steps that
    never come."""
    if t.kind != "record":
        return None
    rows = ctx.rng.randint(1, 4)
    past = ctx.rng.random() < 0.5
    first = ctx.rng.choice(PAST_STEPS[: len(PAST_STEPS) - rows + 1]) if past else MAX_STEPS - rows + 1
    msg = RecordBlock(run_id=ctx.run_id, sender=t.agent, first=first, rows=np.full((rows, ctx.shapes.row_width(t.agent)), 0.5),
                      lost=tuple((first + r, j) for r in range(rows) for j in (keys.LEADER_ID, 2**31 - 1)))
    return codec.encode(msg), every("duplicate" if past else "wrong_step", rows)


def k_deep_repr(ctx: Context, t: Target) -> Made:
    """W5: a record whose first int field is an array nested 1000 deep (1 kB; msgpack unpacks up
    to 1024 levels): the decoder's error message takes its repr, which raises RecursionError, no
    ProtocolError: the callback fails and with it the process's run."""
    b = body(real(ctx, t))
    i = _fields(b, (int,))[0]
    head, tail = b[:i], b[i + 1:]
    return (bytes([0x90 | len(b)]) + b"".join(pack(v) for v in head)  # a fixarray: < 16 fields
            + b"\x91" * 1000 + b"\xc0" + b"".join(pack(v) for v in tail)), every("malformed")


def k_forged_ready(ctx: Context, t: Target) -> Made:
    """F2: a Ready of a real agent of the current run, with no digest, after the roll call: the
    clock aborts the running run ("refused at the roll call")."""
    if t.kind != "ready" or t.agent == STRANGER:
        return None
    return real(ctx, t), every("digest")


def k_forged_leader(ctx: Context, t: Target) -> Made:
    """F1: x0 = 1e3 for the last steps of the run, long before the leader sends them (beyond the
    grant window: the followers count it; they used to store and use it)."""
    if t.kind != "leader":
        return None
    x0 = np.full((8, ctx.shapes.n0), 1e3)
    msg = LeaderBlock(run_id=ctx.run_id, first=ctx.T - 8, x0=x0, y0=np.full((8, ctx.shapes.q), 1e3))
    return codec.encode(msg), {"clock": ("wrong_step", 8), "follower": ("wrong_step", 1)}


KINDS: dict[str, Callable[[Context, Target], Made]] = {
    "random": k_random, "empty": k_empty, "truncated": k_truncated, "huge_field": k_huge_field,
    "huge_array": k_huge_array, "over_codec": k_over_codec, "over_zenoh": k_over_zenoh,
    "non_finite": k_non_finite, "wrong_length": k_wrong_length, "other_run": k_other_run,
    "replay": k_replay, "version": k_version, "bigint": k_bigint, "wrong_type": k_wrong_type,
    "deep": k_deep, "far_future": k_far_future, "far_past": k_far_past, "wrong_sender": k_wrong_sender,
    "wrong_record_type": k_wrong_record_type, "bad_grant": k_bad_grant, "bad_end": k_bad_end,
    "bad_report": k_bad_report,
}
KNOWN: dict[str, Callable[[Context, Target], Made]] = {
    "leader_far_step": k_leader_far_step, "stranger": k_stranger, "stale_grant": k_stale_grant,
    "record_lost": k_record_lost, "deep_repr": k_deep_repr}
FORGED: dict[str, Callable[[Context, Target], Made]] = {"forged_leader": k_forged_leader, "forged_ready": k_forged_ready}
ALL_KINDS = {**KINDS, **KNOWN, **FORGED}
SHARE = {"huge_field": 1000, "huge_array": 1000, "over_codec": 2000, "over_zenoh": 4000, "forged_leader": None,
         "forged_ready": None}
"""Kinds sent at most once per this many messages (big payloads cost every listener a copy);
None: once per spray."""


def messages(ctx: Context, tg: tuple[Target, ...], n: int, kinds: tuple[str, ...]) -> Iterator[tuple[Target, str, bytes, Expect]]:
    """n messages: each kind on each key it applies to, in turn (big kinds rationed: ``SHARE``)."""
    made: Counter[str] = Counter()
    quota = {k: (1 if s is None else max(1, n // s)) for k, s in SHARE.items()}
    i = sent = idle = 0
    while sent < n:
        kind, t = kinds[i % len(kinds)], tg[(i // len(kinds)) % len(tg)]
        i += 1
        got = None if made[kind] >= quota.get(kind, n) else ALL_KINDS[kind](ctx, t)
        if got is None:
            idle += 1
            if idle > len(kinds) * len(tg):
                raise ValueError(f"no kind of {kinds} applies any more (quotas spent)")
            continue
        idle = 0
        made[kind] += 1
        sent += 1
        yield t, kind, got[0], got[1]


@dataclass
class Tally:
    """What a spray sent, per (kind, key), and what each listener must count or leave."""

    sent: Counter = field(default_factory=Counter)
    expected: dict[str, Counter] = field(default_factory=lambda: defaultdict(Counter))
    uncounted: dict[str, Counter] = field(default_factory=lambda: defaultdict(Counter))
    seconds: float = 0.0

    def add(self, t: Target, kind: str, expect: Expect) -> None:
        self.sent[(kind, t.key)] += 1
        for who in t.listeners:
            reason, times = expect[role(who)]
            if reason is None:
                self.uncounted[who][kind] += 1
            else:
                self.expected[who][reason] += times

    def by_kind(self) -> dict[str, int]:
        out: Counter = Counter()
        for (kind, _), v in self.sent.items():
            out[kind] += v
        return dict(out)

    def to_json(self) -> dict:
        return {"sent": sum(self.sent.values()), "by_kind": self.by_kind(), "seconds": self.seconds,
                "by_key": {f"{k} {key}": v for (k, key), v in sorted(self.sent.items())},
                "expected": {w: dict(c) for w, c in self.expected.items()},
                "uncounted": {w: dict(c) for w, c in self.uncounted.items()}}


def wait_present(bus, sc: Scenario, run_id: str, timeout: float) -> None:
    """Until the tokens of the clock and of every agent are seen (then their subscribers are
    known on our links: each declares them before its token)."""
    want = {None, keys.LEADER_ID, *sc.ids}
    seen: set = set()
    done = threading.Event()

    def on_alive(key: str, alive: bool) -> None:
        if alive:
            seen.add(keys.parse_alive(run_id, key))
            if want <= seen:
                done.set()

    bus.watch(keys.alive_sub(run_id), on_alive)
    if not done.wait(timeout):
        raise TimeoutError(f"run {run_id}: tokens of {sorted(map(str, want - seen))} not seen in {timeout:g} s")


def spray(bus, ctx: Context, n: int, kinds: tuple[str, ...] = tuple(KINDS), rate: float | None = None) -> Tally:
    """Put n messages of ``kinds`` on the run's keys through ``bus`` (its publishers block on
    congestion, so nothing is discarded on our side); ``rate``: messages per second, or as fast
    as they go."""
    tg = targets(ctx.sc, ctx.run_id)
    pubs = {t.key: bus.publisher(t.key) for t in tg}
    tally = Tally()
    t0 = time.monotonic()
    for m, (t, kind, payload, expect) in enumerate(messages(ctx, tg, n, kinds)):
        pubs[t.key].put(payload)
        tally.add(t, kind, expect)
        if rate is not None and m % 100 == 99:
            time.sleep(max(0.0, t0 + (m + 1) / rate - time.monotonic()))
    tally.seconds = time.monotonic() - t0
    return tally


class Capture:
    """Subscribes to every key of a run and keeps up to ``limit`` payloads per key."""

    def __init__(self, bus, sc: Scenario, run_id: str, limit: int = 50) -> None:
        self.got: dict[tuple[str, int | None, int | None], list[bytes]] = defaultdict(list)
        self._lock = threading.Lock()
        for t in targets(sc, run_id):
            bus.subscribe(t.key, self._keep((t.kind, t.agent, t.graph), limit))

    def _keep(self, where: tuple, limit: int) -> Callable[[bytes], None]:
        def cb(payload: bytes) -> None:
            with self._lock:
                if len(self.got[where]) < limit:
                    self.got[where].append(payload)
        return cb

    def snapshot(self) -> dict:
        with self._lock:
            return {k: list(v) for k, v in self.got.items() if v}


# -- the processes of a run started by ``poscon run`` (found by their command lines) ------------


def run_pids(run_id: str) -> dict[str, int]:
    """summary.json name ("clock", "leader", "follower i") -> PID of the run's live processes."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if run_id in argv and len(argv) > 3 and argv[3] in ("clock", "leader", "follower"):
            out[argv[3] + (f" {argv[argv.index('--id') + 1]}" if "--id" in argv else "")] = int(d.name)
    return out


def clock_endpoint(run_id: str, timeout: float) -> str:
    """The endpoint the run's clock listens on (its ``--listen``, chosen by the launcher)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pid = run_pids(run_id).get("clock")
        if pid is not None:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
            if "--listen" in argv:
                return argv[argv.index("--listen") + 1]
        time.sleep(0.05)  # polling the OS process table for the clock to appear
    raise TimeoutError(f"no clock process of run {run_id} within {timeout:g} s")


def memory_kb(pid: int) -> dict[str, int]:
    """VmRSS, VmHWM (peak), RssAnon and RssShmem of a process, kB, and its number of threads."""
    with open(f"/proc/{pid}/status") as f:
        return {k: int(v.split()[0]) for k, v in (line.split(":", 1) for line in f) if k in ("VmRSS", "VmHWM", "RssAnon", "RssShmem", "Threads")}


class Progress:
    """The run's progress as its grants show it: ``first`` of the latest = last complete step + 1."""

    def __init__(self, bus, sc: Scenario, run_id: str) -> None:
        from poscon.agents.links import link_counts
        from poscon.shared.errors import ProtocolError

        self.first = -1
        self._cv = threading.Condition()
        links = link_counts(sc.graphs)

        def on_grant(payload: bytes) -> None:
            try:
                g = codec.decode_grant(payload, run_id, len(links), links)
            except (ProtocolError, RecursionError):  # our own garbage comes back to us (W5: RecursionError)
                return
            with self._cv:
                self.first = max(self.first, g.first)
                self._cv.notify_all()

        bus.subscribe(keys.grant(run_id), on_grant)

    def wait(self, step: int, timeout: float) -> int:
        with self._cv:
            if not self._cv.wait_for(lambda: self.first >= step, timeout):
                raise TimeoutError(f"the run did not reach step {step} in {timeout:g} s (at {self.first})")
            return self.first


def main(argv: list[str] | None = None) -> int:
    from poscon.shared.model.load import load_scenario
    from poscon.shared.transport.options import RuntimeOptions
    from poscon.shared.transport.zenoh_bus import open_bus

    p = argparse.ArgumentParser(prog="python -m tests.spray", description=__doc__.split("\n\n")[0])
    p.add_argument("--run-id", required=True)
    p.add_argument("--connect", required=True, help="an endpoint of the run (e.g. the clock's)")
    p.add_argument("--scenario", default="paper-repaired")
    p.add_argument("--steps", type=int, required=True, help="the run's T")
    p.add_argument("-n", type=int, default=100_000)
    p.add_argument("--rate", type=float, default=None, help="messages per second (default: as fast as they go)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--kinds", nargs="+", default=list(KINDS), choices=sorted(ALL_KINDS))
    a = p.parse_args(argv)
    sc = load_scenario(a.scenario)
    with open_bus(RuntimeOptions(connect=(a.connect,), run_id=a.run_id)) as bus:
        wait_present(bus, sc, a.run_id, 30.0)
        tally = spray(bus, Context(sc, a.run_id, a.steps, random.Random(a.seed)), a.n, tuple(a.kinds), a.rate)
    json.dump(tally.to_json(), sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
