"""scipy.fft's rfft / irfft over the last axis, without importing scipy.fft.

`import scipy.fft` costs 0.2-0.3 s (it pulls in scipy.special and scipy's array-API layer) for the
one compiled module the TDOA stage calls: pocketfft (`scipy/fft/_pocketfft/pypocketfft*.so`). That
module is loaded here by itself, under its own name (so a later `import scipy.fft` finds the same
extension) and called with exactly the arguments scipy.fft.rfft / irfft hand it (norm None, one
axis): the numbers are scipy.fft's bit for bit (tests/stages/test_fft.py). If it is not where this
scipy keeps it, scipy.fft itself is used.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["irfft", "rfft"]

_NAME = "scipy.fft._pocketfft.pypocketfft"
# pocketfft's normalisation codes as scipy.fft passes them for norm=None: none forward, 1/n backward
_FORWARD_NORM, _BACKWARD_NORM = 0, 2


def _load() -> Any:
    """The compiled pocketfft module, or None when this scipy keeps it elsewhere."""
    try:
        spec = importlib.util.find_spec("scipy")  # a top-level package: found, not imported
        folders = list(spec.submodule_search_locations or []) if spec else []
        for folder in folders:
            for suffix in importlib.machinery.EXTENSION_SUFFIXES:
                path = Path(folder) / "fft" / "_pocketfft" / f"pypocketfft{suffix}"
                if path.is_file():
                    loader = importlib.machinery.ExtensionFileLoader(_NAME, str(path))
                    module_spec = importlib.util.spec_from_file_location(_NAME, path, loader=loader)
                    if module_spec is None:
                        return None
                    module = importlib.util.module_from_spec(module_spec)
                    loader.exec_module(module)
                    return module if hasattr(module, "r2c") and hasattr(module, "c2r") else None
    except (ImportError, OSError):
        return None
    return None


_pocketfft: Any = None
_loaded = False


def _module() -> Any:
    global _pocketfft, _loaded
    if not _loaded:
        _pocketfft, _loaded = _load(), True
    return _pocketfft


def rfft(x: np.ndarray, workers: int = 1) -> np.ndarray:
    """scipy.fft.rfft(x, axis=-1, workers=workers) of a real float32/float64 array."""
    pocketfft = _module()
    if pocketfft is None:
        import scipy.fft

        return scipy.fft.rfft(x, axis=-1, workers=workers)
    return pocketfft.r2c(_aligned(x), (-1,), True, _FORWARD_NORM, None, workers)


def irfft(x: np.ndarray, n: int, workers: int = 1) -> np.ndarray:
    """scipy.fft.irfft(x, n=n, axis=-1, workers=workers) of a complex64/complex128 array."""
    pocketfft = _module()
    if pocketfft is None:
        import scipy.fft

        return scipy.fft.irfft(x, n=n, axis=-1, workers=workers)
    x = _aligned(x)
    bins = n // 2 + 1
    if x.shape[-1] != bins:  # zero-padded or truncated to n // 2 + 1 bins, as scipy.fft does
        z = np.zeros((*x.shape[:-1], bins), dtype=x.dtype)
        keep = min(bins, x.shape[-1])
        z[..., :keep] = x[..., :keep]
        x = z
    return pocketfft.c2r(x, (-1,), n, False, _BACKWARD_NORM, None, workers)


def _aligned(x: np.ndarray) -> np.ndarray:
    """x in native byte order and aligned (what scipy.fft's _asfarray hands pocketfft)."""
    if x.dtype.kind not in "fc" or x.dtype == np.float16:
        raise TypeError(f"expected a float32/64 or complex64/128 array, got {x.dtype}")
    return np.array(x, dtype=x.dtype.newbyteorder("="), copy=None if x.flags["ALIGNED"] else True)
