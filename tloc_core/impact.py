"""The ball–bat impact (reference-ball.md): instantaneous, frictionless, along the contact normal n.

Only the link side takes part (the belts transmit no impulse in zero time), so
the bat's inertia along n is its effective mass

    m_eff(q, n) = 1 / (nᵀ J_p(q) M(q)⁻¹ J_p(q)ᵀ n),

with J_p the bat point's Jacobian (``kinematics.kin_jacobian``) and M the link
inertia matrix (Eq. 3). It is infinite for n along the rod: every joint turns
about an axis through the pivot, so J_pᵀ n = 0 when n ∥ p − pivot.

The impact law. With the ball centre b, the bat point p = f_kin(q), the normal
n = (b − p)/‖b − p‖ (from the bat to the ball), the bat velocity
v_bat = J_p q̇ and the normal relative velocity v_rel = (v_ball − v_bat)·n,
an approaching ball (v_rel < 0) receives the impulse j n with

    j = −(1 + e) v_rel / (1/m_b + 1/m_eff)              [N s],  j > 0,
    v_ball ← v_ball + (j / m_b) n,
    q̇ ← q̇ − M(q)⁻¹ J_p(q)ᵀ n j,                          (the bat receives −j n)
    q, θ, θ̇ unchanged.

So the momentum along n is conserved with the effective mass,
m_b Δv_ball·n + m_eff Δv_bat·n = 0, the normal relative velocity becomes −e
times what it was, the tangential velocities do not change, and the kinetic
energy lost is ½ μ (1 − e²) v_rel² with μ = 1/(1/m_b + 1/m_eff). With
m_eff = ∞ the bat is a wall: j = −(1 + e) m_b v_rel and q̇ does not change.

Pure numerics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .ball import Ball, Contact, check_ball_state
from .checks import check_state
from .dynamics import Model, _chain, _cross, _matvec, mass_matrix
from .params import Robot

__all__ = ["Impact", "apply_impact", "effective_mass_kg"]

# nᵀ J M⁻¹ Jᵀ n along the rod is rounding noise (~1e-34 kg⁻¹); any real direction gives > 1e-3 kg⁻¹.
_RIGID_MOBILITY_PER_KG = 1e-15


@dataclass(frozen=True)
class Impact:
    """One ball–bat impact (all vectors (3,), world frame).

    Attributes:
        normal: n, unit vector from the bat point to the ball centre.
        impulse_ns: j, the impulse on the ball along n [N s] (> 0).
        effective_mass_kg: m_eff(q, n) [kg] (inf when n is along the rod).
        ball_position_m: b, the ball centre at contact [m].
        bat_position_m: p(q), the bat point at contact [m].
        ball_velocity_before_mps, ball_velocity_after_mps: the ball's velocity [m/s].
        bat_velocity_before_mps, bat_velocity_after_mps: the bat point's velocity J_p q̇ [m/s].
        link_velocity_jump_radps: Δq̇ = −M⁻¹ J_pᵀ n j [rad/s].
    """

    normal: np.ndarray
    impulse_ns: float
    effective_mass_kg: float
    ball_position_m: np.ndarray
    bat_position_m: np.ndarray
    ball_velocity_before_mps: np.ndarray
    ball_velocity_after_mps: np.ndarray
    bat_velocity_before_mps: np.ndarray
    bat_velocity_after_mps: np.ndarray
    link_velocity_jump_radps: np.ndarray

    def __post_init__(self) -> None:
        for name in ("normal", "ball_position_m", "bat_position_m", "ball_velocity_before_mps",
                     "ball_velocity_after_mps", "bat_velocity_before_mps", "bat_velocity_after_mps",
                     "link_velocity_jump_radps"):
            array = np.array(getattr(self, name), dtype=float)
            array.setflags(write=False)
            object.__setattr__(self, name, array)


def _unit_normal(n: np.ndarray) -> np.ndarray:
    n = np.asarray(n, dtype=float)
    if n.shape != (3,) or not np.isfinite(n).all() or not np.isclose(n @ n, 1.0, atol=1e-9):
        raise ValueError(f"n: expected a unit 3-vector, got {n.tolist()}")
    return n


@njit(cache=True)
def _bat_kernel(q, pivot, offset, p_out, J_out):
    """p = f_kin(q) (3,) and J_p(q) (3, 3), column i a_i × r: kinematics.f_kin and kin_jacobian, compiled."""
    _, _, R3, a1, a2, a3 = _chain(q[0], q[1], q[2])
    r = _matvec(R3, (offset[0], offset[1], offset[2]))
    for i in range(3):
        p_out[i] = pivot[i] + r[i]
    for j, axis in enumerate((a1, a2, a3)):
        column = _cross(axis, r)
        for i in range(3):
            J_out[i, j] = column[i]


def _bat_point(robot: Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p (3,) [m], J_p (3, 3) [m/rad]) at a configuration q (3,) [rad]."""
    q = np.array(q, dtype=float)  # a writable copy: numba specialises its kernels on read-only arrays
    if q.shape != (3,) or not np.isfinite(q).all():
        raise ValueError(f"q: expected 3 finite angles [rad], got {q.tolist()}")
    p, J = np.empty(3), np.empty((3, 3))
    _bat_kernel(q, robot.pivot_m, robot.bat_offset_m, p, J)
    return p, J


