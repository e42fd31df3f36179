"""Rigid-body and flexible-joint dynamics of Doggy (Eq. 3-10), with exact derivatives.

Rigid part (Eq. 3):  M(q) q̈ + c(q, q̇) + τ_g(q) = τ.

Every joint of Doggy rotates about an axis through the fixed pivot, so each body
is a rigid body turning about a fixed point. In Featherstone's spatial algebra,
expressed at the pivot, every spatial velocity then has a zero linear part and
the joint forces' linear parts pass through the pivot where they do no work:
the recursive Newton-Euler algorithm (RNEA) and the composite-rigid-body
algorithm (CRBA) reduce exactly to their angular (3-D) halves:

    forward   ω_i = ω_{i-1} + a_i q̇_i
              α_i = α_{i-1} + a_i q̈_i + ω_{i-1} × a_i q̇_i      (a_i fixed in body i-1)
    moments   n_i = I_i α_i + ω_i × I_i ω_i − (m_i c_i) × g      (about the pivot)
    backward  f_i = n_i + f_{i+1},   τ_i = a_i · f_i
    CRBA      M_ij = a_i · (Σ_{k ≥ max(i,j)} I_k) a_j

with I_i the body's inertia about the pivot and m_i c_i its first moment of mass.

f_dyn, M and τ evaluate these in body frames (Featherstone's choice): every
vector of body i is carried in body i's own axes, where I_i = I_i^o and m_i c_i
are the constants of the Model, the axes are constant in the bodies they turn
(a1 = e_z, a2 = e_y, a3 = −e_x), and carrying a vector from one body to the
next is one elementary rotation (Rz(q1), Ry(q2), Rx(−q3) of Eq. 1: four
products). The CRBA term of body k is a_i^(k)ᵀ I_k^o a_j^(k) with the earlier
axes seen from body k (a1^(2) = (−s2, 0, c2), a1^(3) = Rx(q3) a1^(2),
a2^(3) = (0, c3, s3)), and gravity enters each body as g^(i), so no world
inertia R_i I_i^o R_iᵀ is formed: about 140 products for M and the bias, where
the world-frame form needs about 430 (most of them in R_i I_i^o R_iᵀ).

Flexible joints (Eq. 4-10), state x = (q, q̇, θ, θ̇) ∈ R¹², input u ∈ R³:

    M(q) q̈ + c + τ_g + K(q − θ) + D(q̇ − θ̇) = 0
    B θ̈ + K(θ − q) + D(θ̇ − q̇) = u + τ_motor

(τ_motor: any extra motor-side torque — a disturbance or friction in the plant;
zero in the controller's model.)

Derivatives are exact: the tangent of every line of the body-frame RNEA is
propagated alongside it (forward-mode differentiation written out by hand; in
body frames q moves only the elementary rotations, see _rnea_tangent), and the forward-dynamics
Jacobian uses ∂q̈/∂(q, q̇) = −M⁻¹ ∂ID(q, q̇, q̈)/∂(q, q̇) at the current q̈
(Carpentier & Mansard's identity), so no finite difference is in the hot path.

The kernels are compiled with numba: one linearisation of the whole forecast
(N = 500 points) must fit in a fraction of a millisecond. Public functions take
arrays with any leading (time) axes, e.g. x of shape (N, 12).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .checks import all_finite
from .params import Robot

__all__ = [
    "Model",
    "mass_matrix",
    "inverse_dynamics",
    "inverse_dynamics_jacobians",
    "bias_torques",
    "gravity_torques",
    "potential_energy",
    "energy",
    "f_dyn",
    "f_dyn_jacobians",
    "STATE_DIM",
    "INPUT_DIM",
]

STATE_DIM = 12
INPUT_DIM = 3


@dataclass(frozen=True)
class Model:
    """The arrays the compiled kernels need, built once from a Robot.

    Attributes:
        inertia: I_i^o, inertia of body i about the pivot in its own frame, (3, 3, 3) [kg m^2].
        mass_com: m_i c_i, first moment of mass of body i in its own frame, (3, 3) [kg m].
        gravity: gravity vector in world coordinates, (3,) [m/s^2].
        B: motor inertia, joint side, diagonal, (3,) [kg m^2].
        K: belt stiffness, diagonal, (3,) [N m/rad].
        D: belt damping, diagonal, (3,) [N m s/rad].
    """

    inertia: np.ndarray
    mass_com: np.ndarray
    gravity: np.ndarray
    B: np.ndarray
    K: np.ndarray
    D: np.ndarray

    @classmethod
    def from_robot(cls, robot: Robot) -> Model:
        arrays = dict(
            inertia=np.stack([b.inertia_about_pivot() for b in robot.bodies]),
            mass_com=np.stack([b.mass_kg * b.com_m for b in robot.bodies]),
            gravity=np.array([0.0, 0.0, -robot.gravity_mps2]),
            B=np.array(robot.motor_inertia_kgm2, dtype=float),
            K=np.array(robot.stiffness_nm_per_rad, dtype=float),
            D=np.array(robot.damping_nms_per_rad, dtype=float),
        )
        for a in arrays.values():
            a.setflags(write=False)
        return cls(**arrays)


# --------------------------------------------------------------------------- #
# 3-vector and 3x3 helpers on tuples: numba keeps them in registers, so the
# kernels below allocate nothing per point.

# The point functions of f_dyn and its Jacobian are inlined by numba into every
# kernel that calls them (inline="always"): numba compiles each @njit function on
# its own and LLVM left the larger ones as calls, so values a caller does not use
# (the RNEA's intermediates in f_dyn) were still computed and nothing was scheduled
# across the calls. Inlined, one f_dyn evaluation measured 0.09 µs instead of 0.16.
_inlined = njit(cache=True, inline="always")


@njit(cache=True)
def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(cache=True)
def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@njit(cache=True)
def _scale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


@njit(cache=True)
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True)
def _matvec(M, v):
    return (_dot(M[0], v), _dot(M[1], v), _dot(M[2], v))


@njit(cache=True)
def _col(M, j):
    return (M[0][j], M[1][j], M[2][j])


@njit(cache=True)
def _matmul(A, B):
    c0, c1, c2 = _col(B, 0), _col(B, 1), _col(B, 2)
    return (
        (_dot(A[0], c0), _dot(A[0], c1), _dot(A[0], c2)),
        (_dot(A[1], c0), _dot(A[1], c1), _dot(A[1], c2)),
        (_dot(A[2], c0), _dot(A[2], c1), _dot(A[2], c2)),
    )


@njit(cache=True)
def _as_mat(a):
    return ((a[0, 0], a[0, 1], a[0, 2]), (a[1, 0], a[1, 1], a[1, 2]), (a[2, 0], a[2, 1], a[2, 2]))


@njit(cache=True)
def _as_vec(a):
    return (a[0], a[1], a[2])


@_inlined
def _solve_spd(M, b):
    """M⁻¹ b for a symmetric positive definite 3x3 M (adjugate; exact enough for 3x3)."""
    a, b_, c = M[0][0], M[0][1], M[0][2]
    e, f, i = M[1][1], M[1][2], M[2][2]
    A = e * i - f * f
    Bc = c * f - b_ * i
    C = b_ * f - c * e
    E = a * i - c * c
    F = b_ * c - a * f
    I = a * e - b_ * b_
    inv_det = 1.0 / (a * A + b_ * Bc + c * C)
    return (
        (A * b[0] + Bc * b[1] + C * b[2]) * inv_det,
        (Bc * b[0] + E * b[1] + F * b[2]) * inv_det,
        (C * b[0] + F * b[1] + I * b[2]) * inv_det,
    )


# --------------------------------------------------------------------------- #
# Body-frame recursion (what f_dyn, M and τ use). Every vector is carried in
# the frame of its body, where I_i^o and m_i c_i are constant, and one frame
# turns into the next by one elementary rotation (Eq. 1; 4 products a vector):
#     v^(1) = Rz(q1)ᵀ v^(0),  v^(2) = Ry(q2)ᵀ v^(1),  v^(3) = Rx(−q3)ᵀ v^(2) = Rx(q3) v^(2).
# The joint axes are constant in the bodies they turn: a1^(1) = e_z,
# a2^(2) = e_y, a3^(3) = −e_x. ``cs`` is (c1, s1, c2, s2, c3, s3), c_i = cos q_i.

@_inlined
def _joint_cs(q0, q1, q2):
    """(cos q1, sin q1, cos q2, sin q2, cos q3, sin q3) of the joint angles (the paper's 1-based q)."""
    return (np.cos(q0), np.sin(q0), np.cos(q1), np.sin(q1), np.cos(q2), np.sin(q2))


@njit(cache=True)
def _rz_t(c, s, v):
    """Rz(φ)ᵀ v, (c, s) = (cos φ, sin φ)."""
    return (c * v[0] + s * v[1], c * v[1] - s * v[0], v[2])


@njit(cache=True)
def _ry_t(c, s, v):
    """Ry(φ)ᵀ v."""
    return (c * v[0] - s * v[2], v[1], s * v[0] + c * v[2])


@njit(cache=True)
def _rx(c, s, v):
    """Rx(φ) v."""
    return (v[0], c * v[1] - s * v[2], s * v[1] + c * v[2])


@njit(cache=True)
def _rx_t(c, s, v):
    """Rx(φ)ᵀ v."""
    return (v[0], c * v[1] + s * v[2], c * v[2] - s * v[1])


@_inlined
def _body_velocities(cs, qd, qdd):
    """ω_i^(i), α_i^(i) of bodies 2 and 3 in their own frames; body 1 has ω_1 = q̇1 e_z, α_1 = q̈1 e_z.

    The forward recursion of the module docstring, ω_i = ω_{i−1} + a_i q̇_i and
    α_i = α_{i−1} + a_i q̈_i + ω_i × a_i q̇_i (ω_{i−1} × a_i = ω_i × a_i), each term carried into frame i.
    """
    c2, s2, c3, s3 = cs[2], cs[3], cs[4], cs[5]
    w2 = (-s2 * qd[0], qd[1], c2 * qd[0])
    al2 = (-s2 * qdd[0] - w2[2] * qd[1], qdd[1], c2 * qdd[0] + w2[0] * qd[1])  # ω2 × e_y = (−ω_z, 0, ω_x)
    w3 = _rx(c3, s3, w2)
    w3 = (w3[0] - qd[2], w3[1], w3[2])
    al3 = _rx(c3, s3, al2)
    al3 = (al3[0] - qdd[2], al3[1] - w3[2] * qd[2], al3[2] + w3[1] * qd[2])  # ω3 × (−e_x) = (0, −ω_z, ω_y)
    return w2, al2, w3, al3


@_inlined
def _body_gravity(cs, g):
    """g^(1), g^(2), g^(3): the gravity vector in the frames of the three bodies."""
    g1 = _rz_t(cs[0], cs[1], g)
    g2 = _ry_t(cs[2], cs[3], g1)
    return g1, g2, _rx(cs[4], cs[5], g2)


@_inlined
def _mass_matrix_body(cs, inertia):
    """M(q) (Eq. 3) by the CRBA in body frames: M_ij = Σ_{k ≥ max(i,j)} a_i^(k)ᵀ I_k^o a_j^(k).

    The axes seen from the later bodies: a1^(2) = (−s2, 0, c2), a1^(3) = Rx(q3) a1^(2)
    = (−s2, −s3 c2, c3 c2), a2^(3) = (0, c3, s3); I_k^o is symmetric (M_ji = M_ij).
    """
    c2, s2, c3, s3 = cs[2], cs[3], cs[4], cs[5]
    I2, I3 = _as_mat(inertia[1]), _as_mat(inertia[2])
    a13 = (-s2, -s3 * c2, c3 * c2)
    p = _sub(_scale(_col(I2, 2), c2), _scale(_col(I2, 0), s2))  # I2 a1^(2)
    u = _matvec(I3, a13)  # I3 a1^(3)
    v = _add(_scale(_col(I3, 1), c3), _scale(_col(I3, 2), s3))  # I3 a2^(3)
    w = _col(I3, 0)  # −I3 a3^(3)
    m11 = inertia[0, 2, 2] + (c2 * p[2] - s2 * p[0]) + _dot(a13, u)
    m12 = (c2 * I2[2][1] - s2 * I2[0][1]) + _dot(a13, v)
    m13 = -_dot(a13, w)
    m22 = I2[1][1] + (c3 * v[1] + s3 * v[2])
    m23 = -(c3 * w[1] + s3 * w[2])
    m33 = I3[0][0]
    return ((m11, m12, m13), (m12, m22, m23), (m13, m23, m33))


@_inlined
def _moment(I, h, g, w, Iw, al):
    """n = I α + ω × I ω − h × g: moment about the pivot that moves one body (Iw = I ω)."""
    return _sub(_add(_matvec(I, al), _cross(w, Iw)), _cross(h, g))


@_inlined
def _rnea_body(cs, inertia, mass_com, g, qd, qdd):
    """τ = M q̈ + c + τ_g (Eq. 3) by the RNEA in body frames, and the values its tangent reuses.

    n_i = I_i^o α_i + ω_i × I_i^o ω_i − (m_i c_i) × g^(i) about the pivot, f_i = n_i + f_{i+1}
    with f_{i+1} carried into frame i, τ_i = a_i^(i) · f_i: τ1 = f_1z, τ2 = f_2y, τ3 = −f_3x.
    Body 1 turns about e_z alone, so only the z part of its moment counts, and (ω1 × I1 ω1)_z = 0.

    Returns:
        τ, and (ω2, α2, ω3, α3, g^(1), g^(2), g^(3), I2 ω2, I3 ω3, f2, f3 in frame 2), all in body frames.
    """
    w2, al2, w3, al3 = _body_velocities(cs, qd, qdd)
    g1, g2, g3 = _body_gravity(cs, g)
    I2, I3 = _as_mat(inertia[1]), _as_mat(inertia[2])
    Iw2, Iw3 = _matvec(I2, w2), _matvec(I3, w3)
    f3 = _moment(I3, _as_vec(mass_com[2]), g3, w3, Iw3, al3)
    f3_in_2 = _rx_t(cs[4], cs[5], f3)
    f2 = _add(_moment(I2, _as_vec(mass_com[1]), g2, w2, Iw2, al2), f3_in_2)
    n1z = inertia[0, 2, 2] * qdd[0] - (mass_com[0, 0] * g1[1] - mass_com[0, 1] * g1[0])
    tau = (n1z + (cs[2] * f2[2] - cs[3] * f2[0]), f2[1], -f3[0])  # f_1z = n_1z + (Ry(q2) f2)_z
    return tau, (w2, al2, w3, al3, g1, g2, g3, Iw2, Iw3, f2, f3_in_2)


@_inlined
def _moment_tangent(I, h, w, Iw, dw, dal, dg):
    """δn = I δα + δω × I ω + ω × I δω − h × δg: the tangent of _moment in a body frame (I, h constant)."""
    return _sub(_add(_matvec(I, dal), _add(_cross(dw, Iw), _cross(w, _matvec(I, dw)))), _cross(h, dg))


@_inlined
def _rnea_tangent(cs, inertia, mass_com, qd, qdd, rnea, dq, dqd):
    """δτ of the body-frame RNEA along (δq, δq̇) with δq̈ = 0: forward-mode differentiation.

    In body frames q enters only through the elementary rotations: turning joint i
    by δq_i changes a vector carried into frame i, E_iᵀ v, by (E_iᵀ v) × a_i δq_i, and
    a force carried out of it, E_i f, by a_i × (E_i f) δq_i; I_i^o and m_i c_i stay.
    Tangent of each line of _body_velocities and _rnea_body:
        δω_i = E_iᵀ δω_{i−1} + (ω_i × a_i) δq_i + a_i δq̇_i
        δα_i = E_iᵀ δα_{i−1} + (ᾱ_i × a_i) δq_i + (δω_i × a_i) q̇_i + (ω_i × a_i) δq̇_i,  ᾱ_i = E_iᵀ α_{i−1}
        δg_i = E_iᵀ δg_{i−1} + (g_i × a_i) δq_i
        δf_i = δn_i + E_{i+1} δf_{i+1} + a_{i+1} × (E_{i+1} f_{i+1}) δq_{i+1},  δτ_i = a_i · δf_i

    Args:
        rnea: the second value _rnea_body returned at (q, q̇, q̈).
    """
    c2, s2, c3, s3 = cs[2], cs[3], cs[4], cs[5]
    w2, al2, w3, _, g1, g2, g3, Iw2, Iw3, f2, f3_in_2 = rnea
    dg1 = (g1[1] * dq[0], -g1[0] * dq[0], 0.0)  # g1 × e_z
    # Body 2, a2 = e_y, v × e_y = (−v_z, 0, v_x); ᾱ2 = q̈1 (−s2, 0, c2).
    dw2 = (-s2 * dqd[0] - w2[2] * dq[1], dqd[1], c2 * dqd[0] + w2[0] * dq[1])
    dal2 = (-c2 * qdd[0] * dq[1] - dw2[2] * qd[1] - w2[2] * dqd[1], 0.0,
            -s2 * qdd[0] * dq[1] + dw2[0] * qd[1] + w2[0] * dqd[1])
    dg2 = _ry_t(c2, s2, dg1)
    dg2 = (dg2[0] - g2[2] * dq[1], dg2[1], dg2[2] + g2[0] * dq[1])
    # Body 3, a3 = −e_x, v × (−e_x) = (0, −v_z, v_y); ᾱ3 = Rx(q3) α2.
    dw3 = _rx(c3, s3, dw2)
    dw3 = (dw3[0] - dqd[2], dw3[1] - w3[2] * dq[2], dw3[2] + w3[1] * dq[2])
    ab3 = _rx(c3, s3, al2)
    dal3 = _rx(c3, s3, dal2)
    dal3 = (dal3[0], dal3[1] - ab3[2] * dq[2] - dw3[2] * qd[2] - w3[2] * dqd[2],
            dal3[2] + ab3[1] * dq[2] + dw3[1] * qd[2] + w3[1] * dqd[2])
    dg3 = _rx(c3, s3, dg2)
    dg3 = (dg3[0], dg3[1] - g3[2] * dq[2], dg3[2] + g3[1] * dq[2])
    # Backward: (−e_x) × F = (0, F_z, −F_y), (e_y × F)_z = −F_x.
    df3 = _moment_tangent(_as_mat(inertia[2]), _as_vec(mass_com[2]), w3, Iw3, dw3, dal3, dg3)
    df2 = _add(_moment_tangent(_as_mat(inertia[1]), _as_vec(mass_com[1]), w2, Iw2, dw2, dal2, dg2), _rx_t(c3, s3, df3))
    df2 = (df2[0], df2[1] + f3_in_2[2] * dq[2], df2[2] - f3_in_2[1] * dq[2])
    dn1z = -(mass_com[0, 0] * dg1[1] - mass_com[0, 1] * dg1[0])  # δω1, δα1 along e_z add nothing to n_1z
    df1z = dn1z + (c2 * df2[2] - s2 * df2[0]) - (c2 * f2[0] + s2 * f2[2]) * dq[1]
    return (df1z, df2[1], -df3[0])


@njit(cache=True)
def _unit(k):
    return (1.0 if k == 0 else 0.0, 1.0 if k == 1 else 0.0, 1.0 if k == 2 else 0.0)


# --------------------------------------------------------------------------- #
# World rotations of the kinematic chain (Eq. 1): the bat's pose and the joint
# axes in world coordinates, for the costs, the impact and the plant's bat motion.

@njit(cache=True)
def _chain(q0, q1, q2):
    """World rotations of the three bodies and the world joint axes a_i."""
    c, s = np.cos(q0), np.sin(q0)
    R1 = ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))  # Rz(q1)
    c, s = np.cos(q1), np.sin(q1)
    R2 = _matmul(R1, ((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c)))  # · Ry(q2)
    c, s = np.cos(-q2), np.sin(-q2)
    R3 = _matmul(R2, ((1.0, 0.0, 0.0), (0.0, c, -s), (0.0, s, c)))  # · Rx(-q3)
    a1 = (0.0, 0.0, 1.0)
    a2 = _col(R1, 1)
    a3 = _scale(_col(R2, 0), -1.0)
    return R1, R2, R3, a1, a2, a3


