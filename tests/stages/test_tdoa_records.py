"""The TDOA stage builds its TdoaPeaks without the record's checks (TdoaPeaks._checked_by_caller):
each is the record the checked constructor gives, read-only like it, on any rows of peaks."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.log.codec import encode
from soundservo.log.records import TdoaPeaks
from soundservo.stages.tdoa import TdoaConfig, _read_only, tdoa_of_signal

A = 0.31 / 343


@settings(max_examples=50, deadline=None)
@given(
    rows=st.integers(1, 8),
    peaks=st.integers(1, 6),
    seed=st.integers(0, 2**32 - 1),
    stamp=st.integers(0, (2**31 - 10) * 10**9),  # ns; a CDR time holds int32 seconds
    energy=st.floats(0, 1),
    confidence=st.floats(0, 1),
    presence=st.floats(0, 1),
)
def test_the_same_record_as_the_checked_constructor(rows, peaks, seed, stamp, energy, confidence, presence):
    rng = np.random.default_rng(seed)
    tdoa = rng.uniform(-A, A, (rows, peaks))
    score = rng.uniform(0, 1, (rows, peaks))
    counts = rng.integers(0, peaks + 1, rows)
    for i, n in enumerate(counts):  # NaN padding after each row's peaks, as pick_peaks gives
        tdoa[i, n:] = np.nan
        score[i, n:] = np.nan
    ro_t, ro_s = _read_only(tdoa), _read_only(score)
    for i, n in enumerate(counts):
        fast = TdoaPeaks._checked_by_caller(stamp + i, ro_t[i, :n], ro_s[i, :n], A, energy, confidence, presence)
        slow = TdoaPeaks(stamp + i, tdoa[i, :n], score[i, :n], A, energy, confidence, presence)
        assert fast == slow and encode(fast) == encode(slow)
        for name in ("tdoa", "score"):
            a, b = getattr(fast, name), getattr(slow, name)
            assert a.dtype == b.dtype == np.float64 and a.shape == b.shape == (n,)
            assert not a.flags.writeable and not b.flags.writeable
        assert repr(fast) == repr(slow)


def test_read_only_converts_and_never_writes_through():
    x = np.arange(6, dtype=np.float32).reshape(2, 3)
    view = _read_only(x)
    assert view.dtype == np.float64 and not view.flags.writeable and np.array_equal(view, x)
    y = np.zeros((2, 3))
    assert np.shares_memory(_read_only(y), y) and y.flags.writeable


def test_the_stage_and_the_file_path_give_read_only_peaks():
    rng = np.random.default_rng(2)
    s = 0.1 * rng.standard_normal(16000 + 5)
    x = np.stack([s[5:], s[:-5]], axis=1)
    peaks = tdoa_of_signal(x, 16000, TdoaConfig())
    assert peaks and all(not p.tdoa.flags.writeable and p.tdoa.dtype == np.float64 for p in peaks)
    assert all(p.tdoa.shape == p.score.shape and p.tdoa.ndim == 1 for p in peaks)
