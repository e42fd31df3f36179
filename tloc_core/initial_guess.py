"""The first forecast of Algorithm 1 (initialGuess, Eq. 42-45).

1. For q1 swept over [−170°, 170°] in 5° steps, undo the hip rotation
   (Eq. 42) and solve the remaining two joints in closed form (Eq. 43).
2. Keep the candidate with the least joint motion from the current q (Eq. 44).
3. q̇_d = J(q_d)⁺ v_d, the minimum-norm joint velocity on the tangent plane (Eq. 45).
4. Linearisation points on the straight line from x(0) to x_d, with u* = 0.

Eq. 43 writes q2 = arctan(p_x/p_z); we use atan2 so that targets below the
pivot get the right quadrant, and unwrap each candidate angle to the
representative nearest the current joint angle (minimal motion, Eq. 44).
"""

from __future__ import annotations

import numpy as np

from .dynamics import Model, gravity_torques
from .kinematics import kin_jacobian, rot_z
from .params import Robot

__all__ = ["HIP_SWEEP_RAD", "inverse_kinematics", "desired_joint_state", "straight_line_forecast"]

HIP_SWEEP_RAD = np.deg2rad(np.arange(-170.0, 170.0 + 1e-9, 5.0))


def _nearest_branch(angle: np.ndarray, reference: float) -> np.ndarray:
    """angle + 2πk closest to reference."""
    return angle + 2.0 * np.pi * np.round((reference - angle) / (2.0 * np.pi))


def inverse_kinematics(robot: Robot, q1: np.ndarray, p: np.ndarray) -> np.ndarray:
    """q_invkin(q1, p) of Eq. 43 for each hip angle, (len(q1), 3) [rad].

    p off the sphere is projected radially onto it (the bat only reaches the
    sphere), which is where the final cost's distance is smallest.
    """
    q1 = np.atleast_1d(np.asarray(q1, dtype=float))
    r = np.asarray(p, dtype=float) - robot.pivot_m
    if np.linalg.norm(r) < 1e-12:
        raise ValueError(f"p: the pivot {robot.pivot_m.tolist()} itself has no bat direction, got p = {list(p)}")
    # Eq. 42: the target in hip coordinates, R_1^0(q1)^T r.
    r1 = np.einsum("kji,j->ki", rot_z(q1), r)
    q2 = np.arctan2(r1[:, 0], r1[:, 2])
    q3 = np.arcsin(np.clip(r1[:, 1] / np.linalg.norm(r1, axis=1), -1.0, 1.0))
    return np.stack([q1, q2, q3], axis=1)


def desired_joint_state(robot: Robot, p: np.ndarray, v: np.ndarray, q_now: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q_d, q̇_d): the least-motion inverse kinematics (Eq. 44) and J⁺ v (Eq. 45), each (3,)."""
    q_now = np.asarray(q_now, dtype=float)
    candidates = inverse_kinematics(robot, HIP_SWEEP_RAD, p)
    for j in range(3):
        candidates[:, j] = _nearest_branch(candidates[:, j], q_now[j])
    q_d = candidates[np.argmin(np.sum((candidates - q_now) ** 2, axis=1))]
    qd_d = np.linalg.pinv(kin_jacobian(robot, q_d)) @ np.asarray(v, dtype=float)
    return q_d, qd_d


def straight_line_forecast(
    robot: Robot, model: Model, x0: np.ndarray, p: np.ndarray, v: np.ndarray, N: int
) -> tuple[np.ndarray, np.ndarray]:
    """Linearisation points x*_n on the line from x(0) to x_d and u*_n = 0.

    x_d = (q_d, q̇_d, θ_d, q̇_d) with θ_d = q_d + K⁻¹ τ_g(q_d): the motors lead
    the joints by the static belt deflection that holds the bat against
    gravity, so the guess starts from a consistent spring state.

    Returns:
        (x* (N + 1, 12), u* (N, 3)).
    """
    q_d, qd_d = desired_joint_state(robot, p, v, x0[0:3])
    theta_d = q_d + gravity_torques(model, q_d) / model.K
    x_d = np.concatenate([q_d, qd_d, theta_d, qd_d])
    s = np.linspace(0.0, 1.0, N + 1)[:, None]
    return (1.0 - s) * x0 + s * x_d, np.zeros((N, 3))
