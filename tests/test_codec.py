"""The wire codec: exact round trips, and every malformed payload rejected with its reason."""

from __future__ import annotations

import math
import threading

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from poscon.shared.errors import ProtocolError
from poscon.shared.wire import codec
from poscon.shared.model.faults import MAX_DELAY
from poscon.shared.wire.messages import (MAX_WINDOW, VERSION, End, Grant, LeaderBlock, ObserverState, Ready,
                                         RecordBlock, Report, Tag)
from poscon.shared.record.rows import Shapes

SH = Shapes(n0=3, q=1, output_feedback=True, followers={1: (3, 1), 2: (2, 1), 5: (1, 2)})
RID = "run-1"


def reason(fn, *args, **kw) -> str:
    with pytest.raises(ProtocolError) as ei:
        fn(*args, **kw)
    return ei.value.reason


def obs(step=4, w=(1.0, 2.0, 3.0), sender=2, run=RID) -> bytes:
    return codec.encode(ObserverState(run_id=run, sender=sender, step=step, w=np.array(w)))


def test_observer_round_trip_is_bit_exact():
    w = np.array([0.1, -0.0, 1e-300])
    m = codec.decode_observer_state(obs(w=w), SH, RID, sender=2)
    assert (m.run_id, m.sender, m.step) == (RID, 2, 4)
    assert m.w.tobytes() == w.tobytes()


def test_record_block_round_trip():
    width = SH.row_width(1)
    assert width == 3 + 3 + 3 + 1 + 1
    rows = np.arange(5 * width, dtype=float).reshape(5, width)
    m = codec.decode_record_block(codec.encode(RecordBlock(run_id=RID, sender=1, first=7, rows=rows)), SH, RID, 1)
    assert m.steps == range(7, 12) and np.array_equal(m.rows, rows)
    w, x, eta, y, u = SH.row_slices(1)
    assert (w, x, eta, y, u) == (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 10), slice(10, 11))


def test_record_row_without_eta_under_state_feedback():
    sh = Shapes(n0=3, q=1, output_feedback=False, followers={1: (2, 1)})
    assert sh.row_width(1) == 3 + 2 + 1 + 1 and sh.row_slices(1)[2] is None


def test_leader_grant_end_ready_report_round_trip():
    x0 = np.arange(6.0).reshape(2, 3)
    b = codec.decode_leader_block(codec.encode(LeaderBlock(run_id=RID, first=3, x0=x0, y0=x0[:, :1])), SH, RID)
    assert b.steps == range(3, 5) and np.array_equal(b.x0, x0)
    g = Grant(run_id=RID, upto=20, first=5, sigma=(0, 1, 1), window=16)
    assert codec.decode_grant(codec.encode(g), RID, n_graphs=2) == g
    e = End(run_id=RID, ok=False, step=12, agent="follower 3", message="gone")
    assert codec.decode_end(codec.encode(e), RID) == e
    r = Ready(run_id=RID, sender=0, pid=1234)
    assert codec.decode_ready(codec.encode(r), RID, sender=0) == r
    rep = Report(run_id=RID, sender=3, last_step=9, dropped={"not_neighbour": 2})
    assert codec.decode_report(codec.encode(rep), RID, sender=3) == rep


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_rejected(bad):
    assert reason(codec.decode_observer_state, obs(w=(1.0, bad, 0.0)), SH, RID, 2) == "non_finite"
    rows = np.ones((2, SH.row_width(2)))
    rows[1, 0] = bad
    buf = codec.encode(RecordBlock(run_id=RID, sender=2, first=0, rows=rows))
    assert reason(codec.decode_record_block, buf, SH, RID, 2) == "non_finite"


def test_huge_finite_values_are_finite():
    m = codec.decode_observer_state(obs(w=(1.7e308, -1.7e308, 1.7e308)), SH, RID, 2)
    assert m.w[0] == 1.7e308


def test_run_sender_version_checks():
    assert reason(codec.decode_observer_state, obs(run="other"), SH, RID, 2) == "foreign_run"
    assert reason(codec.decode_observer_state, obs(sender=1), SH, RID, 2) == "wrong_sender"
    body = [VERSION + 1, Tag.OBSERVER_STATE, RID, 2, 4, np.ones(3).tobytes()]
    assert reason(codec.decode_observer_state, msgpack.packb(body), SH, RID, 2) == "version"


