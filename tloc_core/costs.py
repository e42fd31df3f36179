"""The cost of Eq. 12, linearised into the affine-quadratic form of the DP (Eq. 25-34).

With x̄ = (x, 1) ∈ R¹³:

    final     cost_f(x) = f_pv(x)ᵀ W_f f_pv(x),  f_pv = (f_kin(q) − p, f_vel(q, q̇) − v),
              W_f = diag(q_p I, q_v I)                                    (Eq. 25)
              linearised at x*:  f_pv ≈ J̄_f x̄,  J̄_f = (J_f, f_pv(x*) − J_f x*)   (Eq. 26-27)
              Q̄_f = J̄_fᵀ W_f J̄_f                                          (Eq. 28-29)
    vibration cost_vib(x) = q_vib |q̇ − θ̇|²: f_vib is linear, so its affine
              column is zero and Q̄ = J̄ᵀ W J̄ is exact                      (Eq. 30-33)
    torque    R = r_τ I                                                   (Eq. 34)

The running costs are summed once per DP step, as Eq. 39 writes them (the
weights' units, r_τ in (N m)⁻² and q_vib in s², make each term dimensionless per
step). ``running_cost_scale`` lets a caller multiply them by T_s instead, turning
the sum into the continuous integral of Eq. 11-12; docs/model-and-verification.md reports what that
changes.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .checks import check_state
from .dynamics import _add, _chain, _cross, _matvec, _scale
from .kinematics import f_kin, f_vel, kin_jacobian, kin_jacobian_dot
from .params import Robot, Weights

__all__ = [
    "final_residual", "final_residual_jacobian", "final_residual_and_jacobian", "linearise_final_cost", "vibration_cost",
    "torque_cost", "final_cost",
]

AUG_DIM = 13  # x̄ = (x, 1)


def final_residual(robot: Robot, x: np.ndarray, p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """f_pv(x, p, v) = (f_kin(q) − p, f_vel(q, q̇) − v), (6,) [m, m/s] (Eq. 25)."""
    x = check_state(x)
    q, qd = x[0:3], x[3:6]
    return np.concatenate([f_kin(robot, q) - p, f_vel(robot, q, qd) - v])


def final_residual_jacobian(robot: Robot, x: np.ndarray) -> np.ndarray:
    """J_f = ∂f_pv/∂x, (6, 12): [[J, 0, 0, 0], [J̇ = ∂(J q̇)/∂q, J, 0, 0]]."""
    x = check_state(x)
    q, qd = x[0:3], x[3:6]
    J = kin_jacobian(robot, q)
    Jf = np.zeros((6, 12))
    Jf[0:3, 0:3] = J
    Jf[3:6, 0:3] = kin_jacobian_dot(robot, q, qd)
    Jf[3:6, 3:6] = J
    return Jf


def final_residual_and_jacobian(robot: Robot, x: np.ndarray, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """f_pv (6,) and J_f (6, 12) at one state, compiled: final_residual and final_residual_jacobian in one pass.

    The numpy versions work on stacks of states, and on a single one their
    small-array calls cost ~0.25 ms per optimiser update (in its critical path); this ~3 µs.
    Tested against them.
    """
    # Copies: a read-only or strided array (a decoded goal's p, a row of a forecast) would make numba
    # compile the kernel once more, mid-run.
    x, p, v = (np.array(a, dtype=float) for a in (check_state(x), p, v))
    residual, jacobian = np.empty(6), np.zeros((6, 12))
    _final_residual_kernel(x, robot.pivot_m, robot.bat_offset_m, p, v, residual, jacobian)
    return residual, jacobian


@njit(cache=True)
def _final_residual_kernel(x, pivot, offset, p, v, residual, jacobian):
    """Fill residual (6,) and the non-zero blocks of jacobian (6, 12); same formulas as the numpy versions:
    column j of J is a_j × r, of J̇ (ω_{j-1} × a_j) × r + a_j × (ω_3 × r), with ω_0 = 0."""
    _, _, R3, a1, a2, a3 = _chain(x[0], x[1], x[2])
    r = _matvec(R3, (offset[0], offset[1], offset[2]))
    w1 = _scale(a1, x[3])
    w2 = _add(w1, _scale(a2, x[4]))
    w3 = _add(w2, _scale(a3, x[5]))
    r_dot = _cross(w3, r)  # the bat's velocity, f_vel
    axes = (a1, a2, a3)
    before = ((0.0, 0.0, 0.0), w1, w2)  # the angular velocity of the body each axis is fixed in
    for i in range(3):
        residual[i] = pivot[i] + r[i] - p[i]
        residual[3 + i] = r_dot[i] - v[i]
    for j in range(3):
        column = _cross(axes[j], r)
        column_dot = _add(_cross(_cross(before[j], axes[j]), r), _cross(axes[j], r_dot))
        for i in range(3):
            jacobian[i, j] = column[i]
            jacobian[3 + i, j] = column_dot[i]
            jacobian[3 + i, 3 + j] = column[i]


def final_cost(robot: Robot, x: np.ndarray, p: np.ndarray, v: np.ndarray, weights: Weights) -> float:
    """The nonlinear final cost q_p |f_kin − p|² + q_v |f_vel − v|² (Eq. 13, 15, 25)."""
    r = final_residual(robot, x, p, v)
    return float(weights.q_p * r[:3] @ r[:3] + weights.q_v * r[3:] @ r[3:])


def linearise_final_cost(robot: Robot, x_star: np.ndarray, p: np.ndarray, v: np.ndarray, weights: Weights) -> np.ndarray:
    """Q̄_f of Eq. 28, (13, 13): the final cost linearised around the forecast's last state x*_N.

    This is the paper's lineariseFpv (Algorithm 1, line 7).
    """
    x, p, v = (np.array(a, dtype=float) for a in (check_state(x_star, "x_star"), p, v))  # copies: see above
    Q_f = np.empty((13, 13))
    _final_cost_kernel(x, robot.pivot_m, robot.bat_offset_m, p, v, float(weights.q_p), float(weights.q_v), Q_f)
    return Q_f


@njit(cache=True)
def _final_cost_kernel(x, pivot, offset, p, v, q_p, q_v, Q_f):
    """Q̄_f = J̄_fᵀ W_f J̄_f (13, 13) with J̄_f = [J_f, f_pv − J_f x] (Eq. 26-28), W_f = diag(q_p I, q_v I).

    Compiled, as the residual it starts from: in numpy its dozen small-array calls were a tenth of the
    DP part of an update. The upper triangle is computed and mirrored, so Q̄_f is exactly symmetric
    (the DP relies on it).
    """
    residual, J = np.empty(6), np.zeros((6, 12))
    _final_residual_kernel(x, pivot, offset, p, v, residual, J)
    J_bar = np.empty((6, 13))
    for r in range(6):
        w = math.sqrt(q_p if r < 3 else q_v)  # W_f^½ J̄_f
        c = residual[r]
        for j in range(12):
            c -= J[r, j] * x[j]
            J_bar[r, j] = w * J[r, j]
        J_bar[r, 12] = w * c  # Eq. 26
    for i in range(13):
        for j in range(i, 13):
            s = 0.0
            for r in range(6):
                s += J_bar[r, i] * J_bar[r, j]
            Q_f[i, j] = s
            Q_f[j, i] = s


def vibration_cost(weights: Weights, *, scale: float = 1.0) -> np.ndarray:
    """Q̄ of Eq. 32, (13, 13): q_vib |q̇ − θ̇|² on the augmented state, times ``scale``."""
    J = np.zeros((3, AUG_DIM))
    J[:, 3:6] = np.eye(3)
    J[:, 9:12] = -np.eye(3)
    return scale * weights.q_vib * (J.T @ J)


def torque_cost(weights: Weights, *, scale: float = 1.0) -> np.ndarray:
    """R = r_τ I (Eq. 34), (3, 3), times ``scale``."""
    return scale * weights.r_tau * np.eye(3)
