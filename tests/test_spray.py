"""Garbage sprayed at a running, unsecured run (issue 12 acceptance; the sprayer is ``tests.spray``).

The acceptance test starts real processes (``poscon run --transport tcp``), captures an earlier
run's messages, sprays 2*10^4 garbage messages over every key of a paced run, and checks that the
run ends ok, equals ``poscon simulate`` bit for bit, counts every message by reason at every
process that hears it, and that no process's own memory grows by more than 5 MB.

The weakness tests reproduce, on the in-memory bus (same state machines, virtual time), garbage
the spray found the runtime letting through uncounted or changing the run (W1-W6, F1, F2): each
now fails if its fix goes.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from poscon.agents.links import link_counts
from poscon.shared.errors import ProtocolError
from poscon.shared.model.load import load_scenario
from poscon.shared.sim.simulator import simulate
from poscon.shared.transport.options import RuntimeOptions
from poscon.shared.transport.zenoh_bus import open_bus, zenoh_config
from poscon.shared.wire import codec, keys
from poscon.shared.wire.messages import Drops
from tests import spray
from tests.conftest import hand_design
from tests.memory_run import RID, MemoryRun, assert_prefix_of
from tests.test_runtime import assert_exact, summary, wait_gone

CLI = [sys.executable, "-m", "poscon.coordinator.cli"]
SCENARIO = "paper-repaired"
MB = 1024  # kB
MEMORY_BOUND_KB = 5 * MB
WAIT = 60.0


def decoder(sc, t: spray.Target):
    """How a listener of t's key decodes a payload (as in agents/* and clock.py)."""
    sh, links = spray.Shapes.of(sc), link_counts(sc.graphs)
    return {
        "obs": lambda p, rid: codec.decode_observer(p, sh, rid, t.agent),
        "leader": lambda p, rid: codec.decode_leader_block(p, sh, rid),
        "record": lambda p, rid: codec.decode_record_block(p, sh, rid, t.agent),
        "grant": lambda p, rid: codec.decode_grant(p, rid, len(links), links),
        "end": lambda p, rid: codec.decode_end(p, rid),
        "ready": lambda p, rid: codec.decode_ready(p, rid, sender=t.agent),
        "seen": lambda p, rid: codec.decode_seen(p, rid, sender=t.agent),
        "report": lambda p, rid: codec.decode_report(p, rid, sender=t.agent),
        "rejoin": lambda p, rid: codec.decode_rejoin(p, sh, rid, t.agent),
    }[t.kind]


STATEFUL = ("far_future", "far_past")
"""Kinds the decoders accept: the clock's and the followers' step rules drop them."""


def test_each_kind_is_refused_by_the_decoder_for_the_reason_it_names():
    """The sprayer's own bookkeeping, checked in process: the decoder of every listener of every
    key refuses each default payload with the reason its Expect names (or accepts it, for the
    kinds the step rules drop)."""
    sc = load_scenario(SCENARIO)
    ctx = spray.Context(sc, "run1", 3000, random.Random(5))
    seen = set()
    for kind in spray.KINDS:
        for t in spray.targets(sc, ctx.run_id):
            for _ in range(3):
                made = spray.KINDS[kind](ctx, t)
                if made is None:
                    continue
                payload, expect = made
                try:
                    decoder(sc, t)(payload, ctx.run_id)
                    got = None
                except ProtocolError as e:
                    got = e.reason
                if kind in STATEFUL:
                    assert got is None, (kind, t.key, got)
                elif kind == "over_zenoh":
                    assert got == "malformed", (kind, t.key, got)  # when Zenoh delivers it
                else:
                    for w in t.listeners or ("clock",):
                        assert expect[spray.role(w)][0] == got, (kind, t.key, w, got)
                seen.add(kind)
    assert seen == set(spray.KINDS) - {"replay"}


# -- the acceptance run --------------------------------------------------------------------------


SHM_OFF = ("--zenoh-set", "transport/shared_memory/enabled=false")  # poscon's default
SHM_ON = ("--zenoh-set", "transport/shared_memory/enabled=true")  # Zenoh's default (bench_spray.py)
"""Stands for the fix of W6 (``test_a_peer_s_large_messages_map_no_shared_memory_into_the_run``)
in the acceptance run: drop it once ``zenoh_bus.zenoh_config`` turns shared memory off."""


