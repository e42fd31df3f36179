"""The linearised costs (Eq. 25-34) against the nonlinear ones."""

import numpy as np
import pytest
from conftest import random_state

from tloc_core.costs import (
    final_cost,
    final_residual,
    final_residual_and_jacobian,
    final_residual_jacobian,
    linearise_final_cost,
    torque_cost,
    vibration_cost,
)
from tloc_core.params import Weights

W = Weights()


def _bar(x):
    return np.append(x, 1.0)


def test_linearised_final_cost_is_exact_at_the_point_and_first_order_nearby(robot, rng):
    p, v = np.array([0.3, 0.2, 1.7]), np.array([1.0, -2.0, 0.5])
    for _ in range(10):
        x = random_state(rng)
        Qf = linearise_final_cost(robot, x, p, v, W)
        np.testing.assert_array_equal(Qf, Qf.T)  # exactly: the DP relies on it
        # Eq. 26-28 in numpy from the numpy residual and Jacobian: J̄ᵀ W J̄, J̄ = [J_f, f_pv − J_f x].
        J = final_residual_jacobian(robot, x)
        J_bar = np.hstack([J, (final_residual(robot, x, p, v) - J @ x)[:, None]])
        np.testing.assert_allclose(Qf, J_bar.T @ np.diag([W.q_p] * 3 + [W.q_v] * 3) @ J_bar, rtol=1e-12, atol=1e-12 * np.abs(Qf).max())
        assert _bar(x) @ Qf @ _bar(x) == pytest.approx(final_cost(robot, x, p, v, W), rel=1e-12)
        # Gradients agree at the linearisation point (Gauss-Newton is exact to first order).
        h = 1e-7
        fd = np.array([(final_cost(robot, x + h * e, p, v, W) - final_cost(robot, x - h * e, p, v, W)) / (2 * h) for e in np.eye(12)])
        np.testing.assert_allclose(2 * (Qf @ _bar(x))[:12], fd, rtol=1e-5, atol=1e-3)
        # Away from it the quadratic is the cost of the linearised residual J̄ x̄.
        dx = rng.normal(scale=1e-3, size=12)
        r_lin = final_residual(robot, x, p, v) + final_residual_jacobian(robot, x) @ dx
        lin_cost = W.q_p * r_lin[:3] @ r_lin[:3] + W.q_v * r_lin[3:] @ r_lin[3:]
        assert _bar(x + dx) @ Qf @ _bar(x + dx) == pytest.approx(lin_cost, rel=1e-9)


def test_final_residual_jacobian_against_differences(robot, rng):
    p, v = np.zeros(3), np.zeros(3)
    h = 1e-6
    x = random_state(rng)
    fd = np.stack([(final_residual(robot, x + h * e, p, v) - final_residual(robot, x - h * e, p, v)) / (2 * h) for e in np.eye(12)], 1)
    np.testing.assert_allclose(final_residual_jacobian(robot, x), fd, atol=1e-8)


def test_compiled_residual_and_jacobian_equal_the_numpy_versions(robot, rng):
    for _ in range(20):
        x, p, v = random_state(rng), rng.normal(size=3), rng.normal(size=3)
        residual, jacobian = final_residual_and_jacobian(robot, x, p, v)
        np.testing.assert_allclose(residual, final_residual(robot, x, p, v), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(jacobian, final_residual_jacobian(robot, x), rtol=1e-13, atol=1e-13)


def test_read_only_inputs_need_no_second_compilation(robot, rng):
    """A decoded goal holds read-only arrays; numba would compile the kernel again for them, mid-run."""
    from tloc_core import costs

    x, p, v = random_state(rng), rng.normal(size=3), rng.normal(size=3)
    final_residual_and_jacobian(robot, x, p, v)
    before = len(costs._final_residual_kernel.signatures)
    for a in (x, p, v):
        a.flags.writeable = False
    final_residual_and_jacobian(robot, x, p, v)
    final_residual_and_jacobian(robot, np.stack([x, x])[:, 0:12][1], p[::1], v)
    assert len(costs._final_residual_kernel.signatures) == before


def test_vibration_and_torque_costs(rng):
    Q = vibration_cost(Weights(q_vib=2.5))
    x = rng.normal(size=12)
    assert _bar(x) @ Q @ _bar(x) == pytest.approx(2.5 * np.sum((x[3:6] - x[9:12]) ** 2))
    assert np.all(Q[12] == 0) and np.all(Q[:, 12] == 0)  # f_vib is linear: no affine part
    np.testing.assert_array_equal(torque_cost(Weights(r_tau=0.01)), 0.01 * np.eye(3))
    np.testing.assert_allclose(vibration_cost(W, scale=1e-3), 1e-3 * vibration_cost(W))


def test_bad_state(robot):
    with pytest.raises(ValueError, match=r"x_star: expected shape \(12,\)"):
        linearise_final_cost(robot, np.zeros(13), np.zeros(3), np.zeros(3), W)