# --------------------------------------------------------------------------- #
# Kernels over stacked points (P, ...).

@njit(cache=True)
def _rigid_kernel(q, qd, qdd, inertia, mass_com, g, want_jacobians, M_out, tau_out, dq_out, dqd_out):
    zero = (0.0, 0.0, 0.0)
    for p in range(q.shape[0]):
        cs = _joint_cs(q[p, 0], q[p, 1], q[p, 2])
        M = _mass_matrix_body(cs, inertia)
        vqd, vqdd = _as_vec(qd[p]), _as_vec(qdd[p])
        tau, rnea = _rnea_body(cs, inertia, mass_com, g, vqd, vqdd)
        for i in range(3):
            tau_out[p, i] = tau[i]
            for j in range(3):
                M_out[p, i, j] = M[i][j]
        if want_jacobians:
            for k in range(3):
                e = _unit(k)
                dq = _rnea_tangent(cs, inertia, mass_com, vqd, vqdd, rnea, e, zero)
                dqd = _rnea_tangent(cs, inertia, mass_com, vqd, vqdd, rnea, zero, e)
                for i in range(3):
                    dq_out[p, i, k] = dq[i]
                    dqd_out[p, i, k] = dqd[i]


@_inlined
def _flexible_point(x, u, tau_motor, inertia, mass_com, g, B, K, D):
    """(q̇, q̈, θ̇, θ̈) of Eq. 10 (with damping and an extra motor torque) at one point, and (cs, M(q)) for the Jacobian."""
    q, qd = (x[0], x[1], x[2]), (x[3], x[4], x[5])
    th, thd = (x[6], x[7], x[8]), (x[9], x[10], x[11])
    cs = _joint_cs(q[0], q[1], q[2])
    M = _mass_matrix_body(cs, inertia)
    bias = _rnea_body(cs, inertia, mass_com, g, qd, (0.0, 0.0, 0.0))[0]
    # Belt torque acting on the joints: K(θ − q) + D(θ̇ − q̇).
    spring = (
        K[0] * (th[0] - q[0]) + D[0] * (thd[0] - qd[0]),
        K[1] * (th[1] - q[1]) + D[1] * (thd[1] - qd[1]),
        K[2] * (th[2] - q[2]) + D[2] * (thd[2] - qd[2]),
    )
    qdd = _solve_spd(M, _sub(spring, bias))
    thdd = (
        (u[0] + tau_motor[0] - spring[0]) / B[0],
        (u[1] + tau_motor[1] - spring[1]) / B[1],
        (u[2] + tau_motor[2] - spring[2]) / B[2],
    )
    return qd, qdd, thd, thdd, (cs, M)


