"""Kinematics against the chain of rotations, the paper's closed form and finite differences."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tloc_core.kinematics import f_kin, f_vel, joint_axes, kin_jacobian, kin_jacobian_dot


def _closed_form(q):  # Eq. 2
    c1, c2, c3 = np.cos(q)
    s1, s2, s3 = np.sin(q)
    return np.array([(c1 * s2 * c3 - s1 * s3) * 0.9, (c1 * s3 + s1 * s2 * c3) * 0.9, c2 * c3 * 0.9 + 1.0])


def _chain_of_rotations(q):
    """Eq. 1 with scipy's rotations, independent of the project's rotation code."""
    R = Rotation.from_euler("z", q[0]) * Rotation.from_euler("y", q[1]) * Rotation.from_rotvec(-q[2] * np.array([1.0, 0, 0]))
    return np.array([0, 0, 1.0]) + R.apply([0, 0, 0.9])


def test_upright_at_rest(robot):
    np.testing.assert_allclose(f_kin(robot, np.zeros(3)), [0, 0, 1.9])


def test_matches_chain_of_rotations_and_closed_form(robot, rng):
    for q in rng.uniform(-np.pi, np.pi, (50, 3)):
        np.testing.assert_allclose(f_kin(robot, q), _chain_of_rotations(q), atol=1e-14)
        np.testing.assert_allclose(f_kin(robot, q), _closed_form(q), atol=1e-14)
        assert np.linalg.norm(f_kin(robot, q) - robot.pivot_m) == pytest.approx(0.9)


def test_broadcasts_over_time(robot, rng):
    q = rng.uniform(-1, 1, (4, 5, 3))
    p = f_kin(robot, q)
    assert p.shape == (4, 5, 3)
    np.testing.assert_allclose(p[2, 3], f_kin(robot, q[2, 3]))
    assert kin_jacobian(robot, q).shape == (4, 5, 3, 3)


def test_jacobian_against_central_differences(robot, rng):
    h = 1e-6
    for q in rng.uniform(-np.pi, np.pi, (20, 3)):
        fd = np.stack([(f_kin(robot, q + h * e) - f_kin(robot, q - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
        np.testing.assert_allclose(kin_jacobian(robot, q), fd, atol=1e-9)


def test_jacobian_dot_against_central_differences(robot, rng):
    """J̇ along q̇ equals d/dt J(q + q̇ t), and also ∂(J q̇)/∂q."""
    h = 1e-6
    for _ in range(20):
        q, qd = rng.uniform(-np.pi, np.pi, 3), rng.uniform(-4, 4, 3)
        time_fd = (kin_jacobian(robot, q + h * qd) - kin_jacobian(robot, q - h * qd)) / (2 * h)
        np.testing.assert_allclose(kin_jacobian_dot(robot, q, qd), time_fd, atol=1e-8)
        state_fd = np.stack(
            [(f_vel(robot, q + h * e, qd) - f_vel(robot, q - h * e, qd)) / (2 * h) for e in np.eye(3)], axis=1
        )
        np.testing.assert_allclose(kin_jacobian_dot(robot, q, qd), state_fd, atol=1e-8)


def test_axes_are_unit_and_velocity_is_tangent(robot, rng):
    for _ in range(10):
        q, qd = rng.uniform(-np.pi, np.pi, 3), rng.normal(size=3)
        np.testing.assert_allclose(np.linalg.norm(joint_axes(q), axis=-1), 1.0)
        r = f_kin(robot, q) - robot.pivot_m
        assert abs(f_vel(robot, q, qd) @ r) < 1e-12  # the bat moves on the sphere


def test_bad_shape(robot):
    with pytest.raises(ValueError, match=r"q: expected shape \(\.\.\., 3\), got \(2,\)"):
        f_kin(robot, np.zeros(2))
