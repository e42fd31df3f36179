"""The compiled augmented models against their numpy reference built from f_dyn_jacobians (Eq. 20-24)."""

import numpy as np
import pytest
from conftest import random_state

from tloc_core.dynamics import f_dyn_jacobians
from tloc_core.linearise import augmented_models
from tloc_core.lqr import discretise_zoh

T_S = 1e-3


def _reference(model, x, u, d):
    """Ā, B̄ built with numpy from f_dyn_jacobians, as the optimiser did before the compiled pass."""
    N = u.shape[0]
    xdot, A, B = f_dyn_jacobians(model, x, u + d)
    c = xdot - np.einsum("nij,nj->ni", A, x) - np.einsum("nij,nj->ni", B, u)
    A_bar = np.zeros((N, 13, 13))
    A_bar[:, :12, :12], A_bar[:, :12, 12] = A, c
    B_bar = np.zeros((N, 13, 3))
    B_bar[:, :12] = B
    return A_bar, B_bar


def _forecast_like(rng, N):
    x = np.stack([random_state(rng) for _ in range(N)])
    return x, rng.uniform(-40.0, 40.0, (N, 3)), rng.uniform(-5.0, 5.0, 3)


@pytest.mark.parametrize("N", [1, 2, 50, 300])
def test_equals_the_reference_to_rounding(model, rng, N):
    x, u, d = _forecast_like(rng, N)
    A_bar, B_bar = augmented_models(model, x, u, disturbance=d)
    A_ref, B_ref = _reference(model, x, u, d)
    # The Jacobians are the same kernel's, bit for bit; only c's summation order differs.
    np.testing.assert_array_equal(A_bar[:, :, :12], A_ref[:, :, :12])
    np.testing.assert_array_equal(B_bar, B_ref)
    np.testing.assert_array_equal(A_bar[:, 12], 0.0)
    # c = ẋ − A x − B u: relative to the sum of the magnitudes of its terms (what rounding scales with).
    size = np.abs(A_ref[:, :12]) @ np.abs(np.concatenate([x, np.ones((N, 1))], axis=1))[..., None]
    size = size[..., 0] + (np.abs(B_ref[:, :12]) @ np.abs(u)[..., None])[..., 0]
    assert np.max(np.abs(A_bar[:, :12, 12] - A_ref[:, :12, 12]) / size) < 7e-16  # measured 2.2e-16
    # And through the ZOH (what the optimiser uses): per step, relative to its largest entry.
    A_d, B_d = discretise_zoh(A_bar, B_bar, T_S)
    A_dref, B_dref = discretise_zoh(A_ref, B_ref, T_S)
    assert np.max(np.abs(A_d - A_dref).max(axis=(1, 2)) / np.abs(A_dref).max(axis=(1, 2))) < 1e-15  # measured 2.4e-16
    np.testing.assert_array_equal(B_d, B_dref)  # Γ_B does not see c


def test_the_disturbance_only_shifts_the_affine_term_by_b_d(model, rng):
    x, u, _ = _forecast_like(rng, 20)
    d = np.array([3.0, -2.0, 1.0])
    A0, B0 = augmented_models(model, x, u, disturbance=np.zeros(3))
    A1, B1 = augmented_models(model, x, u, disturbance=d)
    np.testing.assert_array_equal(A1[:, :, :12], A0[:, :, :12])
    np.testing.assert_array_equal(B1, B0)
    # f is affine in u with a constant ∂f/∂u, so c moves by B d exactly (up to rounding of the sums).
    np.testing.assert_allclose(A1[:, :12, 12] - A0[:, :12, 12], B0[:, :12] @ d, rtol=0, atol=1.2e-12)  # measured 4e-13


@pytest.mark.parametrize(
    "x, u, d, message",
    [
        (np.zeros((3, 11)), np.zeros((3, 3)), np.zeros(3), "x_star, u_star: expected shapes"),
        (np.zeros((3, 12)), np.zeros((2, 3)), np.zeros(3), "x_star, u_star: expected shapes"),
        (np.zeros((3, 12)), np.zeros((3, 3)), np.zeros(2), "disturbance: expected shape"),
        (np.full((3, 12), np.nan), np.zeros((3, 3)), np.zeros(3), "expected finite values"),
    ],
)
def test_bad_input(model, x, u, d, message):
    with pytest.raises(ValueError, match=message):
        augmented_models(model, x, u, disturbance=d)