@njit(cache=True)
def _f_dyn_kernel(x, u, tau_motor, inertia, mass_com, g, B, K, D, out):
    for p in range(x.shape[0]):
        qd, qdd, thd, thdd, _ = _flexible_point(x[p], u[p], tau_motor[p], inertia, mass_com, g, B, K, D)
        for i in range(3):
            out[p, i] = qd[i]
            out[p, 3 + i] = qdd[i]
            out[p, 6 + i] = thd[i]
            out[p, 9 + i] = thdd[i]


@njit(cache=True)
def _f_dyn_jacobian_kernel(x, u, inertia, mass_com, g, B, K, D, xdot_out, A_out, B_out):
    zero = (0.0, 0.0, 0.0)
    for p in range(x.shape[0]):
        A_out[p, :, :] = 0.0
        B_out[p, :, :] = 0.0
        qd, qdd, thd, thdd, (cs, M) = _flexible_point(x[p], u[p], zero, inertia, mass_com, g, B, K, D)
        rnea = _rnea_body(cs, inertia, mass_com, g, qd, qdd)[1]
        for i in range(3):
            xdot_out[p, i] = qd[i]
            xdot_out[p, 3 + i] = qdd[i]
            xdot_out[p, 6 + i] = thd[i]
            xdot_out[p, 9 + i] = thdd[i]
            A_out[p, i, 3 + i] = 1.0
            A_out[p, 6 + i, 9 + i] = 1.0
            # θ̈ = B⁻¹(u − K(θ − q) − D(θ̇ − q̇))
            A_out[p, 9 + i, i] = K[i] / B[i]
            A_out[p, 9 + i, 3 + i] = D[i] / B[i]
            A_out[p, 9 + i, 6 + i] = -K[i] / B[i]
            A_out[p, 9 + i, 9 + i] = -D[i] / B[i]
            B_out[p, 9 + i, i] = 1.0 / B[i]
        for k in range(3):
            e = _unit(k)
            # q̈ = M⁻¹(spring − bias): ∂q̈/∂q_k = −M⁻¹(∂ID/∂q_k + K e_k) at the current q̈.
            dID_dq = _rnea_tangent(cs, inertia, mass_com, qd, qdd, rnea, e, zero)
            dID_dqd = _rnea_tangent(cs, inertia, mass_com, qd, qdd, rnea, zero, e)
            col_q = _solve_spd(M, _scale(_add(dID_dq, _scale(e, K[k])), -1.0))
            col_qd = _solve_spd(M, _scale(_add(dID_dqd, _scale(e, D[k])), -1.0))
            col_th = _solve_spd(M, _scale(e, K[k]))
            col_thd = _solve_spd(M, _scale(e, D[k]))
            for i in range(3):
                A_out[p, 3 + i, k] = col_q[i]
                A_out[p, 3 + i, 3 + k] = col_qd[i]
                A_out[p, 3 + i, 6 + k] = col_th[i]
                A_out[p, 3 + i, 9 + k] = col_thd[i]