@pytest.mark.parametrize("body", [
    [VERSION, Tag.OBSERVER_STATE, RID, 2, 4, np.ones(2).tobytes()],          # short vector
    [VERSION, Tag.OBSERVER_STATE, RID, 2, 4, np.ones(4).tobytes()],          # long vector
    [VERSION, Tag.OBSERVER_STATE, RID, 2, 4, [1.0, 2.0, 3.0]],               # list, not bin
    [VERSION, Tag.OBSERVER_STATE, RID, 2, True, np.ones(3).tobytes()],       # bool step
    [VERSION, Tag.OBSERVER_STATE, RID, 2, 4.0, np.ones(3).tobytes()],        # float step
    [VERSION, Tag.OBSERVER_STATE, RID, 2, -1, np.ones(3).tobytes()],         # negative step
    [VERSION, Tag.OBSERVER_STATE, RID, 9, 4, np.ones(3).tobytes()],          # unknown follower
    [VERSION, Tag.OBSERVER_STATE, RID, 2, 4, np.ones(3).tobytes(), 0],       # extra field
    [VERSION, Tag.GRANT, RID, 2, 4, np.ones(3).tobytes()],                   # another record type
    {"v": 1},                                                                # a map
])
def test_malformed_observer_states(body):
    assert reason(codec.decode_observer_state, msgpack.packb(body, use_bin_type=True), SH, RID, None) == "malformed"


def test_garbage_oversize_and_limits():
    assert reason(codec.decode_observer_state, b"\xc1\xff\x00", SH, RID, 2) == "malformed"
    assert reason(codec.decode_observer_state, obs()[:-3], SH, RID, 2) == "malformed"
    assert reason(codec.decode_observer_state, b"\x00" * (codec.MAX_PAYLOAD + 1), SH, RID, 2) == "malformed"
    too_long = msgpack.packb([VERSION, Tag.GRANT, RID, 10, 0, [0] * (MAX_WINDOW + 2), 4])
    assert reason(codec.decode_grant, too_long, RID, 2) == "malformed"
    assert reason(codec.decode_grant, codec.encode(Grant(run_id=RID, upto=3, first=0, sigma=(0,) * 5, window=4)),
                  RID, 2) == "malformed"  # sigma beyond upto
    assert reason(codec.decode_grant, codec.encode(Grant(run_id=RID, upto=9, first=0, sigma=(0, 2), window=4)),
                  RID, 2) == "malformed"  # graph index out of range
    bad_block = LeaderBlock(run_id=RID, first=0, x0=np.ones((MAX_WINDOW + 1, 3)), y0=np.ones((MAX_WINDOW + 1, 1)))
    assert reason(codec.decode_leader_block, codec.encode(bad_block), SH, RID) == "malformed"


def test_a_grant_carries_its_steps_link_masks_exactly():
    wide = (1 << 70) | 5  # a graph of more than 64 links
    g = Grant(run_id=RID, upto=40, first=20, sigma=(0, 1, 1, 0), window=16, drops=(0b1010, 0, wide, 1),
              delays=((0b101, (3, MAX_DELAY)), (0, ()), (0, ()), (0b10, (1,))))
    assert codec.decode_grant(codec.encode(g), RID, links=(12, 80)) == g
    bare = codec.decode_grant(codec.encode(Grant(run_id=RID, upto=3, first=0, sigma=(0,), window=1)), RID, 2)
    assert bare.drops == () and bare.delays == ()


def grant_with(drops=(), delays=(), first=10, n=2) -> bytes:
    return codec.encode(Grant(run_id=RID, upto=first + n, first=first, sigma=(0,) * n, window=8, drops=drops,
                              delays=delays))


