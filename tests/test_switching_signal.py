"""sigma made a chunk at a time equals the one-shot formula of its docstring, for every kind,
dwell and length around the chunk size, in every dtype (the clock of a long run keeps int16)."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from poscon.shared.model.load import load_scenario
from poscon.shared.model.seeded import SIGNAL_CHUNK, switching_signal

SC = load_scenario("paper")


def one_shot(sc, T: int, seed: int) -> np.ndarray:
    sw = sc.switching
    idx = np.array([sc.graph_index(n) for n in sw.order], dtype=np.int64)
    blocks = np.arange(T, dtype=np.int64) // sw.dwell
    if sw.kind == "random":
        rng = np.random.default_rng([seed, 1])
        return idx[rng.integers(0, len(idx), int(blocks[-1]) + 1 if T else 0)][blocks]
    return idx[blocks % len(idx)]


@settings(max_examples=40, deadline=None)
@given(kind=st.sampled_from(["periodic", "random"]), dwell=st.integers(1, 3 * SIGNAL_CHUNK),
       T=st.sampled_from([0, 1, 2, SIGNAL_CHUNK - 1, SIGNAL_CHUNK, SIGNAL_CHUNK + 1, 3 * SIGNAL_CHUNK + 5]),
       seed=st.integers(0, 2**31))
def test_chunked_sigma_equals_the_one_shot_formula(kind, dwell, T, seed):
    sc = SC.replace(switching=dataclasses.replace(SC.switching, kind=kind, dwell=dwell))
    want = one_shot(sc, T, seed)
    got = switching_signal(sc, T, seed)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(switching_signal(sc, T, seed, dtype=np.int16), want)
