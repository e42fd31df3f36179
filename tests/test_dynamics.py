"""Rigid-body and flexible-joint dynamics: derivatives, energy, independent twins."""

import dataclasses

import numpy as np
import pytest
from conftest import random_state
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from tloc_core.dynamics import (
    Model,
    bias_torques,
    energy,
    f_dyn,
    f_dyn_jacobians,
    gravity_torques,
    inverse_dynamics,
    inverse_dynamics_jacobians,
    mass_matrix,
    potential_energy,
)
from tloc_core.params import Body
from tloc_core.plant import Plant, plant_step


# ---------------------------------------------------------------- a slow twin
def _body_rotations(q):
    """World rotations of the three bodies, by scipy (independent of the project's code)."""
    R1 = Rotation.from_euler("z", q[0])
    R2 = R1 * Rotation.from_euler("y", q[1])
    R3 = R2 * Rotation.from_rotvec([-q[2], 0.0, 0.0])
    return [R.as_matrix() for R in (R1, R2, R3)]


def _kinetic_energy_twin(robot, q, qd, h=1e-4):
    """½ Σ ωᵀ I ω with ω from a central difference of the rotations: no RNEA, no axes."""
    total = 0.0
    for body, Rp, Rm, R in zip(robot.bodies, _body_rotations(q + h * qd), _body_rotations(q - h * qd), _body_rotations(q), strict=True):
        W = (Rp - Rm) / (2 * h) @ R.T  # Ṙ Rᵀ = [ω]×
        w = np.array([W[2, 1], W[0, 2], W[1, 0]])
        I = R @ body.inertia_about_pivot() @ R.T
        total += 0.5 * w @ I @ w
    return total


def _mass_matrix_twin(robot, q):
    """M from the kinetic energy by polarisation: T is quadratic in q̇."""
    M = np.zeros((3, 3))
    E = np.eye(3)
    for i in range(3):
        for j in range(3):
            M[i, j] = _kinetic_energy_twin(robot, q, E[i] + E[j]) - _kinetic_energy_twin(robot, q, E[i] - E[j])
    return M / 2.0


def _elementary_rotations(q):
    """R1 = Rz(q1), R2 = R1 Ry(q2), R3 = R2 Rx(−q3) written out, so that complex q can pass (complex step)."""
    c, s = np.cos(q), np.sin(q)
    one, zero = np.ones_like(c[0]), np.zeros_like(c[0])
    Rz = np.array([[c[0], -s[0], zero], [s[0], c[0], zero], [zero, zero, one]])
    Ry = np.array([[c[1], zero, s[1]], [zero, one, zero], [-s[1], zero, c[1]]])
    Rx = np.array([[one, zero, zero], [zero, c[2], s[2]], [zero, -s[2], c[2]]])
    return [Rz, Rz @ Ry, Rz @ Ry @ Rx]


def _world_crba_rnea(robot, g, q, qd, qdd, rotations=_body_rotations):
    """(M, τ) by the textbook CRBA and RNEA in world coordinates (gravity g), numpy on scipy's rotations.

    No body frames, no elementary rotations: I_i = R_i I_i^o R_iᵀ, a_i the world joint axes,
    ω_i = ω_{i−1} + a_i q̇_i, α_i = α_{i−1} + a_i q̈_i + ω_{i−1} × a_i q̇_i,
    n_i = I_i α_i + ω_i × I_i ω_i − (m_i c_i) × g, f_i = n_i + f_{i+1}, τ_i = a_i · f_i.
    """
    Rs = rotations(q)
    axes = [np.array([0.0, 0.0, 1.0]), Rs[0] @ [0.0, 1.0, 0.0], Rs[1] @ [-1.0, 0.0, 0.0]]
    Is = [R @ b.inertia_about_pivot() @ R.T for R, b in zip(Rs, robot.bodies, strict=True)]
    hs = [R @ (b.mass_kg * b.com_m) for R, b in zip(Rs, robot.bodies, strict=True)]
    M = np.array([[axes[i] @ sum(Is[max(i, j):]) @ axes[j] for j in range(3)] for i in range(3)])
    w, al, n = np.zeros(3, dtype=np.result_type(q, qd)), np.zeros(3), []
    for a, I, h, v, dv in zip(axes, Is, hs, qd, qdd, strict=True):
        al = al + a * dv + np.cross(w, a * v)
        w = w + a * v
        n.append(I @ al + np.cross(w, I @ w) - np.cross(h, g))
    f = np.cumsum(n[::-1], axis=0)[::-1]
    return M, np.array([a @ fi for a, fi in zip(axes, f, strict=True)])