def _mobility(model: Model, q: np.ndarray, J: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, float]:
    """(M⁻¹ J_pᵀ n (3,) [rad/(N s²)·s], 1/m_eff = nᵀ J_p M⁻¹ J_pᵀ n [1/kg]) at q for a unit n; 0 along the rod."""
    Jt_n = J.T @ n
    Minv_Jt_n = np.linalg.solve(mass_matrix(model, q), Jt_n)
    inverse_mass = float(Jt_n @ Minv_Jt_n)  # >= 0: M is positive definite
    return Minv_Jt_n, (0.0 if inverse_mass <= _RIGID_MOBILITY_PER_KG else inverse_mass)


def effective_mass_kg(robot: Robot, model: Model, q: np.ndarray, n: np.ndarray) -> float:
    """m_eff(q, n) [kg] for a configuration q (3,) [rad] and a unit normal n (3,); inf along the rod."""
    _, J = _bat_point(robot, q)
    _, inverse_mass = _mobility(model, q, J, _unit_normal(n))
    return np.inf if inverse_mass == 0.0 else 1.0 / inverse_mass


def apply_impact(
    robot: Robot, model: Model, *, ball: Ball, contact: Contact, x: np.ndarray, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, Impact] | None:
    """The impact law at the contact instant, or None if the ball does not approach the bat (v_rel >= 0).

    Args:
        robot: the robot's kinematics (bat point, Jacobian).
        model: the link inertia M(q) that takes the impulse (the plant's).
        ball: the ball (its mass m_b).
        contact: the restitution e.
        x: robot state (q, q̇, θ, θ̇) at contact, (12,).
        s: ball state (b, ḃ) at contact, (6,) [m, m/s]; b ≠ p(q).

    Returns:
        (robot state after (12,), ball state after (6,), the Impact record), or None.
    """
    x, s = check_state(x), check_ball_state(s)
    q, qd = x[0:3], x[3:6]
    (p, J), b = _bat_point(robot, q), s[0:3]
    distance = float(np.linalg.norm(b - p))
    if distance == 0.0:
        raise ValueError("s: the ball centre is at the bat point, the contact normal is undefined")
    n = (b - p) / distance
    Minv_Jt_n, inverse_mass = _mobility(model, q, J, n)
    v_bat = J @ qd
    v_rel = float((s[3:6] - v_bat) @ n)
    if v_rel >= 0.0:
        return None
    j = -(1.0 + contact.restitution) * v_rel / (1.0 / ball.mass_kg + inverse_mass)
    # A wall (m_eff = ∞) does not move; J_pᵀ n is rounding noise there, not a velocity change.
    jump = np.zeros(3) if inverse_mass == 0.0 else -Minv_Jt_n * j
    x_after, s_after = x.copy(), s.copy()
    x_after[3:6] += jump
    s_after[3:6] += (j / ball.mass_kg) * n
    record = Impact(
        normal=n, impulse_ns=j, effective_mass_kg=np.inf if inverse_mass == 0.0 else 1.0 / inverse_mass,
        ball_position_m=b, bat_position_m=p, ball_velocity_before_mps=s[3:6], ball_velocity_after_mps=s_after[3:6],
        bat_velocity_before_mps=v_bat, bat_velocity_after_mps=J @ x_after[3:6], link_velocity_jump_radps=jump,
    )
    return x_after, s_after, record
