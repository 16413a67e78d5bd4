"""The two filter designs the TDOA stage needs, in numpy: importing `scipy.signal` costs ~0.8 s a run.

`get_window` and `firwin` here take only the arguments the stage uses and compute the same numbers as
scipy.signal's functions of the same name, bit for bit, by the same operations in the same order
(tests/stages/test_windows.py compares them with scipy over every rate pair and frame size in use).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["firwin", "get_window", "i0"]

# Cephes' Chebyshev coefficients of exp(-x) I0(x), on [0, 8] and of exp(-x) sqrt(x) I0(x) on (8, inf).
_I0A = (
    -4.41534164647933937950e-18, 3.33079451882223809783e-17, -2.43127984654795469359e-16,
    1.71539128555513303061e-15, -1.16853328779934516808e-14, 7.67618549860493561688e-14,
    -4.85644678311192946090e-13, 2.95505266312963983461e-12, -1.72682629144155570723e-11,
    9.67580903537323691224e-11, -5.18979560163526290666e-10, 2.65982372468238665035e-9,
    -1.30002500998624804212e-8, 6.04699502254191894932e-8, -2.67079385394061173391e-7,
    1.11738753912010371815e-6, -4.41673835845875056359e-6, 1.64484480707288970893e-5,
    -5.75419501008210370398e-5, 1.88502885095841655729e-4, -5.76375574538582365885e-4,
    1.63947561694133579842e-3, -4.32430999505057594430e-3, 1.05464603945949983183e-2,
    -2.37374148058994688156e-2, 4.93052842396707084878e-2, -9.49010970480476444210e-2,
    1.71620901522208775349e-1, -3.04682672343198398683e-1, 6.76795274409476084995e-1,
)  # fmt: skip
_I0B = (
    -7.23318048787475395456e-18, -4.83050448594418207126e-18, 4.46562142029675999901e-17,
    3.46122286769746109310e-17, -2.82762398051658348494e-16, -3.42548561967721913462e-16,
    1.77256013305652638360e-15, 3.81168066935262242075e-15, -9.55484669882830764870e-15,
    -4.15056934728722208663e-14, 1.54008621752140982691e-14, 3.85277838274214270114e-13,
    7.18012445138366623367e-13, -1.79417853150680611778e-12, -1.32158118404477131188e-11,
    -3.14991652796324136454e-11, 1.18891471078464383424e-11, 4.94060238822496958910e-10,
    3.39623202570838634515e-9, 2.26666899049817806459e-8, 2.04891858946906374183e-7,
    2.89137052083475648297e-6, 6.88975834691682398426e-5, 3.36911647825569408990e-3,
    8.04490411014108831608e-1,
)  # fmt: skip


def _chbevl(y: np.ndarray, coefficients: tuple[float, ...]) -> np.ndarray:
    """Clenshaw's sum of a Chebyshev series, in Cephes' order of operations."""
    b0, b1, b2 = np.full_like(y, coefficients[0]), np.zeros_like(y), np.zeros_like(y)
    for c in coefficients[1:]:
        b2, b1 = b1, b0
        b0 = y * b1 - b2 + c
    return 0.5 * (b0 - b2)


def _libm_exp(x: np.ndarray) -> np.ndarray:
    # the C library's exp, as Cephes calls it: numpy's vectorised exp differs in the last bit
    return np.array([math.exp(v) for v in x.reshape(-1).tolist()]).reshape(x.shape)


def i0(x: np.ndarray | float) -> np.ndarray:
    """The modified Bessel function I0, equal bit for bit to scipy.special.i0 (Cephes)."""
    x = np.abs(np.asarray(x, dtype=np.float64))
    small = x <= 8.0
    out = np.empty_like(x)
    xs, xl = x[small], x[~small]
    out[small] = _libm_exp(xs) * _chbevl(xs / 2.0 - 2.0, _I0A)
    out[~small] = _libm_exp(xl) * _chbevl(32.0 / xl - 2.0, _I0B) / np.sqrt(xl)
    return out


def _hann(m: int, sym: bool) -> np.ndarray:
    """scipy.signal.windows.hann: general_cosine(m, [0.5, 0.5]); periodic (sym False) = m + 1 points cut."""
    if m <= 1:
        return np.ones(m)
    n = m if sym else m + 1
    fac = np.linspace(-np.pi, np.pi, n)
    w = np.zeros(n)
    for k, a in enumerate((0.5, 1.0 - 0.5)):
        w += a * np.cos(k * fac)
    return w if sym else w[:-1]


def _kaiser(m: int, beta: float) -> np.ndarray:
    """scipy.signal.windows.kaiser(m, beta, sym=True)."""
    if m <= 1:
        return np.ones(m)
    n = np.arange(0, m, dtype=np.float64)
    alpha = (m - 1) / 2.0
    return i0(beta * np.sqrt(1 - ((n - alpha) / alpha) ** 2.0)) / i0(beta)


def get_window(window: str | tuple[str, float], nx: int, fftbins: bool = True) -> np.ndarray:
    """scipy.signal.get_window for 'hann' and ('kaiser', beta) (fftbins True: periodic)."""
    if window == "hann":
        return _hann(nx, sym=not fftbins)
    if isinstance(window, tuple) and window[0] == "kaiser":
        if fftbins:
            return _kaiser(nx + 1, float(window[1]))[:-1] if nx > 1 else np.ones(nx)
        return _kaiser(nx, float(window[1]))
    raise ValueError(f"window {window!r} not available without scipy.signal")


def firwin(numtaps: int, cutoff: float, *, window: str | tuple[str, float] = "hamming") -> np.ndarray:
    """scipy.signal.firwin(numtaps, cutoff, window=window) for a low-pass (fs = 2, scaled to unit DC gain)."""
    c = float(cutoff)
    if not 0 < c < 1:
        raise ValueError(f"cutoff must be in (0, 1), got {cutoff}")
    alpha = 0.5 * (numtaps - 1)
    m = np.arange(0, numtaps, dtype=np.float64) - alpha
    h = 0
    h += c * np.sinc(c * m)
    h -= 0.0 * np.sinc(0.0 * m)
    h *= get_window(window, numtaps, fftbins=False)
    s = np.sum(h * np.cos(np.pi * m * 0.0))
    h /= s
    return h
