"""Input checks shared by the core's entry points: errors say what was expected and what came."""

from __future__ import annotations

import sys

import numpy as np

__all__ = ["all_finite", "check_state", "is_float64"]


def all_finite(a: np.ndarray) -> bool:
    """Whether every value of ``a`` is finite, for the checks that run every 1 ms tick.

    A float64 is inf or NaN only if its top byte (the sign and the exponent's top seven bits) is
    0x7F or 0xFF, which a finite one has only from 2**1009 up. So the top bytes (every eighth,
    little-endian) clear almost every small array without numpy's ufunc machinery: in the running
    stack, where each tick starts with cold caches, ``np.isfinite`` costs ten times its warm ~1 µs.
    Larger arrays (a gain schedule's), the rare small one they do not clear, and any other dtype,
    ``np.isfinite`` decides (with ``count_nonzero``: ``all`` is a Python wrapper).
    """
    if a.size <= _BYTE_CHECK_MAX and is_float64(a) and _LITTLE_ENDIAN:
        top = a.tobytes()[7::8]
        if top.translate(None, b"\xff\x7f") == top:  # no byte deleted: no top byte 0x7F or 0xFF
            return True
    return np.count_nonzero(np.isfinite(a)) == a.size


_FLOAT64 = np.dtype(np.float64)  # the native one


def is_float64(a: np.ndarray) -> bool:
    """Whether ``a``'s dtype is the native float64.

    numpy's own float64 arrays carry the one ``np.dtype(np.float64)``, tested by identity (a dtype's ``==``
    costs more than the rest of a 1 ms tick's check); arrays returned by numba's *cached* kernels carry an
    equal copy that numba unpickled from its cache (the plant's state every tick), which ``==`` accepts.
    A non-native byte order is not equal.
    """
    return a.dtype is _FLOAT64 or a.dtype == _FLOAT64


_LITTLE_ENDIAN = sys.byteorder == "little"
_BYTE_CHECK_MAX = 64  # values: the 1 kHz messages' arrays have 3-18; past a few hundred numpy is faster warm


def check_state(x: np.ndarray, name: str = "x") -> np.ndarray:
    """x as a float array of shape (12,) = (q, q̇, θ, θ̇), all finite, or a ValueError."""
    if type(x) is not np.ndarray or not is_float64(x):  # asarray would return such an x as it is, later
        x = np.asarray(x, dtype=float)
    if x.shape != (12,):
        raise ValueError(f"{name}: expected shape (12,) = (q, q̇, θ, θ̇), got {x.shape}")
    if not all_finite(x):
        raise ValueError(f"{name}: expected finite values, got {x.tolist()}")
    return x
