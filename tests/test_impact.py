"""The impact law (reference-ball.md) against independent twins: the bat Jacobian by finite differences
of f_kin and the link inertia by polarisation of the kinetic energy, neither of which the law uses."""

import numpy as np
import pytest
from conftest import random_state

from tloc_core.ball import default_ball_world
from tloc_core.dynamics import energy
from tloc_core.impact import apply_impact, effective_mass_kg
from tloc_core.kinematics import f_kin, f_vel

WORLD = default_ball_world()
BALL, CONTACT = WORLD.ball, WORLD.contact
REACH = BALL.radius_m + CONTACT.bat_radius_m
E = CONTACT.restitution


def jacobian_fd(robot, q, h=1e-3):
    """∂f_kin/∂q by the fourth-order central difference (truncation ~h⁴, rounding ~1e-13)."""
    def f(dq):
        return f_kin(robot, q + dq)

    return np.stack([(8 * (f(h * e) - f(-h * e)) - (f(2 * h * e) - f(-2 * h * e))) / (12 * h) for e in np.eye(3)], axis=1)


def mass_matrix_twin(model, q):
    """M from the kinetic energy T(q̇) = ½ q̇ᵀ M q̇ (energy at q̇ minus energy at rest), by polarisation."""
    def kinetic(qd):
        return energy(model, np.concatenate([q, qd, q, np.zeros(3)])) - energy(model, np.concatenate([q, np.zeros(3), q, np.zeros(3)]))
    I = np.eye(3)
    return np.array([[kinetic(I[i] + I[j]) - kinetic(I[i]) - kinetic(I[j]) if i != j else 2 * kinetic(I[i])
                      for j in range(3)] for i in range(3)])


def approaching_contact(robot, rng):
    """A robot state, a unit normal n and a ball on the bat sphere along n approaching it at 1–4 m/s."""
    x = random_state(rng)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    b = f_kin(robot, x[:3]) + REACH * n
    tangential = np.cross(n, rng.normal(size=3))
    v_ball = f_vel(robot, x[:3], x[3:6]) - rng.uniform(1, 4) * n + tangential
    return x, n, np.concatenate([b, v_ball])


@pytest.mark.parametrize("seed", range(8))
def test_impact_law_against_twins(robot, model, seed):
    rng = np.random.default_rng(seed)
    x, n, s = approaching_contact(robot, rng)
    x_after, s_after, rec = apply_impact(robot, model, ball=BALL, contact=CONTACT, x=x, s=s)
    q, qd, qd_after = x[:3], x[3:6], x_after[3:6]
    J, M = jacobian_fd(robot, q), mass_matrix_twin(model, q)
    m_b = BALL.mass_kg
    m_eff = 1.0 / (n @ J @ np.linalg.solve(M, J.T @ n))
    v_bat, v_bat_after = J @ qd, J @ qd_after
    v_rel = (s[3:] - v_bat) @ n
    j = -(1 + E) * v_rel / (1 / m_b + 1 / m_eff)

    np.testing.assert_allclose(rec.normal, n, atol=1e-15)
    assert rec.effective_mass_kg == pytest.approx(m_eff, rel=1e-12)
    assert rec.impulse_ns == pytest.approx(j, rel=1e-12)
    # Momentum along n with the effective mass; restitution of the normal relative velocity.
    dv_ball, dv_bat = s_after[3:] - s[3:], v_bat_after - v_bat
    assert m_b * dv_ball @ n + m_eff * dv_bat @ n == pytest.approx(0.0, abs=1e-12 * j)
    assert (s_after[3:] - v_bat_after) @ n == pytest.approx(-E * v_rel, rel=2e-12)
    # Frictionless: the ball's tangential velocity does not change.
    np.testing.assert_allclose(dv_ball - (dv_ball @ n) * n, 0.0, atol=5e-15)
    # The link-velocity jump is M⁻¹ J_pᵀ times the bat's impulse −j n; the bat point moves by J_p Δq̇.
    jump = -np.linalg.solve(M, J.T @ n) * j
    np.testing.assert_allclose(qd_after - qd, jump, rtol=0, atol=1e-11 * np.abs(jump).max())
    np.testing.assert_allclose(rec.bat_velocity_after_mps - rec.bat_velocity_before_mps, J @ (qd_after - qd), rtol=0, atol=5e-13)
    np.testing.assert_allclose(rec.bat_velocity_after_mps, f_vel(robot, q, qd_after), rtol=1e-12, atol=1e-14)
    # Kinetic energy lost: ½ μ (1 − e²) v_rel².
    def kinetic(qd_, v):
        return 0.5 * qd_ @ M @ qd_ + 0.5 * m_b * v @ v

    mu = 1 / (1 / m_b + 1 / m_eff)
    assert kinetic(qd, s[3:]) - kinetic(qd_after, s_after[3:]) == pytest.approx(0.5 * mu * (1 - E**2) * v_rel**2, rel=2e-12)
    # Positions and the motor side do not jump.
    np.testing.assert_array_equal(x_after[[0, 1, 2, 6, 7, 8, 9, 10, 11]], x[[0, 1, 2, 6, 7, 8, 9, 10, 11]])
    np.testing.assert_array_equal(s_after[:3], s[:3])
    np.testing.assert_array_equal(rec.ball_position_m, s[:3])
    np.testing.assert_allclose(rec.bat_position_m, f_kin(robot, q), atol=1e-15)
    np.testing.assert_allclose(rec.link_velocity_jump_radps, qd_after - qd, rtol=0, atol=1e-15)