def _lopsided(robot):
    """Doggy with every centre of mass off every axis, so that the pivot inertias get all their off-diagonal
    terms, and gravity tilted off the first joint's axis (it then pulls on q1 too)."""
    com = ([0.03, -0.02, 0.01], [-0.04, 0.05, 0.02], [0.06, -0.05, 0.78])
    robot = robot.replace(bodies=tuple(Body(b.name, b.mass_kg, c, b.inertia_com_kgm2) for b, c in zip(robot.bodies, com, strict=True)))
    return robot, dataclasses.replace(Model.from_robot(robot), gravity=np.array([1.2, -0.7, -9.7]))


@pytest.fixture(params=["nominal", "lopsided"])
def any_robot(request, robot):
    """(robot, model): Doggy, or the lopsided variant."""
    return (robot, Model.from_robot(robot)) if request.param == "nominal" else _lopsided(robot)


def test_mass_matrix_and_inverse_dynamics_against_world_frame_twin(any_robot, rng):
    """The body-frame CRBA and RNEA against the world-frame ones, to rounding, also far from the start pose."""
    robot, model = any_robot
    for _ in range(200):
        q, qd, qdd = rng.uniform(-7, 7, 3), rng.uniform(-10, 10, 3), rng.uniform(-100, 100, 3)
        M, tau = _world_crba_rnea(robot, model.gravity, q, qd, qdd)
        # Measured: 1.2e-15 on M, 3.4e-15 of the largest τ.
        np.testing.assert_allclose(mass_matrix(model, q), M, rtol=0, atol=5e-15)
        np.testing.assert_allclose(inverse_dynamics(model, q, qd, qdd), tau, rtol=0, atol=1.5e-14 * np.abs(tau).max())
        np.testing.assert_allclose(bias_torques(model, q, qd), _world_crba_rnea(robot, model.gravity, q, qd, np.zeros(3))[1],
                                   rtol=0, atol=1.5e-14 * np.abs(tau).max())


def test_inverse_dynamics_jacobians_against_complex_step_of_the_twin(any_robot, rng):
    """∂τ/∂q, ∂τ/∂q̇ against the world-frame twin's complex-step derivatives (no subtraction: exact to rounding)."""
    robot, model = any_robot
    h = 1e-30
    assert np.allclose(_elementary_rotations(np.array([0.3, -1.1, 2.0])), _body_rotations([0.3, -1.1, 2.0]), atol=1e-15)
    for _ in range(50):
        q, qd, qdd = rng.uniform(-7, 7, 3), rng.uniform(-10, 10, 3), rng.uniform(-100, 100, 3)
        dq, dqd = inverse_dynamics_jacobians(model, q, qd, qdd)
        steps = [(q + 1j * h * e, qd) for e in np.eye(3)] + [(q, qd + 1j * h * e) for e in np.eye(3)]
        cs = np.stack([_world_crba_rnea(robot, model.gravity, *a, qdd, _elementary_rotations)[1].imag / h for a in steps], 1)
        cs_q, cs_qd = cs[:, :3], cs[:, 3:]
        scale = max(np.abs(cs_q).max(), np.abs(cs_qd).max())
        np.testing.assert_allclose(dq, cs_q, rtol=0, atol=5e-15 * scale)  # measured: 1.2e-15
        np.testing.assert_allclose(dqd, cs_qd, rtol=0, atol=5e-15 * scale)


@pytest.mark.parametrize("damping", [0.0, 30.0])
def test_f_dyn_against_world_frame_twin(any_robot, rng, damping):
    """ẋ of Eq. 10 composed in numpy from the world-frame twin's M and bias."""
    robot, model = any_robot
    model = dataclasses.replace(model, D=np.full(3, damping))
    K, D, B = robot.stiffness_nm_per_rad, model.D, robot.motor_inertia_kgm2
    for _ in range(200):
        x, u, tau_m = rng.uniform(-7, 7, 12), rng.uniform(-50, 50, 3), rng.uniform(-5, 5, 3)
        q, qd, th, thd = x[:3], x[3:6], x[6:9], x[9:]
        M, bias = _world_crba_rnea(robot, model.gravity, q, qd, np.zeros(3))
        spring = K * (th - q) + D * (thd - qd)
        expected = np.concatenate([qd, np.linalg.solve(M, spring - bias), thd, (u + tau_m - spring) / B])
        got = f_dyn(model, x, u, tau_m)
        np.testing.assert_allclose(got, expected, rtol=0, atol=2e-14 * np.abs(expected).max())  # measured: 5.1e-15


