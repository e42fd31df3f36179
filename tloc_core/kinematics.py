"""Forward kinematics of Doggy's bat (Eq. 1-2, 14) from the chain of rotations.

All three joint axes meet in the pivot T_1^0, so there is no translation between
the joints (Eq. 1):

    f_kin(q) = T_1^0 + R_1^0(q1) R_2^1(q2) R_3^2(q3) T_EOF^3,
    R_1^0 = Rz(q1),  R_2^1 = Ry(q2),  R_3^2 = Rx(-q3)   (axis 3 is -x of frame 2).

Because every joint is a pure rotation about an axis through the pivot, the
Jacobian column of joint i is a_i × r, with a_i the joint's world axis and
r = f_kin(q) - T_1^0 (the lever arm from the pivot). Its time derivative is
written out the same way, so no finite difference or symbolic closed form is
needed; the paper's closed form (Eq. 2) is a test.

Shapes: every function broadcasts over leading axes; ``q`` and ``qd`` are
(..., 3) [rad], [rad/s]; positions (..., 3) [m]; Jacobians (..., 3, 3) [m/rad].
"""

from __future__ import annotations

import numpy as np

from .params import Robot

__all__ = [
    "rot_x",
    "rot_y",
    "rot_z",
    "frame_rotations",
    "joint_axes",
    "f_kin",
    "kin_jacobian",
    "kin_jacobian_dot",
    "f_vel",
]


def _rotation(angle: np.ndarray, i: int, j: int) -> np.ndarray:
    """Rotation about the axis orthogonal to the (i, j) plane, right-handed, (..., 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(np.shape(angle) + (3, 3))
    k = 3 - i - j
    R[..., k, k] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def rot_x(angle: np.ndarray) -> np.ndarray:
    """Rx(angle), (..., 3, 3)."""
    return _rotation(np.asarray(angle, dtype=float), 1, 2)


def rot_y(angle: np.ndarray) -> np.ndarray:
    """Ry(angle), (..., 3, 3)."""
    return _rotation(np.asarray(angle, dtype=float), 2, 0)


def rot_z(angle: np.ndarray) -> np.ndarray:
    """Rz(angle), (..., 3, 3)."""
    return _rotation(np.asarray(angle, dtype=float), 0, 1)


def _check_q(q: np.ndarray, name: str = "q") -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (3,):
        raise ValueError(f"{name}: expected shape (..., 3), got {q.shape}")
    return q


def frame_rotations(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World rotations of frames 1, 2, 3: (R_1^0, R_1^0 R_2^1, R_1^0 R_2^1 R_3^2), each (..., 3, 3)."""
    q = _check_q(q)
    R1 = rot_z(q[..., 0])
    R2 = R1 @ rot_y(q[..., 1])
    R3 = R2 @ rot_x(-q[..., 2])
    return R1, R2, R3


def joint_axes(q: np.ndarray) -> np.ndarray:
    """World joint axes a_1 = z, a_2 = R_1 y, a_3 = R_2 (-x), stacked as (..., 3 joints, 3)."""
    R1, R2, _ = frame_rotations(q)
    a1 = np.broadcast_to(np.array([0.0, 0.0, 1.0]), R1.shape[:-1])
    return np.stack([a1, R1[..., :, 1], -R2[..., :, 0]], axis=-2)


def f_kin(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Bat centre in world coordinates (Eq. 1), (..., 3) [m]."""
    _, _, R3 = frame_rotations(q)
    return robot.pivot_m + R3 @ robot.bat_offset_m


def kin_jacobian(robot: Robot, q: np.ndarray) -> np.ndarray:
    """∂f_kin/∂q, (..., 3, 3): column i is a_i × r, r the lever arm from the pivot."""
    a = joint_axes(q)
    r = f_kin(robot, q) - robot.pivot_m
    return np.swapaxes(np.cross(a, r[..., None, :]), -1, -2)


def kin_jacobian_dot(robot: Robot, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """d/dt ∂f_kin/∂q along q̇, (..., 3, 3).

    Column i: d(a_i × r)/dt = (ω_{i-1} × a_i) × r + a_i × (ω_3 × r), where ω_i is the
    angular velocity of body i (a_i is fixed in body i-1). Because ∂J_{:,j}/∂q_k is
    symmetric in j, k this also equals ∂(J q̇)/∂q, the q-block of ∂f_vel/∂x.
    """
    qd = _check_q(qd, "qd")
    a = joint_axes(q)
    r = f_kin(robot, q) - robot.pivot_m
    omega = np.cumsum(a * qd[..., :, None], axis=-2)  # ω_i, (..., 3 bodies, 3)
    omega_before = np.concatenate([np.zeros_like(omega[..., :1, :]), omega[..., :-1, :]], axis=-2)
    a_dot = np.cross(omega_before, a)
    r_dot = np.cross(omega[..., 2, :], r)
    columns = np.cross(a_dot, r[..., None, :]) + np.cross(a, r_dot[..., None, :])
    return np.swapaxes(columns, -1, -2)


def f_vel(robot: Robot, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Bat velocity (Eq. 14): ∂f_kin/∂q · q̇, (..., 3) [m/s]."""
    qd = _check_q(qd, "qd")
    return (kin_jacobian(robot, q) @ qd[..., None])[..., 0]
