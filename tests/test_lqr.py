"""Tests for tloc_core.lqr: ZOH/Euler discretisation and the affine DP-LQR (Eq. 35-41).

References are independent of the implementation: scipy.linalg.expm of the
augmented matrix, scipy.integrate.solve_ivp, a dense batch (least-squares) solve
of the whole LQ problem, and scipy.linalg.solve_discrete_are.
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from tloc_core.lqr import _TAYLOR_THETAS, discretise_euler, discretise_zoh, dplqr_affine


def rel(a: np.ndarray, b: np.ndarray) -> float:
    """Relative Frobenius error ‖a - b‖ / ‖b‖."""
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


# --------------------------------------------------------------------------- #
# fixtures: continuous augmented systems
# --------------------------------------------------------------------------- #


def flexible_joint_continuous(rng: np.random.Generator, *, Bm: float = 0.05, K: float = 1500.0):
    """One realistic flexible-joint linearisation in augmented form.

    Returns Ā (13, 13) = [[A, c], [0, 0]] and B̄ (13, 3) = [[B], [0]] with
    x = (q, q̇, θ, θ̇), A = [[0, I, 0, 0], [X1, X2, M⁻¹K, 0], [0, 0, 0, I], [K/Bm, 0, -K/Bm, 0]].
    """
    I3, Z3 = np.eye(3), np.zeros((3, 3))
    Kd = K * I3
    U = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    Minv = U @ np.diag(rng.uniform(0.8, 30.0, 3)) @ U.T
    X1 = -Minv @ Kd + 5.0 * rng.standard_normal((3, 3))
    X2 = rng.standard_normal((3, 3))
    A = np.block([[Z3, I3, Z3, Z3], [X1, X2, Minv @ Kd, Z3], [Z3, Z3, Z3, I3], [Kd / Bm, Z3, -Kd / Bm, Z3]])
    c = 10.0 * rng.standard_normal(12)
    B = np.vstack([Z3, Z3, Z3, I3 / Bm])
    A_bar = np.zeros((13, 13))
    A_bar[:12, :12] = A
    A_bar[:12, 12] = c
    B_bar = np.zeros((13, 3))
    B_bar[:12] = B
    return A_bar, B_bar


def realistic_sequence(rng: np.random.Generator, N: int):
    """(N, 13, 13), (N, 13, 3): independent realistic linearisations."""
    pairs = [flexible_joint_continuous(rng) for _ in range(N)]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def random_sequence(rng: np.random.Generator, N: int, n: int, m: int, scale: float = 1.0):
    """(N, n, n), (N, n, m): random augmented systems (zero last rows)."""
    A_bar = scale * rng.standard_normal((N, n, n))
    A_bar[:, -1, :] = 0.0
    B_bar = rng.standard_normal((N, n, m))
    B_bar[:, -1, :] = 0.0
    return A_bar, B_bar


def expm_reference(A_bar: np.ndarray, B_bar: np.ndarray, dt: float):
    """Per step, the top n rows of scipy expm([[Ā, B̄], [0, 0]] dt) as (A_d, B_d)."""
    N, n, m = B_bar.shape
    F = np.zeros((N, n + m, n + m))
    F[:, :n, :n] = A_bar
    F[:, :n, n:] = B_bar
    E = np.array([sla.expm(f * dt) for f in F])
    return E[:, :n, :n], E[:, :n, n:]


# --------------------------------------------------------------------------- #
# discretisation
# --------------------------------------------------------------------------- #


def test_taylor_thresholds_rederived():
    # theta_q solves Σ_{j≥q} θ^j/(j+1)! = 2⁻⁵³ for q = 8, 12, 16.
    u = 2.0**-53
    for q, theta in zip((8, 12, 16), _TAYLOR_THETAS, strict=True):
        h = lambda t, q=q: sum(t**j / math.factorial(j + 1) for j in range(q, q + 80)) - u  # noqa: E731
        assert brentq(h, 1e-6, 4.0, xtol=1e-15) == pytest.approx(theta, rel=1e-12)


@pytest.mark.parametrize("dt", [1e-3, 5e-2])
@pytest.mark.parametrize("kind", ["realistic", "random", "random_large", "random_tiny_dt"])
def test_zoh_matches_expm(kind: str, dt: float):
    rng = np.random.default_rng([len(kind), int(dt * 1e3)])
    if kind == "realistic":
        A_bar, B_bar = realistic_sequence(rng, 24)
    elif kind == "random":
        A_bar, B_bar = random_sequence(rng, 24, 13, 3)
    elif kind == "random_large":  # ‖A dt‖ up to ~50: several squarings
        A_bar, B_bar = random_sequence(rng, 24, 13, 3, scale=30.0)
    else:  # tiny dt: lowest Taylor degree
        A_bar, B_bar = random_sequence(rng, 24, 13, 3)
        dt = dt * 1e-3
    A_d, B_d = discretise_zoh(A_bar, B_bar, dt)
    A_ref, B_ref = expm_reference(A_bar, B_bar, dt)
    assert A_d.shape == A_bar.shape and B_d.shape == B_bar.shape
    for k in range(A_bar.shape[0]):
        top = np.hstack([A_d[k], B_d[k]])
        top_ref = np.hstack([A_ref[k], B_ref[k]])
        assert rel(top, top_ref) <= 1e-12, k
        assert rel(B_d[k], B_ref[k]) <= 1e-12, k
    # Last rows are exact, not merely close.
    e_n = np.zeros(A_bar.shape[1])
    e_n[-1] = 1.0
    assert np.array_equal(A_d[:, -1, :], np.broadcast_to(e_n, A_d[:, -1, :].shape))
    assert np.array_equal(B_d[:, -1, :], np.zeros_like(B_d[:, -1, :]))


@pytest.mark.parametrize("nonzero_fraction", [0.2, 0.45, 0.55, 0.9])
def test_zoh_sparse_and_dense_products_match_expm(nonzero_fraction: float):
    # The powers of X go through its nonzeros when at most half of X is
    # nonzero, else through dgemm: both sides of that switch, and a pattern
    # that changes from step to step (an entry exactly zero at some steps only).
    rng = np.random.default_rng(int(nonzero_fraction * 100))
    A_bar, B_bar = random_sequence(rng, 16, 13, 3, scale=20.0)
    A_bar[:, :12, :12] *= rng.random((16, 12, 12)) < nonzero_fraction
    A_bar[1::3, 3, :] = 0.0  # a zero row at every third step
    for dt in (1e-3, 5e-2):
        A_d, B_d = discretise_zoh(A_bar, B_bar, dt)
        A_ref, B_ref = expm_reference(A_bar, B_bar, dt)
        for k in range(A_bar.shape[0]):
            assert rel(np.hstack([A_d[k], B_d[k]]), np.hstack([A_ref[k], B_ref[k]])) <= 1e-12, (dt, k)


def _expm_longdouble(F: np.ndarray) -> np.ndarray:
    """exp(F) by Taylor + squaring in extended precision (80-bit on x86-64)."""
    F = F.astype(np.longdouble)
    s = max(0, int(np.ceil(np.log2(float(np.abs(F).sum(axis=0).max())))) + 4)
    X = F / np.longdouble(2) ** s
    E = np.eye(F.shape[0], dtype=np.longdouble)
    T = E.copy()
    for k in range(1, 30):
        T = T @ X / np.longdouble(k)
        E = E + T
    for _ in range(s):
        E = E @ E
    return E


@pytest.mark.skipif(np.finfo(np.longdouble).eps > 1e-18, reason="needs extended-precision long double")
@pytest.mark.parametrize("dt", [1e-3, 5e-2])
def test_zoh_matches_extended_precision_reference(dt: float):
    # Sharper than the expm comparison: scipy's own error is ~2e-14 at 50 ms.
    rng = np.random.default_rng(5)
    A_bar, B_bar = realistic_sequence(rng, 4)
    A_d, B_d = discretise_zoh(A_bar, B_bar, dt)
    for k in range(4):
        F = np.zeros((16, 16))
        F[:13, :13], F[:13, 13:] = A_bar[k], B_bar[k]
        ref = _expm_longdouble(F * dt)[:13]
        err = rel(np.hstack([A_d[k], B_d[k]]).astype(np.longdouble), ref)
        assert err <= (1e-15 if dt < 1e-2 else 1e-14)


@pytest.mark.parametrize("n, m", [(2, 1), (5, 2), (9, 4), (13, 0), (20, 3)])
def test_zoh_general_dimensions(n: int, m: int):
    rng = np.random.default_rng(100 * n + m)
    A_bar, B_bar = random_sequence(rng, 6, n, m, scale=3.0)
    for dt in (1e-3, 5e-2, 0.7):
        A_d, B_d = discretise_zoh(A_bar, B_bar, dt)
        A_ref, B_ref = expm_reference(A_bar, B_bar, dt)
        for k in range(6):
            assert rel(np.hstack([A_d[k], B_d[k]]), np.hstack([A_ref[k], B_ref[k]])) <= 1e-12


def test_zoh_state_free_system():
    # n = 1: x̄ = (1) only; exp(0) = 1.
    A_d, B_d = discretise_zoh(np.zeros((3, 1, 1)), np.zeros((3, 1, 2)), 1e-3)
    assert np.array_equal(A_d, np.ones((3, 1, 1))) and np.array_equal(B_d, np.zeros((3, 1, 2)))


def test_zoh_step_independent_of_neighbours():
    # The balancing is warm-started from the previous step; this may only change
    # rounding, never the result: step k alone equals step k within a sequence.
    rng = np.random.default_rng(7)
    A1, B1 = realistic_sequence(rng, 5)
    A2, B2 = random_sequence(rng, 5, 13, 3, scale=10.0)
    A_bar, B_bar = np.concatenate([A1, A2, A1]), np.concatenate([B1, B2, B1])
    A_d, B_d = discretise_zoh(A_bar, B_bar, 1e-3)
    for k in range(A_bar.shape[0]):
        a, b = discretise_zoh(A_bar[k : k + 1], B_bar[k : k + 1], 1e-3)
        assert rel(np.hstack([A_d[k], B_d[k]]), np.hstack([a[0], b[0]])) <= 1e-14


@pytest.mark.parametrize("dt", [1e-3, 5e-2])
def test_zoh_matches_solve_ivp_with_constant_input(dt: float):
    # One step of the continuous affine system ẋ = A x + c + B u with u held
    # constant (what the firmware does) equals x̄₁ = A_d x̄₀ + B_d u.
    rng = np.random.default_rng(11)
    A_bar, B_bar = realistic_sequence(rng, 3)
    A_d, B_d = discretise_zoh(A_bar, B_bar, dt)
    for k in range(3):
        x0 = np.append(rng.standard_normal(12), 1.0)
        u = rng.standard_normal(3)
        sol = solve_ivp(
            lambda t, x, k=k, u=u: A_bar[k] @ x + B_bar[k] @ u,
            (0.0, dt),
            x0,
            method="DOP853",
            rtol=1e-11,
            atol=1e-12,
        )
        x1_ref = sol.y[:, -1]
        x1 = A_d[k] @ x0 + B_d[k] @ u
        assert rel(x1, x1_ref) <= 1e-9
        assert x1[-1] == 1.0


def test_euler_is_first_order_taylor():
    rng = np.random.default_rng(3)
    A_bar, B_bar = realistic_sequence(rng, 4)
    dt = 1e-3
    A_d, B_d = discretise_euler(A_bar, B_bar, dt)
    # [[A_d, B_d], [0, I]] = I + F dt  (Eq. 38)
    n, m = 13, 3
    for k in range(4):
        F = np.zeros((n + m, n + m))
        F[:n, :n], F[:n, n:] = A_bar[k], B_bar[k]
        expected = np.eye(n + m) + F * dt
        np.testing.assert_allclose(A_d[k], expected[:n, :n], rtol=0, atol=1e-15)
        np.testing.assert_allclose(B_d[k], expected[:n, n:], rtol=0, atol=1e-15)
    assert np.array_equal(A_d[:, -1, :-1], np.zeros((4, n - 1))) and np.all(A_d[:, -1, -1] == 1.0)
    assert np.array_equal(B_d[:, -1, :], np.zeros((4, m)))
    # Euler is first order: its one-step error vs the exact ZOH is O(dt²).
    A_r, B_r = random_sequence(rng, 4, 7, 2)
    errs = []
    for h in (1e-3, 5e-4):
        A_e, B_e = discretise_euler(A_r, B_r, h)
        A_z, B_z = discretise_zoh(A_r, B_r, h)
        errs.append(np.linalg.norm(np.concatenate([A_e - A_z, B_e - B_z], axis=2)))
    assert errs[0] / errs[1] == pytest.approx(4.0, rel=0.01)


# --------------------------------------------------------------------------- #
# DP-LQR vs an independent dense batch solution
# --------------------------------------------------------------------------- #


def random_affine_lq(rng: np.random.Generator, N: int, n: int, m: int, *, cross: bool):
    """Random time-varying affine LQ problem in augmented form (last state = 1)."""
    A = np.zeros((N, n, n))
    A[:, : n - 1, : n - 1] = np.eye(n - 1) + 0.4 * rng.standard_normal((N, n - 1, n - 1)) / np.sqrt(n)
    A[:, : n - 1, n - 1] = rng.standard_normal((N, n - 1))  # affine term c_k
    A[:, n - 1, n - 1] = 1.0  # last row e_nᵀ
    B = np.zeros((N, n, m))
    B[:, : n - 1] = rng.standard_normal((N, n - 1, m))  # last row 0
    # Stage cost [x̄; u]ᵀ W [x̄; u] with W = MᵀM + diag(0, δI): PSD, R block SPD.
    Q = np.empty((N, n, n))
    R = np.empty((N, m, m))
    S = np.empty((N, m, n))
    for k in range(N):
        M = rng.standard_normal((n + m + 2, n + m))
        W = M.T @ M
        W[n:, n:] += 0.5 * np.eye(m)
        if not cross:
            W[n:, :n] = 0.0
            W[:n, n:] = 0.0
        Q[k], R[k], S[k] = W[:n, :n], W[n:, n:], W[n:, :n]
    J_f = rng.standard_normal((n + 1, n))
    Q_f = J_f.T @ J_f
    return A, B, Q, R, Q_f, (S if cross else None)


def batch_lq(A, B, Q, R, Q_f, S):
    """Dense solution of the LQ problem as one quadratic program in U = (u_0, …, u_{N-1}).

    With X = (x̄_0, …, x̄_N) = Sx x̄_0 + Su U the cost is
    J = Xᵀ Qb X + Uᵀ Rb U + 2 Uᵀ Sb X = Uᵀ H U + 2 Uᵀ G x̄_0 + x̄_0ᵀ C x̄_0.
    Returns (Umap, Pmap): U* = Umap x̄_0 and J* = x̄_0ᵀ Pmap x̄_0.
    """
    N, n, m = B.shape
    Sx = np.zeros(((N + 1) * n, n))
    Su = np.zeros(((N + 1) * n, N * m))
    Sx[:n] = np.eye(n)
    for k in range(N):
        rows, prev = slice((k + 1) * n, (k + 2) * n), slice(k * n, (k + 1) * n)
        Sx[rows] = A[k] @ Sx[prev]
        Su[rows] = A[k] @ Su[prev]
        Su[rows, k * m : (k + 1) * m] += B[k]
    Qb = sla.block_diag(*Q, Q_f)
    Rb = sla.block_diag(*R)
    Sb = np.zeros((N * m, (N + 1) * n))
    if S is not None:
        for k in range(N):
            Sb[k * m : (k + 1) * m, k * n : (k + 1) * n] = S[k]
    H = Su.T @ Qb @ Su + Rb + Sb @ Su + Su.T @ Sb.T
    G = Su.T @ Qb @ Sx + Sb @ Sx
    C = Sx.T @ Qb @ Sx
    Umap = -np.linalg.solve(H, G)
    Pmap = C + G.T @ Umap
    return Umap, 0.5 * (Pmap + Pmap.T)


def rollout(A, B, K, x0):
    """Closed-loop x̄_{k+1} = (A_k + B_k K_k) x̄_k; returns (X (N+1, n), U (N, m))."""
    N, n, m = B.shape
    X = np.empty((N + 1, n))
    U = np.empty((N, m))
    X[0] = x0
    for k in range(N):
        U[k] = K[k] @ X[k]
        X[k + 1] = A[k] @ X[k] + B[k] @ U[k]
    return X, U


def trajectory_cost(X, U, Q, R, Q_f, S):
    J = X[-1] @ Q_f @ X[-1]
    for k in range(U.shape[0]):
        J += X[k] @ Q[k] @ X[k] + U[k] @ R[k] @ U[k]
        if S is not None:
            J += 2.0 * U[k] @ S[k] @ X[k]
    return J


@pytest.mark.parametrize("cross", [False, True])
def test_dplqr_linear_terms_are_the_last_column_of_Q(cross: bool):
    # q_k adds 2 q_kᵀ x̄ = x̄ᵀ(q_k e_nᵀ + e_n q_kᵀ)x̄: the same problem as that written into every Q_k,
    # against the batch solution; with Q's last column zero (the optimiser's proximal term), bit for bit.
    rng = np.random.default_rng(40 + cross)
    N, n, m = 12, 6, 2
    A, B, Q, R, Q_f, S = random_affine_lq(rng, N, n, m, cross=cross)
    Q_c = Q[0].copy()
    q = rng.standard_normal((N, n))
    Q_k = np.broadcast_to(Q_c, (N, n, n)).copy()
    Q_k[:, :, -1] += q
    Q_k[:, -1, :] += q
    K, P = dplqr_affine(A, B, Q_c, R, Q_f, q=q, S=S)
    for k in range(N):
        Umap, Pmap = batch_lq(A[k:], B[k:], Q_k[k:], R[k:], Q_f, None if S is None else S[k:])
        assert rel(K[k], Umap[:m]) <= 1e-8, k
        assert rel(P[k], Pmap) <= 1e-8, k
    Q_c[:, -1] = Q_c[-1, :] = 0.0
    Q_k = np.broadcast_to(Q_c, (N, n, n)).copy()
    Q_k[:, :-1, -1] = Q_k[:, -1, :-1] = q[:, :-1]
    Q_k[:, -1, -1] = 2.0 * q[:, -1]
    for all_cost_to_go in (True, False):
        K_q, P_q = dplqr_affine(A, B, Q_c, R, Q_f, q=q, S=S, all_cost_to_go=all_cost_to_go)
        K_Q, P_Q = dplqr_affine(A, B, Q_k, R, Q_f, S=S, all_cost_to_go=all_cost_to_go)
        assert np.array_equal(K_q, K_Q) and np.array_equal(P_q, P_Q)


@pytest.mark.parametrize("cross", [False, True])
def test_dplqr_matches_dense_batch_solution(cross: bool):
    rng = np.random.default_rng(20 + cross)
    N, n, m = 12, 6, 2
    A, B, Q, R, Q_f, S = random_affine_lq(rng, N, n, m, cross=cross)
    K, P = dplqr_affine(A, B, Q, R, Q_f, S=S)
    assert K.shape == (N, m, n) and P.shape == (N + 1, n, n)
    assert np.array_equal(P[N], Q_f)
    assert np.array_equal(P, P.transpose(0, 2, 1))

    # Gains and cost-to-go for every k from the batch solution of the tail problem.
    for k in range(N):
        Umap, Pmap = batch_lq(A[k:], B[k:], Q[k:], R[k:], Q_f, None if S is None else S[k:])
        assert rel(K[k], Umap[:m]) <= 1e-8, k
        assert rel(P[k], Pmap) <= 1e-8, k

    # Optimal U, cost and closed-loop rollout from one x̄_0 = (x_0, 1).
    Umap, Pmap = batch_lq(A, B, Q, R, Q_f, S)
    x0 = np.append(rng.standard_normal(n - 1), 1.0)
    U_batch = (Umap @ x0).reshape(N, m)
    J_batch = x0 @ Pmap @ x0
    assert rel(K[0] @ x0, U_batch[0]) <= 1e-8
    assert x0 @ P[0] @ x0 == pytest.approx(J_batch, rel=1e-8)
    X_cl, U_cl = rollout(A, B, K, x0)
    assert np.all(X_cl[:, -1] == 1.0)
    for k in range(N):
        assert rel(U_cl[k], U_batch[k]) <= 1e-8, k
    assert trajectory_cost(X_cl, U_cl, Q, R, Q_f, S) == pytest.approx(J_batch, rel=1e-8)


def test_dplqr_broadcast_and_symmetric_part():
    rng = np.random.default_rng(5)
    N, n, m = 9, 5, 2
    A, B, _, _, Q_f, _ = random_affine_lq(rng, N, n, m, cross=False)
    J = rng.standard_normal((n, n))
    Q1 = J.T @ J
    R1 = np.array([[2.0, 0.3], [0.3, 1.0]])
    K_b, P_b = dplqr_affine(A, B, Q1, R1, Q_f)
    K_t, P_t = dplqr_affine(A, B, np.tile(Q1, (N, 1, 1)), np.tile(R1, (N, 1, 1)), Q_f)
    np.testing.assert_array_equal(K_b, K_t)
    np.testing.assert_array_equal(P_b, P_t)
    # Only sym(Q) enters x̄ᵀQx̄: a skew part must not change anything.
    skew = rng.standard_normal((n, n))
    skew = skew - skew.T
    K_s, P_s = dplqr_affine(A, B, Q1 + skew, R1, Q_f + skew)
    np.testing.assert_allclose(K_s, K_b, rtol=1e-13, atol=1e-13 * np.abs(K_b).max())
    np.testing.assert_allclose(P_s, P_b, rtol=1e-13, atol=1e-13 * np.abs(P_b).max())


@pytest.mark.parametrize("cross", [False, True])
def test_dplqr_long_horizon_matches_dare(cross: bool):
    # Time-invariant, non-affine system: the recursion converges to the DARE.
    rng = np.random.default_rng(30 + cross)
    n, m, N = 4, 2, 400
    A0 = rng.standard_normal((n, n))
    A0 *= 1.1 / np.abs(np.linalg.eigvals(A0)).max()  # open-loop unstable
    B0 = rng.standard_normal((n, m))
    Jq = rng.standard_normal((n, n))
    Q0 = Jq.T @ Jq + 0.1 * np.eye(n)
    R0 = np.diag([1.0, 0.5])
    S0 = 0.1 * rng.standard_normal((m, n)) if cross else np.zeros((m, n))
    A, B = np.tile(A0, (N, 1, 1)), np.tile(B0, (N, 1, 1))
    K, P = dplqr_affine(A, B, Q0, R0, np.zeros((n, n)), S=np.tile(S0, (N, 1, 1)) if cross else None)
    # scipy's cost is xᵀQx + uᵀRu + 2xᵀ s u, i.e. s = Sᵀ.
    P_inf = sla.solve_discrete_are(A0, B0, Q0, R0, s=S0.T)
    K_inf = -np.linalg.solve(R0 + B0.T @ P_inf @ B0, B0.T @ P_inf @ A0 + S0)
    assert rel(P[0], P_inf) <= 1e-9
    assert rel(K[0], K_inf) <= 1e-9


# --------------------------------------------------------------------------- #
# bad input
# --------------------------------------------------------------------------- #


def _good_lq():
    rng = np.random.default_rng(0)
    return random_affine_lq(rng, 4, 5, 2, cross=True)


@pytest.mark.parametrize(
    "name, value, match",
    [
        ("A", np.zeros((3, 4)), r"A must have shape \(N, n, n\).*got \(3, 4\)"),
        ("A", np.zeros((4, 5, 4)), r"A must have shape \(N, n, n\)"),
        ("B", np.zeros((4, 4, 2)), r"B must have shape \(N, n, m\) = \(4, 5, m\)"),
        ("B", np.zeros((3, 5, 2)), r"B must have shape \(N, n, m\)"),
        ("Q", np.zeros((4, 4, 4)), r"Q must have shape \(N, n, n\) = \(4, 5, 5\)"),
        ("Q", np.zeros((5,)), r"Q must have shape \(N, n, n\) or \(n, n\)"),
        ("R", np.eye(3), r"R must have shape \(m, m\) = \(2, 2\)"),
        ("R", np.zeros((3, 2, 2)), r"R must have shape \(N, m, m\) = \(4, 2, 2\)"),
        ("Q_f", np.eye(4), r"Q_f must have shape \(n, n\) = \(5, 5\)"),
        ("S", np.zeros((4, 5, 2)), r"S must have shape \(N, m, n\) = \(4, 2, 5\)"),
        ("q", np.zeros((4, 4)), r"q must have shape \(N, n\) = \(4, 5\)"),
        ("q", np.zeros((4, 5, 1)), r"q must have shape \(N, n\), got \(4, 5, 1\)"),
    ],
)
def test_dplqr_rejects_bad_shapes(name, value, match):
    A, B, Q, R, Q_f, S = _good_lq()
    args = dict(A=A, B=B, Q=Q, R=R, Q_f=Q_f, S=S)
    args[name] = value
    with pytest.raises(ValueError, match=match):
        dplqr_affine(**args)


@pytest.mark.parametrize("name", ["A", "B", "Q", "R", "Q_f", "S", "q"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_dplqr_rejects_non_finite(name, bad):
    A, B, Q, R, Q_f, S = _good_lq()
    args = dict(A=A, B=B, Q=Q, R=R, Q_f=Q_f, S=S, q=np.zeros((4, 5)))
    arr = args[name].copy()
    arr.flat[3] = bad
    args[name] = arr
    with pytest.raises(ValueError, match=rf"^{name} must be finite"):
        dplqr_affine(**args)


@pytest.mark.parametrize("fn", [discretise_zoh, discretise_euler])
def test_discretise_without_the_finiteness_check(fn):
    # check_finite=False skips only the pass over the inputs' values: the same numbers on
    # finite input, shapes and the augmented form still checked.
    rng = np.random.default_rng(2)
    A_bar, B_bar = realistic_sequence(rng, 4)
    for got, want in zip(fn(A_bar, B_bar, 1e-3, check_finite=False), fn(A_bar, B_bar, 1e-3), strict=True):
        assert np.array_equal(got, want)
    A_row = A_bar.copy()
    A_row[2, -1, 0] = 1e-3
    with pytest.raises(ValueError, match="A_bar must be in augmented form with a zero last row.*time step 2"):
        fn(A_row, B_bar, 1e-3, check_finite=False)


@pytest.mark.parametrize("fn", [discretise_zoh, discretise_euler])
def test_discretise_into_its_input(fn):
    # overwrite_input=True writes the same numbers into Ā, B̄ (each step is read before it is written).
    rng = np.random.default_rng(4)
    A_bar, B_bar = realistic_sequence(rng, 5)
    A_ref, B_ref = fn(A_bar, B_bar, 1e-3)
    A_in, B_in = A_bar.copy(), B_bar.copy()
    A_d, B_d = fn(A_in, B_in, 1e-3, overwrite_input=True)
    assert A_d is A_in and B_d is B_in
    assert np.array_equal(A_d, A_ref) and np.array_equal(B_d, B_ref)


def test_dplqr_without_the_finiteness_check():
    # The same gains on finite input; a NaN in A, no longer rejected up front, shows in the
    # result (non-finite gains or an H_k that is not positive definite), never as finite gains.
    A, B, Q, R, Q_f, S = _good_lq()
    for got, want in zip(dplqr_affine(A, B, Q, R, Q_f, S=S, check_finite=False), dplqr_affine(A, B, Q, R, Q_f, S=S), strict=True):
        assert np.array_equal(got, want)
    for k in range(A.shape[0]):
        A_nan = A.copy()
        A_nan[k, 1, 2] = np.nan
        try:
            K, _ = dplqr_affine(A_nan, B, Q, R, Q_f, check_finite=False)
        except ValueError as e:
            assert "must be positive definite" in str(e)
        else:
            assert not np.all(np.isfinite(K))
    R_nan = R.copy()
    R_nan.flat[0] = np.nan
    with pytest.raises(ValueError, match="^R must be finite"):
        dplqr_affine(A, B, Q, R_nan, Q_f, check_finite=False)


@pytest.mark.parametrize("N", [0, 1, 4])
def test_dplqr_with_only_the_first_cost_to_go(N):
    # all_cost_to_go=False keeps two slots: the same gains and P_0, bit for bit.
    rng = np.random.default_rng(3)
    A, B, Q, R, Q_f, S = random_affine_lq(rng, N, 5, 2, cross=True)
    K_all, P_all = dplqr_affine(A, B, Q, R, Q_f, S=S)
    K_one, P_one = dplqr_affine(A, B, Q, R, Q_f, S=S, all_cost_to_go=False)
    assert P_all.shape == (N + 1, 5, 5) and P_one.shape == (1, 5, 5)
    assert np.array_equal(K_one, K_all) and np.array_equal(P_one[0], P_all[0])


def test_dplqr_rejects_non_pd_R_and_non_convex_problem():
    A, B, Q, R, Q_f, S = _good_lq()
    R_bad = R.copy()
    R_bad[2] = np.diag([1.0, 0.0])  # PSD but singular
    with pytest.raises(ValueError, match=r"R must be symmetric positive definite, got R\[2\]"):
        dplqr_affine(A, B, Q, R_bad, Q_f)
    with pytest.raises(ValueError, match="R must be symmetric positive definite"):
        dplqr_affine(A, B, Q, -np.eye(2), Q_f)
    # Strongly negative final cost: R + BᵀPB becomes indefinite.
    with pytest.raises(ValueError, match=r"must be positive definite, but is not at k = 3"):
        dplqr_affine(A, B, Q, R, -1e6 * np.eye(5))


def test_dplqr_rejects_complex():
    A, B, Q, R, Q_f, _ = _good_lq()
    with pytest.raises(ValueError, match="A must be a real float array"):
        dplqr_affine(A.astype(complex), B, Q, R, Q_f)


@pytest.mark.parametrize("fn", [discretise_zoh, discretise_euler])
def test_discretise_rejects_bad_input(fn):
    rng = np.random.default_rng(1)
    A_bar, B_bar = random_sequence(rng, 3, 5, 2)
    with pytest.raises(ValueError, match=r"A_bar must have shape \(N, n, n\).*got \(5, 5\)"):
        fn(A_bar[0], B_bar, 1e-3)
    with pytest.raises(ValueError, match=r"A_bar must have shape \(N, n, n\) with n >= 1, got \(3, 5, 4\)"):
        fn(A_bar[:, :, :4], B_bar, 1e-3)
    with pytest.raises(ValueError, match=r"B_bar must have shape \(N, n, m\) = \(3, 5, m\)"):
        fn(A_bar, B_bar[:2], 1e-3)
    for dt in (0.0, -1e-3, np.nan, np.inf, "1ms", None):
        with pytest.raises(ValueError, match="dt must be a positive finite float"):
            fn(A_bar, B_bar, dt)
    A_nan = A_bar.copy()
    A_nan[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match=r"A_bar must be finite, got nan at index \(1, 2, 3\)"):
        fn(A_nan, B_bar, 1e-3)
    B_inf = B_bar.copy()
    B_inf[0, 0, 1] = -np.inf
    with pytest.raises(ValueError, match="B_bar must be finite"):
        fn(A_bar, B_inf, 1e-3)
    A_row = A_bar.copy()
    A_row[2, -1, 0] = 1e-3
    with pytest.raises(ValueError, match="A_bar must be in augmented form with a zero last row.*time step 2"):
        fn(A_row, B_bar, 1e-3)
    B_row = B_bar.copy()
    B_row[1, -1, 1] = 1.0
    with pytest.raises(ValueError, match="B_bar must be in augmented form.*time step 1"):
        fn(A_bar, B_row, 1e-3)


def test_zoh_rejects_overflowing_matrix():
    A_bar = np.zeros((2, 3, 3))
    A_bar[1, :2, :2] = 1e100
    with pytest.raises(ValueError, match=r"‖A_bar\[1\]‖₁·dt must be small enough"):
        discretise_zoh(A_bar, np.zeros((2, 3, 1)), 1e-3)