def test_effective_mass_against_twin(robot, model, rng):
    for _ in range(5):
        x, n, _ = approaching_contact(robot, rng)
        J, M = jacobian_fd(robot, x[:3]), mass_matrix_twin(model, x[:3])
        assert effective_mass_kg(robot, model, x[:3], n) == pytest.approx(1 / (n @ J @ np.linalg.solve(M, J.T @ n)), rel=1e-12)
    with pytest.raises(ValueError, match="unit 3-vector"):
        effective_mass_kg(robot, model, np.zeros(3), np.array([1.0, 1.0, 0.0]))


def test_along_the_rod_the_bat_is_a_wall(robot, model):
    """Upright, a ball falling onto the top of the bat: n is along the rod, m_eff = ∞, the link does not move."""
    x = np.zeros(12)
    x[3:6] = [0.5, 0.0, 0.0]  # turning about the vertical axis 1: the bat point has no velocity along n
    s = np.array([0.0, 0.0, 1.9 + REACH, 0.3, 0.0, -3.0])
    x_after, s_after, rec = apply_impact(robot, model, ball=BALL, contact=CONTACT, x=x, s=s)
    assert rec.effective_mass_kg == np.inf
    np.testing.assert_allclose(rec.normal, [0, 0, 1], atol=1e-15)
    assert rec.impulse_ns == pytest.approx((1 + E) * BALL.mass_kg * 3.0, rel=1e-12)
    np.testing.assert_allclose(s_after[3:], [0.3, 0.0, E * 3.0], rtol=1e-12)
    np.testing.assert_array_equal(x_after, x)
    np.testing.assert_array_equal(rec.bat_velocity_after_mps, rec.bat_velocity_before_mps)


def test_no_impact_when_separating_or_tangential(robot, model, rng):
    x, n, s = approaching_contact(robot, rng)
    v_bat = f_vel(robot, x[:3], x[3:6])
    for normal_speed in (2.0, 1e-9):  # moving apart; sliding past
        s_sep = s.copy()
        s_sep[3:] = v_bat + normal_speed * n + np.cross(n, [0.3, -0.2, 0.1])
        assert apply_impact(robot, model, ball=BALL, contact=CONTACT, x=x, s=s_sep) is None


def test_bad_input(robot, model):
    x = np.zeros(12)
    with pytest.raises(ValueError, match="normal is undefined"):
        apply_impact(robot, model, ball=BALL, contact=CONTACT, x=x, s=np.array([0, 0, 1.9, -1, 0, 0]))
    with pytest.raises(ValueError, match="finite"):
        apply_impact(robot, model, ball=BALL, contact=CONTACT, x=x, s=np.array([0, 0, np.nan, -1, 0, 0]))
    with pytest.raises(ValueError, match=r"shape \(12,\)"):
        apply_impact(robot, model, ball=BALL, contact=CONTACT, x=np.zeros(11), s=np.array([0, 0, 2.3, 0, 0, -1]))