@pytest.mark.parametrize("first, drops, delays", [
    (10, (1,), ()),                                    # not one mask per step
    (10, (1, 1 << 12), ()),                            # a bit beyond the 12 links of graph 0
    (10, (), ((1 << 12, (1,)), (0, ()))),              # the same, delayed
    (10, (), ((0b11, (1,)), (0, ()))),                 # two links delayed, one delay
    (10, (), ((0b1, (0,)), (0, ()))),                  # no delay
    (2, (), ((0b1, (3,)), (0, ()))),                   # a delay reaching before step 0
    (20, (), ((0b1, (MAX_DELAY + 1,)), (0, ()))),      # beyond the maximum
    (10, (0b110, 0), ((0b100, (2,)), (0, ()))),        # a link both dropped and delayed
])
def test_malformed_link_masks_drop_the_grant(first, drops, delays):
    assert reason(codec.decode_grant, grant_with(drops, delays, first=first), RID, links=(12,)) == "malformed"


def test_link_masks_of_a_wrong_form_are_malformed():
    head = [VERSION, Tag.GRANT, RID, 14, 10, [0, 0], 8]
    ok = head + [[b"\x05", b""], [], []]
    assert codec.decode_grant(msgpack.packb(ok, use_bin_type=True), RID, 2).drops == (5, 0)
    for tail in ([[b"\x05\x00", b""], []],         # a trailing zero byte: not minimal
                 [[5, b""], []],                     # an int, not binary
                 [b"\x05", []],                      # not a list
                 [[], [[b"\x01"], [b"", b""]]],      # a delay entry without its d bytes
                 [[], [[b"\x01", [1]], [b"", b""]]]):  # d as a list
        body = head + tail + [[]]
        assert reason(codec.decode_grant, msgpack.packb(body, use_bin_type=True), RID, 2) == "malformed"
    for bad in (Grant(run_id=RID, upto=3, first=0, sigma=(0,), window=1, drops=(-1,)),
                Grant(run_id=RID, upto=3, first=1, sigma=(0,), window=1, delays=((1, (300,)),))):
        with pytest.raises(ProtocolError):
            codec.encode(bad)


def test_encoding_out_of_range_integers_is_a_protocol_error():
    with pytest.raises(ProtocolError):
        codec.encode(Ready(run_id=RID, sender=2**64, pid=1))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_ever_raise_protocol_error(data):
    for fn in (lambda b: codec.decode_observer_state(b, SH, RID, 2), lambda b: codec.decode_record_block(b, SH, RID, 1),
               lambda b: codec.decode_leader_block(b, SH, RID), lambda b: codec.decode_grant(b, RID, 2),
               lambda b: codec.decode_end(b, RID), lambda b: codec.decode_report(b, RID, 1)):
        try:
            fn(data)
        except ProtocolError as e:
            assert e.reason in ("malformed", "version", "non_finite", "foreign_run", "wrong_sender")


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=3, max_size=3),
       st.integers(0, 10**9))
def test_any_finite_observer_state_round_trips(w, step):
    m = codec.decode_observer_state(obs(step=step, w=w), SH, RID, 2)
    assert m.step == step and m.w.tobytes() == np.array(w).tobytes()


# -- the follower's hot path: the same bytes and the same verdicts as the general functions ----


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=3, max_size=3),
       st.integers(0, 10**9))
def test_encode_observer_state_is_encode_of_the_record(w, step):
    a = np.array(w)
    assert codec.encode_observer_state(RID, 2, step, a) == obs(step=step, w=w)
    rid, sender, s, row = codec.decode_observer(obs(step=step, w=w), SH, RID, 2)
    assert (rid, sender, s) == (RID, 2, step) and row.shape == (1, 3) and row.tobytes() == a.tobytes()


