"""The continuous affine models along a forecast in one compiled pass (Eq. 20-24).

Problem: for each step n of the forecast (x*_n, u*_n), n = 0 … N − 1, with the
controller's model f_dyn(x, u + d̂) (d̂ a constant motor torque),

    A_n = ∂f/∂x,  B_n = ∂f/∂u           at (x*_n, u*_n + d̂)            (Eq. 20)
    c_n = f(x*_n, u*_n + d̂) − A_n x*_n − B_n u*_n                       (Eq. 21)
    Ā_n = [[A_n, c_n], [0, 0]],   B̄_n = [[B_n], [0]]                    (Eq. 22-24)

in the augmented form x̄ = (x, 1) that lqr.discretise_zoh / discretise_euler
take. The same as building them with numpy from ``f_dyn_jacobians`` (the
reference the tests check against), but the Jacobian kernel writes straight
into the blocks of Ā, B̄ and c is summed in the same kernel: no (N, 12, 12)
Jacobians copied into the augmented arrays and no einsum over the horizon.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .checks import all_finite
from .dynamics import Model, _f_dyn_jacobian_kernel

__all__ = ["augmented_models"]


@njit(cache=True)
def _augmented_models_kernel(x, u, dist, inertia, mass_com, g, Bm, K, D, A_bar, B_bar) -> None:
    # The exact Jacobians written straight into the blocks of Ā, B̄
    # (dynamics._f_dyn_jacobian_kernel on views), then c (Eq. 21) and the
    # zero last rows of the augmented form (Eq. 23-24).
    N = u.shape[0]
    um = np.empty((N, 3))
    xdot = np.empty((N, 12))
    for n in range(N):
        for i in range(3):
            um[n, i] = u[n, i] + dist[i]
    _f_dyn_jacobian_kernel(x, um, inertia, mass_com, g, Bm, K, D, xdot, A_bar[:, :12, :12], B_bar[:, :12, :])
    for n in range(N):
        for i in range(12):
            ax = 0.0
            for j in range(12):
                ax += A_bar[n, i, j] * x[n, j]
            bu = 0.0
            for j in range(3):
                bu += B_bar[n, i, j] * u[n, j]
            A_bar[n, i, 12] = xdot[n, i] - ax - bu
        for j in range(13):
            A_bar[n, 12, j] = 0.0
        for j in range(3):
            B_bar[n, 12, j] = 0.0


def augmented_models(
    model: Model, x_star: np.ndarray, u_star: np.ndarray, *, disturbance: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous augmented Ā_n, B̄_n of f_dyn(x, u + d̂) along a forecast (Eq. 20-24).

    Args:
        model: the controller's model.
        x_star: linearisation points x*_n, (N, 12) (the forecast without its final state).
        u_star: inputs u*_n, (N, 3) [N m].
        disturbance: d̂, (3,) [N m]; it shifts only the affine term c_n.

    Returns:
        A_bar: (N, 13, 13) [[A_n, c_n], [0, 0]], last row exactly 0 [1/s].
        B_bar: (N, 13, 3) [[B_n], [0]], last row exactly 0.

    Raises:
        ValueError: on wrong shapes or non-finite values.
    """
    x = np.ascontiguousarray(x_star, dtype=float)
    u = np.ascontiguousarray(u_star, dtype=float)
    d = np.ascontiguousarray(disturbance, dtype=float)
    if x.ndim != 2 or x.shape[1] != 12 or u.shape != (x.shape[0], 3):
        raise ValueError(f"x_star, u_star: expected shapes (N, 12) and (N, 3), got {x.shape} and {u.shape}")
    if d.shape != (3,):
        raise ValueError(f"disturbance: expected shape (3,), got {d.shape}")
    if not (all_finite(x) and all_finite(u) and all_finite(d)):
        raise ValueError("x_star, u_star, disturbance: expected finite values, got NaN or inf")
    N = x.shape[0]
    A_bar, B_bar = np.empty((N, 13, 13)), np.empty((N, 13, 3))
    _augmented_models_kernel(x, u, d, model.inertia, model.mass_com, model.gravity, model.B, model.K, model.D,
                             A_bar, B_bar)
    return A_bar, B_bar