def start_run(tmp: Path, run_id: str, steps: int, rate: int, *extra: str) -> tuple[subprocess.Popen, Path]:
    out = tmp / f"run-{run_id}"
    p = subprocess.Popen(CLI + ["run", SCENARIO, "--transport", "tcp", "--steps", str(steps), "--rate", str(rate),
                                "--run-id", run_id, "--out", str(out), "--rerun", "off", "--quiet", *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return p, out


def finish(p: subprocess.Popen, run_id: str) -> tuple[int, str]:
    try:
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=5)
        assert wait_gone(run_id, 10) == [], "processes left behind"
    return p.returncode, err


def capture_earlier_run(tmp: Path, sc) -> dict:
    run_id = "E" + uuid.uuid4().hex[:10]
    p, _ = start_run(tmp, run_id, 400, 200)
    try:
        ep = spray.clock_endpoint(run_id, WAIT)
        with open_bus(RuntimeOptions(connect=(ep,), run_id=run_id)) as bus:
            cap = spray.Capture(bus, sc, run_id)
            rc, err = finish(p, run_id)
            got = cap.snapshot()
    finally:
        if p.poll() is None:
            p.kill()
    assert rc == 0, err
    return got


def check_counts(by_agent: dict, tally: spray.Tally) -> None:
    """Every listener counted exactly what it was sent, by reason; "malformed" may also hold
    the over-size payloads Zenoh delivered (it delivers some, not all: a lower bound there)."""
    for who in set(by_agent) | set(tally.expected):
        got, want = dict(by_agent.get(who) or {}), dict(tally.expected.get(who, {}))
        slack = tally.uncounted.get(who, {}).get("over_zenoh", 0)
        m_got, m_want = got.pop("malformed", 0), want.pop("malformed", 0)
        assert got == want, (who, got, want)
        assert m_want <= m_got <= m_want + slack, (who, m_got, m_want, slack)
        assert not set(tally.uncounted.get(who, {})) - {"over_zenoh"}, (who, tally.uncounted[who])


@pytest.mark.slow
def test_a_garbage_spray_leaves_the_run_ok_exact_counted_and_small(tmp_path):
    """2*10^4 garbage messages over every key, while a paced run (400 steps/s, lock-step) goes:
    exit 0, trajectory equal to the simulator's, summary.json's drops equal to what was sent
    (fan-out: a message counts once at every process that subscribes to its key; a block once
    per step it holds), and no process's memory (VmRSS) grows by more than 5 MB from before the
    spray to after it (Zenoh's shared memory is off by default: ``zenoh_bus.zenoh_config``)."""
    sc = load_scenario(SCENARIO)
    replays = capture_earlier_run(tmp_path, sc)
    assert replays, "nothing captured from the earlier run"
    run_id, T, rate, n = "S" + uuid.uuid4().hex[:10], 4000, 400, 20_000
    p, out = start_run(tmp_path, run_id, T, rate)
    try:
        ep = spray.clock_endpoint(run_id, WAIT)
        with open_bus(RuntimeOptions(connect=(ep,), run_id=run_id)) as bus:
            spray.wait_present(bus, sc, run_id, WAIT)
            progress = spray.Progress(bus, sc, run_id)
            progress.wait(300, WAIT)  # far-past steps are then forgotten everywhere (spray.PAST_STEPS)
            pids = spray.run_pids(run_id)
            before = {w: spray.memory_kb(pid) for w, pid in pids.items()}
            tally = spray.spray(bus, spray.Context(sc, run_id, T, random.Random(7), replays), n)
            progress.wait(progress.first + rate // 2, WAIT)  # what was in flight is taken
            after = {w: spray.memory_kb(pid) for w, pid in pids.items()}
        rc, err = finish(p, run_id)
    finally:
        if p.poll() is None:
            p.kill()
    assert rc == 0, err
    s = summary(out)
    assert s["status"] == "ok" and s["runtime"]["last_complete_step"] == T
    assert_exact(out, sc)
    assert sum(tally.sent.values()) == n and tally.by_kind().get("replay", 0) > 0
    assert {k for k, _ in tally.sent} == set(spray.KINDS)
    assert {key for _, key in tally.sent} == {t.key for t in spray.targets(sc, run_id)}
    check_counts(s["dropped"]["by_agent"], tally)
    assert set(after) == {"clock", "leader", *(f"follower {i}" for i in sc.ids)}
    for w in after:
        assert after[w]["VmRSS"] - before[w]["VmRSS"] <= MEMORY_BOUND_KB, (w, before[w], after[w])


# -- weaknesses found by the spray, fixed: each with the message that showed it ----------------


def rogue_run(kinds: tuple[str, ...], n: int, T: int = 600, at: int = 300) -> tuple[MemoryRun, spray.Tally]:
    """A memory run (paper-repaired, W = 16) that a rogue bus sprays with n messages of ``kinds``
    once the clock's grants show step ``at``."""
    sc = load_scenario(SCENARIO)
    run = MemoryRun(sc, hand_design(sc, float(sc.mu)), T=T)
    rogue = run.network.bus()
    tg = spray.targets(sc, RID)
    pubs = {t.key: rogue.publisher(t.key) for t in tg}
    tally = spray.Tally()
    ctx = spray.Context(sc, RID, T, random.Random(3))

    def on_grant(payload: bytes) -> None:
        g = codec.decode_or_drop(Drops(), codec.decode_grant, payload, RID)
        if g is not None and g.first >= at and not tally.sent:
            for t, kind, p, expect in spray.messages(ctx, tg, n, kinds):
                pubs[t.key].put(p)
                tally.add(t, kind, expect)

    rogue.subscribe(keys.grant(RID), on_grant)
    run.run()
    return run, tally


def counted(run: MemoryRun) -> dict[str, dict[str, int]]:
    by = {spray.agent_name(a): d for a, d in run.dropped().items()}
    return {**by, "clock": run.clock.drops.nonzero()}


def assert_counted(run: MemoryRun, tally: spray.Tally) -> None:
    got = counted(run)
    for who, want in tally.expected.items():
        assert got.get(who) == dict(want), (who, got.get(who), dict(want))


UNCOUNTED = {
    "leader_far_step": "W1: follower._on_leader lets LeaderBlocks of steps already taken (s < k - keep) go "
                       "without counting them",
    "stranger": "W2: clock._on_ready/_on_report ignore a well-formed Ready/Report of an agent not in the run "
                "without counting it",
    "stale_grant": "W3: base._on_grant files a Grant whose first is below the latest one's (a replay) and "
                   "takes it as word from the clock, uncounted",
}


@pytest.mark.parametrize("kind", sorted(UNCOUNTED))
def test_garbage_once_let_through_is_counted(kind):
    run, tally = rogue_run((kind,), 20)
    assert run.clock.error is None
    assert_counted(run, tally)


def test_lost_links_of_a_refused_record_block_stay_out_of_the_record():
    run, tally = rogue_run(("record_lost",), 20)
    assert run.clock.error is None
    assert_counted(run, tally)
    assert_prefix_of(run.trajectory(), simulate(run.sc, run.design, steps=run.T))


@pytest.mark.parametrize("kind", ["obs", "leader", "record", "grant", "end", "ready", "seen", "report", "rejoin"])
def test_a_deeply_nested_field_is_malformed_not_an_internal_error(kind):
    sc = load_scenario(SCENARIO)
    ctx = spray.Context(sc, "run1", 3000, random.Random(1))
    t = next(t for t in spray.targets(sc, "run1") if t.kind == kind)
    payload, _ = spray.k_deep_repr(ctx, t)
    drops = Drops()
    assert codec.decode_or_drop(drops, lambda p: decoder(sc, t)(p, "run1"), payload) is None
    assert drops.nonzero() == {"malformed": 1}


def test_a_forged_leader_block_beyond_the_grant_window_changes_nothing():
    """F1 (issue 12 item 3): x0 = 1e3 for the last steps, sent at step 300 of 600 (W = 16); the
    followers that hear the leader used to store and use it (fixed: ``follower._on_leader``)."""
    run, tally = rogue_run(("forged_leader",), 1)
    assert run.clock.error is None
    assert_prefix_of(run.trajectory(), simulate(run.sc, run.design, steps=run.T))
    assert_counted(run, tally)


def test_a_forged_ready_after_the_roll_call_does_not_abort_the_run():
    run, tally = rogue_run(("forged_ready",), 1)
    assert run.clock.error is None, str(run.clock.error)


def test_a_peer_s_large_messages_map_no_shared_memory_into_the_run():
    conf = zenoh_config(RuntimeOptions(run_id="x"))
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False


def test_the_spray_messages_cover_every_key_and_kind():
    sc = load_scenario(SCENARIO)
    ctx = spray.Context(sc, "run1", 3000, random.Random(2), {("obs", 1, 0): [b"x"]})
    tg = spray.targets(sc, "run1")
    tally = spray.Tally()
    for t, kind, _, expect in spray.messages(ctx, tg, 3000, tuple(spray.KINDS)):
        tally.add(t, kind, expect)
    assert sum(tally.sent.values()) == 3000
    assert {k for k, _ in tally.sent} == set(spray.KINDS)
    assert {key for _, key in tally.sent} == {t.key for t in tg}
    # big payloads are rationed (SHARE): 3 of each under-limit kind, 1 over Zenoh's cap
    assert tally.by_kind()["huge_field"] == 3 and tally.by_kind()["over_zenoh"] == 1
    # fan-out: a message counts at every listener of its key, a block once per step it holds
    assert sum(sum(c.values()) for c in tally.expected.values()) > 3000
