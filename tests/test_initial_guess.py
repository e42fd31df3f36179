"""The initial guess (Eq. 42-45)."""

import numpy as np
import pytest

from tloc_core.dynamics import gravity_torques
from tloc_core.initial_guess import HIP_SWEEP_RAD, desired_joint_state, inverse_kinematics, straight_line_forecast
from tloc_core.kinematics import f_kin, kin_jacobian


def _sphere_points(rng, n, robot):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return robot.pivot_m + 0.9 * d


def test_sweep_is_the_papers():
    assert len(HIP_SWEEP_RAD) == 69
    np.testing.assert_allclose(np.rad2deg(HIP_SWEEP_RAD[[0, 1, -1]]), [-170, -165, 170])


def test_inverse_kinematics_round_trips_through_f_kin(robot, rng):
    for p in _sphere_points(rng, 30, robot):
        for q in inverse_kinematics(robot, HIP_SWEEP_RAD, p):
            np.testing.assert_allclose(f_kin(robot, q), p, atol=1e-12)


def test_points_below_the_pivot(robot):
    """atan2 rather than Eq. 43's arctan: a target below the pivot is reached, not mirrored."""
    p = robot.pivot_m + np.array([0.3, 0.1, -0.8]) / np.linalg.norm([0.3, 0.1, -0.8]) * 0.9
    q_d, _ = desired_joint_state(robot, p, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(f_kin(robot, q_d), p, atol=1e-12)


def test_least_motion_and_pseudo_inverse_velocity(robot, rng):
    p = np.array([0.45, 0.636, 1.45])
    v = np.array([0.0, -1.0, 1.414])
    q_now = np.array([0.3, -0.1, 0.2])
    q_d, qd_d = desired_joint_state(robot, p, v, q_now)
    candidates = inverse_kinematics(robot, HIP_SWEEP_RAD, p)
    assert np.sum((q_d - q_now) ** 2) == pytest.approx(np.min(np.sum((candidates - q_now) ** 2, axis=1)))
    J = kin_jacobian(robot, q_d)
    r = f_kin(robot, q_d) - robot.pivot_m
    v_tangent = v - (v @ r) / (r @ r) * r
    np.testing.assert_allclose(J @ qd_d, v_tangent, atol=1e-12)  # the reachable part of v
    np.testing.assert_allclose(qd_d, np.linalg.pinv(J) @ v)  # minimum norm (Eq. 45)


def test_upright_goal_of_experiment_a(robot):
    q_d, qd_d = desired_joint_state(robot, np.array([0, 0, 1.9]), np.array([5.0, 0, 0]), np.zeros(3))
    np.testing.assert_allclose(q_d, 0.0, atol=1e-12)
    np.testing.assert_allclose(qd_d, [0, 5 / 0.9, 0], atol=1e-12)  # axis 2 swings the bat along x


def test_straight_line(robot, model):
    x0 = np.zeros(12)
    xs, us = straight_line_forecast(robot, model, x0, np.array([0.45, 0.636, 1.45]), np.array([0, -1, 1.414]), 10)
    assert xs.shape == (11, 12) and us.shape == (10, 3) and not us.any()
    np.testing.assert_array_equal(xs[0], x0)
    np.testing.assert_allclose(xs[5], 0.5 * (xs[0] + xs[-1]))
    q_d = xs[-1, :3]
    np.testing.assert_allclose(model.K * (xs[-1, 6:9] - q_d), gravity_torques(model, q_d))  # belts hold the bat


def test_pivot_is_not_a_target(robot):
    with pytest.raises(ValueError, match="pivot"):
        inverse_kinematics(robot, HIP_SWEEP_RAD, robot.pivot_m)
