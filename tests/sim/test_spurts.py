"""A source heard in spurts (a talker who pauses): the gate against a sample-by-sample computation."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from soundservo.sim.signals import gated, spurt_gate, white_noise


def _gate_one(i: int, on: int, off: int, ramp: int) -> float:
    """The gain at sample i, one sample at a time: sin^2 of a quarter turn over the ramp at each end."""
    k = i % (on + off)
    if k >= on:
        return 0.0
    r = max(1, min(ramp, on // 2))
    e = min(k, on - 1 - k) + 0.5  # half a sample: the ramp is symmetric about the spurt's middle
    return math.sin(0.5 * math.pi * min(1.0, e / r)) ** 2


@given(st.integers(-10_000, 10_000), st.integers(1, 400), st.integers(1, 60), st.integers(0, 300),
       st.integers(0, 50))  # fmt: skip
def test_the_gate_matches_a_sample_by_sample_computation(start, n, on, off, ramp) -> None:
    i = np.arange(start, start + n)
    expected = [_gate_one(int(k), on, off, ramp) for k in i]
    np.testing.assert_allclose(spurt_gate(i, on, off, ramp), expected, atol=1e-12)


def test_a_gated_signal_is_the_signal_in_spurts_read_in_any_blocks() -> None:
    rate = 1000
    base = white_noise(rate, 3)
    g = gated(base, 0.4, 0.3)  # 400 heard, 300 silent, 10-sample ramps
    whole = g.samples(-1000, 3500)
    pieces = np.concatenate([g.samples(s, 250) for s in range(-1000, 2500, 250)])
    np.testing.assert_array_equal(whole, pieces)
    i = np.arange(-1000, 2500)
    phase = np.mod(i, 700)
    assert np.all(whole[phase >= 400] == 0.0)
    inner = (phase >= 10) & (phase < 390)
    np.testing.assert_array_equal(whole[inner], base.samples(-1000, 3500)[inner])
    assert g.rate == rate