@njit(cache=True)
def _energy_kernel(x, inertia, mass_com, g, B, K, out):
    for p in range(x.shape[0]):
        cs = _joint_cs(x[p, 0], x[p, 1], x[p, 2])
        w2, _, w3, _ = _body_velocities(cs, (x[p, 3], x[p, 4], x[p, 5]), (0.0, 0.0, 0.0))
        g1, g2, g3 = _body_gravity(cs, g)
        I2, I3 = _as_mat(inertia[1]), _as_mat(inertia[2])
        kinetic = 0.5 * (inertia[0, 2, 2] * x[p, 3] ** 2 + _dot(w2, _matvec(I2, w2)) + _dot(w3, _matvec(I3, w3)))
        # Relative to the pivot's height: −Σ (m_i c_i) · g, each in its body's frame.
        potential = -(_dot(_as_vec(mass_com[0]), g1) + _dot(_as_vec(mass_com[1]), g2) + _dot(_as_vec(mass_com[2]), g3))
        motor_and_spring = 0.0
        for i in range(3):
            motor_and_spring += 0.5 * B[i] * x[p, 9 + i] ** 2 + 0.5 * K[i] * (x[p, i] - x[p, 6 + i]) ** 2
        out[p, 0] = kinetic
        out[p, 1] = potential
        out[p, 2] = motor_and_spring


