"""Input checks shared by the core's entry points: errors say what was expected and what came."""

from __future__ import annotations

import numpy as np

__all__ = ["all_finite", "check_state"]


def all_finite(a: np.ndarray) -> bool:
    """Whether every value of ``a`` is finite: ``np.isfinite(a).all()`` at half the cost (``all``
    is a Python wrapper; count_nonzero is not), for the checks that run every 1 ms tick."""
    return np.count_nonzero(np.isfinite(a)) == a.size


def check_state(x: np.ndarray, name: str = "x") -> np.ndarray:
    """x as a float array of shape (12,) = (q, q̇, θ, θ̇), all finite, or a ValueError."""
    x = np.asarray(x, dtype=float)
    if x.shape != (12,):
        raise ValueError(f"{name}: expected shape (12,) = (q, q̇, θ, θ̇), got {x.shape}")
    if not all_finite(x):
        raise ValueError(f"{name}: expected finite values, got {x.tolist()}")
    return x