def test_mass_matrix_symmetric_positive_definite(model, rng):
    for _ in range(50):
        M = mass_matrix(model, rng.uniform(-np.pi, np.pi, 3))
        np.testing.assert_allclose(M, M.T, atol=1e-15)
        assert np.linalg.eigvalsh(M).min() > 1e-3


def test_mass_matrix_against_kinetic_energy_twin(robot, model, rng):
    for _ in range(10):
        q = rng.uniform(-np.pi, np.pi, 3)
        np.testing.assert_allclose(mass_matrix(model, q), _mass_matrix_twin(robot, q), atol=1e-8)


def test_rnea_mass_columns_equal_crba(model, rng):
    """ID(q, 0, e_j) − ID(q, 0, 0) = M e_j: RNEA and CRBA agree."""
    q = rng.uniform(-np.pi, np.pi, 3)
    cols = [inverse_dynamics(model, q, np.zeros(3), e) - gravity_torques(model, q) for e in np.eye(3)]
    np.testing.assert_allclose(np.stack(cols, axis=1), mass_matrix(model, q), atol=1e-13)


def test_coriolis_against_christoffel_symbols_of_the_twin(robot, model, rng):
    """c_i = Σ_jk (∂M_ij/∂q_k − ½ ∂M_jk/∂q_i) q̇_j q̇_k, with M and ∂M from the independent twin."""
    h = 1e-4  # outer difference of an inner one (both steps 1e-4: truncation and rounding ≈ 1e-8)
    for _ in range(3):
        q, qd = rng.uniform(-1.5, 1.5, 3), rng.uniform(-3, 3, 3)
        dM = np.stack([(_mass_matrix_twin(robot, q + h * e) - _mass_matrix_twin(robot, q - h * e)) / (2 * h) for e in np.eye(3)], axis=-1)
        c = np.einsum("ijk,j,k->i", dM, qd, qd) - 0.5 * np.einsum("jki,j,k->i", dM, qd, qd)
        np.testing.assert_allclose(bias_torques(model, q, qd) - gravity_torques(model, q), c, rtol=1e-6, atol=5e-7)


def test_gravity_is_gradient_of_potential(model, rng):
    h = 1e-6
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 3)
        grad = np.array([(potential_energy(model, q + h * e) - potential_energy(model, q - h * e)) / (2 * h) for e in np.eye(3)])
        np.testing.assert_allclose(gravity_torques(model, q), grad, atol=1e-8)
    # Upright: the potential is m_bat g times the COM height above the pivot.
    assert potential_energy(model, np.zeros(3)) == pytest.approx(1.15 * 9.81 * 0.780435)