def test_the_kept_packers_give_packb_bytes_in_every_thread_and_after_a_failure():
    """``codec._pack`` keeps one msgpack Packer per thread: its bytes are ``packb``'s, threads
    packing at once do not mix, and a pack that fails (an int >= 2**64) leaves nothing behind."""
    bodies = [[VERSION, Tag.OBSERVER_STATE, RID, i, 10 * i, np.full(3, i / 7).tobytes()] for i in range(1, 400)]
    want = [msgpack.packb(b, use_bin_type=True) for b in bodies]
    with pytest.raises(ProtocolError, match="cannot encode ObserverState"):
        codec.encode_observer_state(RID, 2, 2**64, np.ones(3))
    assert codec.encode_observer_state(RID, 2, 5, np.ones(3)) == obs(step=5, w=(1.0, 1.0, 1.0))
    got: dict[int, list[bytes]] = {}

    def pack_all(t: int) -> None:
        got[t] = [codec._pack(b) for _ in range(5) for b in bodies]

    threads = [threading.Thread(target=pack_all, args=(t,)) for t in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(got[t] == want * 5 for t in range(4))


@pytest.mark.parametrize("buf, why", [
    (obs(run="other"), "foreign_run"), (obs(sender=1), "wrong_sender"), (obs(w=(1.0, math.nan, 0.0)), "non_finite"),
    (obs(w=(math.inf, 0.0, 0.0)), "non_finite"), (obs()[:-3], "malformed"), (b"\xc1\xff\x00", "malformed"),
    (b"\x00" * (codec.MAX_PAYLOAD + 1), "malformed"),
    (msgpack.packb([VERSION + 1, Tag.OBSERVER_STATE, RID, 2, 4, np.ones(3).tobytes()]), "version"),
    (msgpack.packb([VERSION, Tag.OBSERVER_STATE, RID, 2, True, np.ones(3).tobytes()], use_bin_type=True), "malformed"),
    (msgpack.packb([VERSION, Tag.OBSERVER_STATE, RID, 2, 4, np.ones(4).tobytes()], use_bin_type=True), "malformed"),
    (msgpack.packb([VERSION, Tag.OBSERVER_STATE, RID, 2, 4, np.ones(3).tobytes(), 0], use_bin_type=True), "malformed"),
    (msgpack.packb([VERSION, Tag.OBSERVER_STATE, RID, 0, 4, np.ones(3).tobytes()], use_bin_type=True), "malformed"),
    (msgpack.packb([VERSION, Tag.OBSERVER_STATE, RID, 9, 4, np.ones(3).tobytes()], use_bin_type=True), "wrong_sender"),
    (msgpack.packb([VERSION, Tag.OBSERVER_STATE, RID, 2, 4, msgpack.ExtType(1, b"x" * 24)], use_bin_type=True),
     "malformed"),
])
def test_the_hot_path_rejects_with_the_reason(buf, why):
    assert reason(codec.decode_observer, buf, SH, RID, 2) == why


def test_a_small_report_with_too_many_reasons_is_malformed():
    """Small payloads are unpacked with msgpack's length-derived limits: the map bound is the codec's."""
    names = [chr(c) for c in range(0x21, 0x7f)]  # one-byte keys: the map fits a small payload
    body = [VERSION, Tag.REPORT, RID, 3, 9, dict.fromkeys(names[:codec.MAX_REASONS + 1], 1)]
    buf = msgpack.packb(body, use_bin_type=True)
    assert len(buf) <= codec._SMALL_PAYLOAD
    assert reason(codec.decode_report, buf, RID, 3) == "malformed"
    body[5] = dict.fromkeys(names[:codec.MAX_REASONS], 1)
    assert len(codec.decode_report(msgpack.packb(body, use_bin_type=True), RID, 3).dropped) == codec.MAX_REASONS


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_in_long_blocks_is_rejected(bad):
    rows = np.ones((40, SH.row_width(1)))  # above the small-vector check: numpy's
    rows[39, -1] = bad
    buf = codec.encode(RecordBlock(run_id=RID, sender=1, first=0, rows=rows))
    assert reason(codec.decode_record_block, buf, SH, RID, 1) == "non_finite"


# -- protocol 3: losses, digests, rejoins, lost followers ------------------------------------------


def test_a_record_block_carries_its_lost_links_exactly():
    width = SH.row_width(1)
    rows = np.ones((3, width))
    blk = RecordBlock(run_id=RID, sender=1, first=7, rows=rows, lost=((7, 2), (8, 0), (9, 5)))
    m = codec.decode_record_block(codec.encode(blk), SH, RID, 1)
    assert m.lost == ((7, 2), (8, 0), (9, 5)) and np.array_equal(m.rows, rows)


@pytest.mark.parametrize("lost, why", [
    ([7, 2, 8], "odd"),                 # not pairs
    ([10, 2], "beyond the last row"),   # a loss of a step after the block's last row
    ([7, -1], "negative sender"),
    ([7.0, 2], "float step"),
    ([7, 2] * 513, "too many"),         # more than MAX_LOST pairs
])
def test_malformed_lost_links_drop_the_block(lost, why):
    body = [VERSION, Tag.RECORD_BLOCK, RID, 1, 7, np.ones((3, SH.row_width(1))).tobytes(), lost]
    assert reason(codec.decode_record_block, msgpack.packb(body, use_bin_type=True), SH, RID, 1) == "malformed", why


def test_ready_carries_digest_and_rejoin_and_the_rejoin_message_round_trips():
    from poscon.shared.wire.messages import Rejoin

    r = Ready(run_id=RID, sender=5, pid=77, digest=(("design", "ab" * 8), ("steps", "cd" * 8)), rejoin=True)
    assert codec.decode_ready(codec.encode(r), RID, sender=5) == r
    row = np.arange(SH.row_width(2), dtype=float)
    back = codec.decode_rejoin(codec.encode(Rejoin(run_id=RID, sender=2, step=40, row=row)), SH, RID, 2)
    assert (back.sender, back.step) == (2, 40) and back.row.tobytes() == row.tobytes()
    assert reason(codec.decode_rejoin, codec.encode(Rejoin(run_id=RID, sender=2, step=40, row=row)), SH, RID, 1) \
        == "wrong_sender"
    assert reason(codec.decode_rejoin, codec.encode(Rejoin(run_id=RID, sender=2, step=40, row=row[:-1])),
                  SH, RID, 2) == "malformed"


def test_a_seen_round_trips_and_names_a_follower():
    from poscon.shared.wire.messages import Seen

    m = Seen(run_id=RID, sender=0, agent=3)  # the leader sees follower 3
    assert codec.decode_seen(codec.encode(m), RID, sender=0) == m
    assert reason(codec.decode_seen, codec.encode(m), RID, 2) == "wrong_sender"
    assert reason(codec.decode_seen, codec.encode(m), "other-run", 0) == "foreign_run"
    for bad in ([VERSION, Tag.SEEN, RID, 2, 0], [VERSION, Tag.SEEN, RID, 2, 1.0], [VERSION, Tag.SEEN, RID, 2],
                [VERSION, Tag.SEEN, RID, 2, True]):
        assert reason(codec.decode_seen, msgpack.packb(bad), RID, 2) == "malformed", bad  # agent: a follower id


def test_a_grant_names_the_followers_declared_lost():
    g = Grant(run_id=RID, upto=20, first=5, sigma=(0, 1), window=16, gone=(3, 7))
    assert codec.decode_grant(codec.encode(g), RID, n_graphs=2) == g
    body = [VERSION, Tag.GRANT, RID, 20, 5, [0, 1], 16, [], [], [0]]
    assert reason(codec.decode_grant, msgpack.packb(body), RID) == "malformed"  # follower ids are >= 1


def test_the_digest_names_what_differs():
    from poscon.shared.model.digest import differences
    from poscon.shared.model.load import load_scenario
    from tests.test_protocol import hand_design

    sc = load_scenario("paper-repaired")
    d1, d2 = hand_design(sc, 0.2), hand_design(sc, 0.21)
    base = dict(steps=100, seed=None, run_id="r", protocol=VERSION)
    from poscon.shared.model.digest import experiment_digest as ed
    a = ed(sc, **base, gains=d1.for_follower(2), mu=d1.mu)
    assert differences(a, ed(sc, **base, gains=d1.for_follower(2), mu=d1.mu)) == []
    assert differences(a, ed(sc, **base, gains=d2.for_follower(2), mu=d2.mu)) == ["design"]
    assert differences(a, ed(sc, **{**base, "steps": 101}, gains=d1.for_follower(2), mu=d1.mu)) == ["steps"]
    assert differences(a, ed(sc, **{**base, "seed": sc.seed}, gains=d1.for_follower(2), mu=d1.mu)) == []
    other = sc.with_changes(graphs=sc.graphs[:1])
    assert differences(a, ed(other, **base, gains=d1.for_follower(2), mu=d1.mu)) == ["scenario"]
    assert differences(a, ed(sc, **base)) == ["design"]  # the leader's has no design item
