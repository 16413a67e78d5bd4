"""The frame taper is scipy's periodic Hann window, bit for bit (computed without importing scipy.signal)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from scipy.signal import get_window

from soundservo.stages.tdoa import _hann


@given(st.integers(1, 4096))
def test_hann_is_scipys_periodic_hann(n: int) -> None:
    assert np.array_equal(_hann(n), get_window("hann", n))
