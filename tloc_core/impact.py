"""The ball–bat impact (reference-ball.md): instantaneous, frictionless, along the contact normal n.

Only the link side takes part (the belts transmit no impulse in zero time), so
the bat's inertia along n is its effective mass

    m_eff(q, n) = 1 / (nᵀ J_p(q) M(q)⁻¹ J_p(q)ᵀ n),

with J_p the bat point's Jacobian (``kinematics.kin_jacobian``) and M the link
inertia matrix (Eq. 3). It is infinite for n along the rod: every joint turns
about an axis through the pivot, so J_pᵀ n = 0 when n ∥ p − pivot.

Pure numerics.
"""

from __future__ import annotations

import numpy as np

from .dynamics import Model, mass_matrix
from .kinematics import kin_jacobian
from .params import Robot

__all__ = ["effective_mass_kg"]


def effective_mass_kg(robot: Robot, model: Model, q: np.ndarray, n: np.ndarray) -> float:
    """m_eff(q, n) [kg] for a configuration q (3,) [rad] and a unit normal n (3,); inf along the rod."""
    n = np.asarray(n, dtype=float)
    if n.shape != (3,) or not np.isfinite(n).all() or not np.isclose(n @ n, 1.0, atol=1e-9):
        raise ValueError(f"n: expected a unit 3-vector, got {n.tolist()}")
    Jt_n = kin_jacobian(robot, q).T @ n
    mobility = float(Jt_n @ np.linalg.solve(mass_matrix(model, q), Jt_n))  # nᵀ J M⁻¹ Jᵀ n >= 0
    # Along the rod the mobility is rounding noise (~1e-34 kg⁻¹); any real direction gives > 1e-3 kg⁻¹.
    return np.inf if mobility <= 1e-15 else 1.0 / mobility
