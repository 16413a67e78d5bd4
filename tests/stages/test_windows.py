"""The numpy filter designs equal scipy.signal's bit for bit (the TDOA stage no longer imports scipy.signal)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
import scipy.special
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.stages import _windows

RATES = [8000, 11025, 12000, 16000, 22050, 24000, 32000, 44100, 48000, 88200, 96000, 192000]


@pytest.mark.parametrize("n", [*range(1, 40), 85, 128, 256, 341, 512, 1024])
def test_hann_equals_scipy(n: int) -> None:
    assert np.array_equal(_windows.get_window("hann", n), scipy.signal.get_window("hann", n))
    assert np.array_equal(
        _windows.get_window("hann", n, fftbins=False), scipy.signal.get_window("hann", n, fftbins=False)
    )


@pytest.mark.parametrize("rate_in", RATES)
@pytest.mark.parametrize("rate_out", [8000, 16000, 24000, 44100, 48000])
def test_resampler_filter_equals_scipy(rate_in: int, rate_out: int) -> None:
    """The resampler's Kaiser low-pass (StreamingResampler's call) for every common rate pair."""
    g = math.gcd(rate_in, rate_out)
    max_rate = max(rate_in, rate_out) // g
    if rate_in == rate_out:
        return
    args = (2 * 10 * max_rate + 1, 1.0 / max_rate)
    ours = _windows.firwin(*args, window=("kaiser", 5.0))
    assert np.array_equal(ours, scipy.signal.firwin(*args, window=("kaiser", 5.0)))


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 4000), st.floats(0.0, 12.0), st.booleans())
def test_kaiser_equals_scipy(n: int, beta: float, fftbins: bool) -> None:
    ours = _windows.get_window(("kaiser", beta), n, fftbins=fftbins)
    assert np.array_equal(ours, scipy.signal.get_window(("kaiser", beta), n, fftbins=fftbins))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-700.0, 700.0), min_size=1, max_size=50))
def test_i0_equals_scipy_special(x: list[float]) -> None:
    arr = np.array(x)
    assert np.array_equal(_windows.i0(arr), scipy.special.i0(arr))


def test_tdoa_stage_does_not_import_scipy_signal() -> None:
    import subprocess
    import sys

    code = (
        "import sys, soundservo.stages.tdoa as t; t.StreamingResampler(48000, 16000); t.TdoaConfig().plan(); "
        "print('scipy.signal' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
