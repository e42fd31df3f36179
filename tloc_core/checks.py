"""Input checks shared by the core's entry points: errors say what was expected and what came."""

from __future__ import annotations

import numpy as np

__all__ = ["check_state"]


def check_state(x: np.ndarray, name: str = "x") -> np.ndarray:
    """x as a float array of shape (12,) = (q, q̇, θ, θ̇), all finite, or a ValueError."""
    x = np.asarray(x, dtype=float)
    if x.shape != (12,):
        raise ValueError(f"{name}: expected shape (12,) = (q, q̇, θ, θ̇), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: expected finite values, got {x.tolist()}")
    return x