# --------------------------------------------------------------------------- #
# Public API: arrays with leading axes.

def _points(a: np.ndarray, size: int, name: str) -> np.ndarray:
    """Validate the trailing size and flatten leading axes to (P, size), C-contiguous float64."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 0 or a.shape[-1] != size:
        raise ValueError(f"{name}: expected shape (..., {size}), got {a.shape}")
    if not all_finite(a):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    return np.ascontiguousarray(a.reshape(-1, size))


def _rigid(model: Model, q, qd, qdd, want_jacobians: bool):
    """Run the rigid-body kernel on stacked points; outputs are flat (P, ...)."""
    shape = np.shape(q)
    q = _points(q, 3, "q")
    qd = _points(np.broadcast_to(qd, shape), 3, "qd")
    qdd = _points(np.broadcast_to(qdd, shape), 3, "qdd")
    P = q.shape[0]
    M, tau = np.empty((P, 3, 3)), np.empty((P, 3))
    dq, dqd = (np.empty((P, 3, 3)), np.empty((P, 3, 3))) if want_jacobians else (np.empty((0, 3, 3)),) * 2
    _rigid_kernel(q, qd, qdd, model.inertia, model.mass_com, model.gravity, want_jacobians, M, tau, dq, dqd)
    return M, tau, dq, dqd


def mass_matrix(model: Model, q: np.ndarray) -> np.ndarray:
    """M(q) by the CRBA, (..., 3, 3) [kg m^2]."""
    q = np.asarray(q, dtype=float)
    M, *_ = _rigid(model, q, np.zeros_like(q), np.zeros_like(q), False)
    return M.reshape(q.shape[:-1] + (3, 3))


def inverse_dynamics(model: Model, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """τ = M(q) q̈ + c(q, q̇) + τ_g(q) by the RNEA (Eq. 3), (..., 3) [N m]."""
    q = np.asarray(q, dtype=float)
    _, tau, *_ = _rigid(model, q, qd, qdd, False)
    return tau.reshape(q.shape)


def inverse_dynamics_jacobians(
    model: Model, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(∂τ/∂q, ∂τ/∂q̇) of the RNEA at (q, q̇, q̈), each (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    _, _, dq, dqd = _rigid(model, q, qd, qdd, True)
    shape = q.shape[:-1] + (3, 3)
    return dq.reshape(shape), dqd.reshape(shape)


def bias_torques(model: Model, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """c(q, q̇) + τ_g(q): the RNEA with q̈ = 0 (as the paper obtains them), (..., 3) [N m]."""
    q = np.asarray(q, dtype=float)
    return inverse_dynamics(model, q, qd, np.zeros_like(q))


def gravity_torques(model: Model, q: np.ndarray) -> np.ndarray:
    """τ_g(q): the RNEA with q̇ = q̈ = 0, (..., 3) [N m]."""
    q = np.asarray(q, dtype=float)
    return inverse_dynamics(model, q, np.zeros_like(q), np.zeros_like(q))


def _energies(model: Model, x: np.ndarray) -> np.ndarray:
    xs = _points(x, STATE_DIM, "x")
    out = np.empty((xs.shape[0], 3))
    _energy_kernel(xs, model.inertia, model.mass_com, model.gravity, model.B, model.K, out)
    return out.reshape(np.shape(x)[:-1] + (3,))


def potential_energy(model: Model, q: np.ndarray) -> np.ndarray:
    """Gravitational potential energy relative to the pivot's height, (...) [J]."""
    q = np.asarray(q, dtype=float)
    x = np.concatenate([q, np.zeros(q.shape[:-1] + (9,))], axis=-1)
    return _energies(model, x)[..., 1]


