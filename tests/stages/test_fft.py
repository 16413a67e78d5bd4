"""The TDOA stage's FFTs (stages/_fft): scipy.fft's numbers bit for bit, without importing scipy.fft."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import scipy.fft
from hypothesis import given, settings
from hypothesis import strategies as st

from soundservo.stages import _fft


def test_the_compiled_pocketfft_is_found() -> None:
    """Without it every call falls back to scipy.fft: still right, but the import cost is back."""
    assert _fft._module() is not None


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(1, 5),
    n=st.integers(1, 300),
    dtype=st.sampled_from([np.float32, np.float64]),
    seed=st.integers(0, 2**32 - 1),
)
def test_rfft_equals_scipy(rows: int, n: int, dtype: type, seed: int) -> None:
    x = np.random.default_rng(seed).standard_normal((2, rows, n)).astype(dtype)
    ours = _fft.rfft(x)
    ref = scipy.fft.rfft(x, axis=-1, workers=1)
    assert ours.dtype == ref.dtype and np.array_equal(ours, ref)


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(1, 5),
    bins=st.integers(1, 200),
    n=st.integers(2, 600),
    dtype=st.sampled_from([np.complex64, np.complex128]),
    seed=st.integers(0, 2**32 - 1),
)
def test_irfft_equals_scipy_with_padding_or_truncation(rows: int, bins: int, n: int, dtype: type, seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = (rng.standard_normal((rows, bins)) + 1j * rng.standard_normal((rows, bins))).astype(dtype)
    ours = _fft.irfft(x, n)
    ref = scipy.fft.irfft(x, n=n, axis=-1, workers=1)
    assert ours.dtype == ref.dtype and np.array_equal(ours, ref)


def test_non_contiguous_and_byte_swapped_input() -> None:
    x = np.random.default_rng(1).standard_normal((4, 64))[:, ::2]
    assert np.array_equal(_fft.rfft(x), scipy.fft.rfft(x, axis=-1))
    swapped = x.astype(x.dtype.newbyteorder(">"))
    assert np.array_equal(_fft.rfft(swapped), scipy.fft.rfft(x, axis=-1))


def test_the_tdoa_stage_runs_without_importing_scipy_fft_and_scipy_fft_still_imports_after() -> None:
    code = (
        "import sys, numpy as np; from soundservo.stages.tdoa import TdoaConfig, tdoa_of_signal; "
        "x = np.random.default_rng(0).standard_normal((48000, 2)) * 0.1; p = tdoa_of_signal(x, 48000, TdoaConfig()); "
        "print('scipy.fft' in sys.modules, 'scipy.special' in sys.modules); "
        "import scipy.fft; from soundservo.stages import _fft; "
        "print(np.array_equal(_fft.rfft(x.T), scipy.fft.rfft(x.T, axis=-1)), len(p) > 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False", "True", "True"]