def test_inverse_dynamics_jacobians_against_central_differences(model, rng):
    h = 1e-6
    for _ in range(20):
        q, qd, qdd = rng.uniform(-np.pi, np.pi, 3), rng.uniform(-3, 3, 3), rng.uniform(-50, 50, 3)
        dq, dqd = inverse_dynamics_jacobians(model, q, qd, qdd)
        fd_q = np.stack([(inverse_dynamics(model, q + h * e, qd, qdd) - inverse_dynamics(model, q - h * e, qd, qdd)) / (2 * h)
                         for e in np.eye(3)], 1)
        fd_qd = np.stack([(inverse_dynamics(model, q, qd + h * e, qdd) - inverse_dynamics(model, q, qd - h * e, qdd)) / (2 * h)
                          for e in np.eye(3)], 1)
        np.testing.assert_allclose(dq, fd_q, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(dqd, fd_qd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("damping", [0.0, 30.0])
def test_flexible_jacobians_against_central_differences(robot, rng, damping):
    model = Model.from_robot(robot.replace(damping_nms_per_rad=np.full(3, damping)))
    h = 1e-6
    for _ in range(20):
        x, u = random_state(rng), rng.uniform(-50, 50, 3)
        xdot, A, B = f_dyn_jacobians(model, x, u)
        np.testing.assert_allclose(xdot, f_dyn(model, x, u), rtol=1e-14, atol=1e-12)
        fd_A = np.stack([(f_dyn(model, x + h * e, u) - f_dyn(model, x - h * e, u)) / (2 * h) for e in np.eye(12)], 1)
        fd_B = np.stack([(f_dyn(model, x, u + h * e) - f_dyn(model, x, u - h * e)) / (2 * h) for e in np.eye(3)], 1)
        # Entries reach K/B = 3e4; the difference quotient's rounding is ~1e-16·3e4/1e-6 ≈ 3e-6.
        np.testing.assert_allclose(A, fd_A, rtol=1e-6, atol=2e-5)
        np.testing.assert_allclose(B, fd_B, rtol=1e-6, atol=1e-6)


def test_jacobians_broadcast_over_time(model, rng):
    x = np.stack([random_state(rng) for _ in range(7)])
    u = rng.normal(size=(7, 3))
    _, A, B = f_dyn_jacobians(model, x, u)
    assert A.shape == (7, 12, 12) and B.shape == (7, 12, 3)
    np.testing.assert_allclose(A[4], f_dyn_jacobians(model, x[4], u[4])[1])


def test_energy_is_conserved_without_input_and_damping(model, rng):
    """Kinetic + gravity + belt energy of the unforced, undamped flexible model over 1 s."""
    plant = Plant(model=model, substeps=10)
    x = random_state(rng)
    e0 = energy(model, x)
    for _ in range(1000):
        x = plant_step(plant, x, np.zeros(3), None, 1e-3)
    assert abs(energy(model, x) - e0) < 1e-8 * max(1.0, abs(e0))


def test_damping_dissipates(robot, rng):
    model = Model.from_robot(robot.replace(damping_nms_per_rad=np.full(3, 20.0)))
    plant = Plant(model=model)
    x = random_state(rng)
    energies = [energy(model, x)]
    for _ in range(200):
        x = plant_step(plant, x, np.zeros(3), None, 1e-3)
        energies.append(energy(model, x))
    assert np.all(np.diff(energies) <= 1e-9)
    assert energies[-1] < energies[0] - 0.1


def test_flexible_model_tends_to_rigid_as_stiffness_grows(robot):
    """With K → ∞ the motor is rigidly coupled: (M + B) q̈ + c + τ_g = u."""
    q0 = np.array([0.2, 0.4, -0.3])
    u = np.array([1.0, -2.0, 3.0])
    rigid_model = Model.from_robot(robot)
    B = np.diag(robot.motor_inertia_kgm2)

    def rigid(t, s):
        q, qd = s[:3], s[3:]
        qdd = np.linalg.solve(mass_matrix(rigid_model, q) + B, u - bias_torques(rigid_model, q, qd))
        return np.concatenate([qd, qdd])

    ref = solve_ivp(rigid, (0, 0.2), np.concatenate([q0, np.zeros(3)]), rtol=1e-11, atol=1e-12).y[:3, -1]
    errors = []
    for K in (1e3, 1e4, 1e5, 1e6):
        model = Model.from_robot(robot.replace(stiffness_nm_per_rad=np.full(3, K)))
        theta0 = q0 + gravity_torques(model, q0) / K  # start with the static belt deflection
        x = np.concatenate([q0, np.zeros(3), theta0, np.zeros(3)])
        plant = Plant(model=model, substeps=max(10, int(np.sqrt(K) / 10)))
        for _ in range(200):
            x = plant_step(plant, x, u, None, 1e-3)
        errors.append(np.abs(x[:3] - ref).max())
    assert errors == sorted(errors, reverse=True)
    assert errors[-1] < 1e-3 and errors[-1] < errors[0] / 20


def test_bad_inputs(model):
    with pytest.raises(ValueError, match=r"x: expected shape \(\.\.\., 12\), got \(11,\)"):
        f_dyn(model, np.zeros(11), np.zeros(3))
    with pytest.raises(ValueError, match="x: expected finite values"):
        f_dyn(model, np.full(12, np.nan), np.zeros(3))
    with pytest.raises(ValueError, match="u: expected finite"):
        f_dyn_jacobians(model, np.zeros(12), np.array([0, np.inf, 0]))