def energy(model: Model, x: np.ndarray) -> np.ndarray:
    """Total energy of the flexible robot: links' kinetic + gravity + motors' kinetic + belts, (...) [J]."""
    return _energies(model, x).sum(axis=-1)


def f_dyn(model: Model, x: np.ndarray, u: np.ndarray, tau_motor: np.ndarray | None = None) -> np.ndarray:
    """ẋ = f_dyn(x, u) (Eq. 10, with damping D and an extra motor-side torque), (..., 12).

    Args:
        x: state (q, q̇, θ, θ̇), (..., 12).
        u: motor torque, joint side, (..., 3) [N m] (broadcast against x).
        tau_motor: extra torque on the motor equation (disturbance, friction), (..., 3) [N m].
    """
    xs = _points(x, STATE_DIM, "x")
    lead = np.shape(x)[:-1]
    us = _points(np.broadcast_to(u, lead + (INPUT_DIM,)), INPUT_DIM, "u")
    extra = np.zeros_like(us) if tau_motor is None else _points(np.broadcast_to(tau_motor, us.shape), 3, "tau_motor")
    out = np.empty_like(xs)
    _f_dyn_kernel(xs, us, extra, model.inertia, model.mass_com, model.gravity, model.B, model.K, model.D, out)
    return out.reshape(lead + (STATE_DIM,))


def f_dyn_jacobians(model: Model, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f_dyn and its exact Jacobians at (x, u) (Eq. 20): (ẋ (...,12), ∂f/∂x (...,12,12), ∂f/∂u (...,12,3)).

    The Jacobians are of the model without extra motor torque (the controller's model).
    """
    xs = _points(x, STATE_DIM, "x")
    lead = np.shape(x)[:-1]
    us = _points(np.broadcast_to(u, lead + (INPUT_DIM,)), INPUT_DIM, "u")
    P = xs.shape[0]
    xdot, A, B = np.empty((P, 12)), np.empty((P, 12, 12)), np.empty((P, 12, 3))
    _f_dyn_jacobian_kernel(xs, us, model.inertia, model.mass_com, model.gravity, model.B, model.K, model.D, xdot, A, B)
    return xdot.reshape(lead + (12,)), A.reshape(lead + (12, 12)), B.reshape(lead + (12, 3))
