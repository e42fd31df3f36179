r"""Discretisation and finite-horizon LQR for the affine, time-varying LQ problem.

Paper: Schütte & Frese, Sections 5.2-5.3 (Eq. 35-41).  Everything here is a pure
function over arrays with time as axis 0; the hot loops are numba kernels.

Notation
--------
``N`` time steps, augmented state dimension ``n`` (``x̄ = (x, 1)``, so ``x`` has
``n - 1`` components; 13 in the project), input dimension ``m`` (3).

Continuous affine linearisation at step k (Eq. 22-24)::

    d/dt x̄ = Ā_k x̄ + B̄_k u,     Ā_k = [[A_k, c_k], [0, 0]],   B̄_k = [[B_k], [0]]

Discretisation with sample time dt (Eq. 35-38)::

    exp([[Ā_k, B̄_k], [0, 0]] dt) = [[A_d,k, B_d,k], [0, I]]      (ZOH, exact)
    A_d,k = I + Ā_k dt,  B_d,k = B̄_k dt                           (Euler, Eq. 38)

Discrete LQ problem solved by :func:`dplqr_affine` (Eq. 39, plus a cross term)::

    minimise   J = x̄_Nᵀ Q_f x̄_N + Σ_{k=0}^{N-1} ( x̄_kᵀ Q_k x̄_k + 2 q_kᵀ x̄_k + u_kᵀ R_k u_k + 2 u_kᵀ S_k x̄_k )
    subject to x̄_{k+1} = A_k x̄_k + B_k u_k,    x̄_0 given.

Backward Riccati recursion (Eq. 40-41), P_N = Q_f::

    H_k = R_k + B_kᵀ P_{k+1} B_k                       (m, m), SPD
    G_k = B_kᵀ P_{k+1} A_k + S_k                       (m, n)
    K_k = -H_k⁻¹ G_k                                   u_k = K_k x̄_k
    P_k = Q_k + A_kᵀ P_{k+1} A_k - G_kᵀ H_k⁻¹ G_k      optimal cost x̄_0ᵀ P_0 x̄_0

Because the last state component is the constant 1, the affine terms (c_k, the
linear cost terms) live in the last row/column of the matrices and the plain LQ
recursion handles them without special cases: 2 q_kᵀ x̄_k is the state cost
q_k e_nᵀ + e_n q_kᵀ, which the recursion adds to Q_k itself when q is given
(so that a constant Q need not be copied into every step).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .checks import all_finite

__all__ = ["discretise_zoh", "discretise_euler", "dplqr_affine"]

# Truncation thresholds for the degree-q Taylor polynomial of exp used by
# discretise_zoh, q = 8, 12, 16 (Paterson-Stockmeyer with 4, 5, 6 products):
# theta_q is the root of h_q(θ) = Σ_{j≥q} θ^j/(j+1)! = 2⁻⁵³.
# h_q bounds the relative truncation error of Γ = Σ_j X^j Y/(j+1)! (and θ·h_q
# that of Φ = exp(X)), so below theta_q truncation is at unit-roundoff level.
# Computed offline with scipy.optimize.brentq; tests/test_lqr.py re-derives them.
_TAYLOR_THETAS = (0.05016187769488725, 0.30608499749137436, 0.8147526971970065)


# --------------------------------------------------------------------------- #
# input validation (plain Python: runs once per call, not per time step)
# --------------------------------------------------------------------------- #


def _as_float_array(name: str, value, ndim_expected: tuple[int, ...], shape_text: str,
                    check_finite: bool = True) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be a real float array of shape {shape_text}, got dtype {arr.dtype}")
    if arr.ndim not in ndim_expected:
        raise ValueError(f"{name} must have shape {shape_text}, got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if check_finite and not all_finite(arr):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ValueError(f"{name} must be finite, got {arr[idx]} at index {idx}")
    return arr


def _check_shape(name: str, arr: np.ndarray, expected: tuple[int, ...], shape_text: str) -> None:
    if arr.shape != expected:
        raise ValueError(f"{name} must have shape {shape_text} = {expected}, got {arr.shape}")


def _per_step(name: str, value, N: int, size: int, letter: str, check_finite: bool) -> np.ndarray:
    """A cost matrix given per step, (N, size, size), or once for all steps, (size, size) -> (1, size, size)."""
    arr = _as_float_array(name, value, (2, 3), f"(N, {letter}, {letter}) or ({letter}, {letter})", check_finite)
    if arr.ndim == 2:
        _check_shape(name, arr, (size, size), f"({letter}, {letter})")
        return arr[None]
    _check_shape(name, arr, (N, size, size), f"(N, {letter}, {letter})")
    return arr


@njit(cache=True)
def _first_nonzero_last_row(M: np.ndarray) -> int:
    # The first k whose M[k, -1, :] is not all zero (NaN counts as nonzero), or -1: one compiled pass
    # over the last rows instead of numpy's strided gather and temporaries on every update.
    for k in range(M.shape[0]):
        for j in range(M.shape[2]):
            if M[k, M.shape[1] - 1, j] != 0.0:
                return k
    return -1


def _validate_continuous(A_bar, B_bar, dt, check_finite: bool) -> tuple[np.ndarray, np.ndarray, float]:
    A_bar = _as_float_array("A_bar", A_bar, (3,), "(N, n, n)", check_finite)
    B_bar = _as_float_array("B_bar", B_bar, (3,), "(N, n, m)", check_finite)
    N, n, n2 = A_bar.shape
    if n != n2 or n < 1:
        raise ValueError(f"A_bar must have shape (N, n, n) with n >= 1, got {A_bar.shape}")
    if B_bar.shape[:2] != (N, n):
        raise ValueError(f"B_bar must have shape (N, n, m) = ({N}, {n}, m) to match A_bar, got {B_bar.shape}")
    # Augmented form x̄ = (x, 1): d/dt of the constant component is 0 (Eq. 23-24).
    if (k := _first_nonzero_last_row(A_bar)) >= 0:
        raise ValueError(
            f"A_bar must be in augmented form with a zero last row (x̄ = (x, 1)), "
            f"got nonzero last row at time step {k}: {A_bar[k, -1, :]}"
        )
    if (k := _first_nonzero_last_row(B_bar)) >= 0:
        raise ValueError(
            f"B_bar must be in augmented form with a zero last row, got nonzero last row at time step {k}: "
            f"{B_bar[k, -1, :]}"
        )
    try:
        dt_f = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"dt must be a positive finite float, got {dt!r}") from None
    if not (math.isfinite(dt_f) and dt_f > 0.0):
        raise ValueError(f"dt must be a positive finite float, got {dt!r}")
    return A_bar, B_bar, dt_f


# --------------------------------------------------------------------------- #
# discretisation
# --------------------------------------------------------------------------- #


@njit(cache=True)
def _norm1(X: np.ndarray, ncols: int, colsum: np.ndarray) -> float:
    # 1-norm (max column sum) of the square block X[:, :ncols].  Column sums are
    # accumulated row by row into colsum (length >= ncols): independent
    # accumulators vectorise, unlike one serial sum per column.
    for j in range(ncols):
        colsum[j] = 0.0
    for i in range(X.shape[0]):
        for j in range(ncols):
            colsum[j] += abs(X[i, j])
    best = 0.0
    for j in range(ncols):
        best = max(best, colsum[j])
    return best


@njit(cache=True)
def _balance(X: np.ndarray, Y: np.ndarray, d: np.ndarray, rs: np.ndarray, cs: np.ndarray) -> bool:
    # Osborne / LAPACK-gebal style diagonal balancing X <- D⁻¹ X D, Y <- D⁻¹ Y,
    # d <- d·diag(D), with D a power of two per row (exact in floating point).
    # Why: the flexible-joint A mixes positions and velocities, so A·dt has
    # entries ~50 (K/B_m·dt, M⁻¹K·dt) next to entries ~1e-3 (dt·I) although
    # |λ dt| ≈ 0.3.  Balancing brings ‖X‖₁ from ~75 to ~0.5, so the Taylor
    # degree stays low and no squaring is needed for dt = 1 ms.  Any D gives the
    # same exp mathematically (and the degree is chosen from the balanced
    # powers), so D only affects speed, never correctness.
    # rs, cs: (nx,) work arrays for the off-diagonal row and column 1-norms.
    # Returns whether D changed.
    nx = X.shape[0]
    changed = False
    for _sweep in range(20):  # converges in a few sweeps; cap guards pathologies
        # All row/column sums in one row-major pass (independent accumulators
        # vectorise); within the sweep they are updated incrementally.
        for j in range(nx):
            cs[j] = 0.0
        for i in range(nx):
            s = 0.0
            for j in range(nx):
                a = abs(X[i, j])
                cs[j] += a
                s += a
            rs[i] = s
        for i in range(nx):
            a = abs(X[i, i])
            rs[i] -= a
            cs[i] -= a
        converged = True
        for i in range(nx):
            c = cs[i]
            r = rs[i]
            if c == 0.0 or r == 0.0:
                continue
            # f = 2^e with f²·c ≈ r (ratio r/c ends in (1/2, 2]); loops rather
            # than log2 because with a warm start they almost never iterate.
            s = c + r
            f = 1.0
            while c < 0.5 * r and f < 1e100:
                f *= 2.0
                c *= 2.0
                r *= 0.5
            while 0.5 * c >= r and f > 1e-100:
                f *= 0.5
                c *= 0.5
                r *= 2.0
            if c + r >= 0.95 * s:
                continue
            converged = False
            changed = True
            d[i] *= f
            finv = 1.0 / f
            for j in range(nx):
                if j != i:
                    cs[j] += abs(X[i, j]) * (finv - 1.0)
                    rs[j] += abs(X[j, i]) * (f - 1.0)
            cs[i] = c
            rs[i] = r
            for j in range(nx):
                X[i, j] *= finv
            for j in range(nx):
                X[j, i] *= f
            for j in range(Y.shape[1]):
                Y[i, j] *= finv
        if converged:
            break
    return changed


@njit(cache=True)
def _row_pattern(X: np.ndarray, cols: np.ndarray, count: np.ndarray) -> int:
    # The columns of X's nonzero entries, row by row, into cols (nx, nx) and
    # count (nx,); returns the number of nonzeros.  Read from X itself at every
    # step, so a product through it is exact for any X (an entry that happens
    # to be zero at one point only drops a term that is zero).
    nnz = 0
    for i in range(X.shape[0]):
        c = 0
        for j in range(X.shape[1]):
            if X[i, j] != 0.0:
                cols[i, c] = j
                c += 1
        count[i] = c
        nnz += c
    return nnz


@njit(cache=True)
def _sparse_rows_product(X: np.ndarray, cols: np.ndarray, count: np.ndarray, P: np.ndarray, out: np.ndarray) -> None:
    # out = X P with X given by its row pattern: each row of out is a sum of
    # the rows of P that X's nonzeros pick, the inner loop running over P's
    # contiguous columns (it vectorises).  Why: the flexible-joint X = A dt has
    # 54 nonzeros of 144 (six rows q̇, θ̇ with one entry, three θ̈ rows with four,
    # three dense q̈ rows), and at 12 x 16 this costs 0.21 µs against dgemm's
    # 0.33 µs (dgemm's fixed cost per call dominates at this size).
    w = P.shape[1]
    for i in range(X.shape[0]):
        if count[i] == 0:
            for j in range(w):
                out[i, j] = 0.0
            continue
        k = cols[i, 0]
        a = X[i, k]
        for j in range(w):
            out[i, j] = a * P[k, j]
        for t in range(1, count[i]):
            k = cols[i, t]
            a = X[i, k]
            for j in range(w):
                out[i, j] += a * P[k, j]


@njit(cache=True)
def _powers(X, P1, P2, P3, P4, colsum, cols, count) -> float:
    # P1 = [X, Y] (X block copied in), P_{k+1} = X P_k for Paterson-Stockmeyer
    # with block size 4 (3 products).  Returns α for the truncation bound:
    # ‖h(X)‖ ≤ h(α) for a power series h with nonnegative coefficients starting
    # at power ℓ ≥ p(p-1), α = max(‖X^p‖^{1/p}, ‖X^{p+1}‖^{1/(p+1)}) (Al-Mohy &
    # Higham 2009, Thm 4.2).  With p = 3 (ℓ ≥ 8 here) α is close to the spectral
    # radius even when ‖X‖ overestimates it (non-normal X), and X³, X⁴ are
    # needed anyway.  The products go row by row through X's nonzeros when at
    # most half of X is nonzero (measured break-even: about 60 %), else dgemm.
    nx = X.shape[0]
    for i in range(nx):
        for j in range(nx):
            P1[i, j] = X[i, j]
    if 2 * _row_pattern(X, cols, count) <= nx * nx:
        _sparse_rows_product(X, cols, count, P1, P2)
        _sparse_rows_product(X, cols, count, P2, P3)
        _sparse_rows_product(X, cols, count, P3, P4)
    else:
        np.dot(X, P1, P2)
        np.dot(X, P2, P3)
        np.dot(X, P3, P4)
    return max(np.cbrt(_norm1(P3, nx, colsum)), math.sqrt(math.sqrt(_norm1(P4, nx, colsum))))


@njit(cache=True)
def _zoh_kernel(A_bar, B_bar, dt, thetas, A_d, B_d) -> int:
    # Per step: with X = A dt (nx, nx) and Y = [c, B] dt (nx, 1+m), the
    # augmented matrix F dt = [[X, Y], [0, 0]] (Eq. 36-37) has powers
    # F^k = [[X^k, X^{k-1} Y], [0, 0]], so every block we need lives in an
    # (nx, w) array P_k = [X^k, X^{k-1} Y], w = nx + 1 + m, with P_{k+1} = X P_k.
    # exp(F dt) = [[Φ, Γ], [0, I]],  Φ = exp(X),  Γ = Σ_j X^j Y/(j+1)!.
    # The powers X^k P go through X's nonzeros (_powers); the Horner products
    # with the dense X⁴ through np.dot (dgemm), which at 12 x 16 is 1.6x
    # faster than numba's loops (numba does not SLP-vectorise them).
    # Returns -1, or the first step whose powers overflowed.
    N, n, _ = A_bar.shape
    m = B_bar.shape[2]
    nx = n - 1
    w = nx + 1 + m
    # Flat buffers with 2-D views: element-wise updates run as one long loop
    # over nx*w entries (vectorises well), products use the (nx, w) views.
    buf = np.empty((6, nx * w))
    P1f, P2f, P3f, P4f, Rf, Tf = buf[0], buf[1], buf[2], buf[3], buf[4], buf[5]
    P1 = P1f.reshape((nx, w))
    P2 = P2f.reshape((nx, w))
    P3 = P3f.reshape((nx, w))
    P4 = P4f.reshape((nx, w))
    R = Rf.reshape((nx, w))
    T = Tf.reshape((nx, w))
    X = np.empty((nx, nx))
    X4 = np.empty((nx, nx))
    d = np.ones(nx)
    dinv = np.ones(nx)
    colsum = np.empty(nx)
    rs = np.empty(nx)
    cols = np.empty((nx, nx), dtype=np.int64)
    count = np.empty(nx, dtype=np.int64)
    coef = np.empty(17)  # 1/k!, k = 0..16
    coef[0] = 1.0
    for k in range(1, 17):
        coef[k] = coef[k - 1] / k

    for k in range(N):
        # Warm start: apply the current balancing D (computed at k = 0; the
        # linearisations change slowly along a trajectory).  D is a power of
        # two per row, so this is exact.
        for i in range(nx):
            di = dt * dinv[i]
            for j in range(nx):
                X[i, j] = A_bar[k, i, j] * d[j] * di
            P1[i, nx] = A_bar[k, i, nx] * di
            for j in range(m):
                P1[i, nx + 1 + j] = B_bar[k, i, j] * di
        if k == 0:
            _balance(X, P1[:, nx:], d, rs, colsum)
        alpha = _powers(X, P1, P2, P3, P4, colsum, cols, count)
        # Re-balance only if the inherited D is not good enough for the top
        # degree without squaring; a balancing sweep costs about as much as the
        # products it could save, so it is not run every step.
        if alpha > thetas[2] and k > 0 and _balance(X, P1[:, nx:], d, rs, colsum):
            alpha = _powers(X, P1, P2, P3, P4, colsum, cols, count)
        if not math.isfinite(alpha):  # X⁴ overflowed: ‖A dt‖ ≳ 1e77
            return k
        for i in range(nx):
            dinv[i] = 1.0 / d[i]

        s = 0
        if alpha <= thetas[0]:
            r = 2
        elif alpha <= thetas[1]:
            r = 3
        else:
            r = 4
            if alpha > thetas[2]:
                # Scaling and squaring: exp(F dt) = exp(F dt/2^s)^(2^s); the
                # powers rescale exactly by 2^{-sk}.
                s = int(math.ceil(math.log2(alpha / thetas[2])))
                sc = 0.5**s
                sc2 = sc * sc
                for i in range(nx * w):
                    P1f[i] *= sc
                    P2f[i] *= sc2
                    P3f[i] = (P3f[i] * sc2) * sc  # stepwise: no underflow of
                    P4f[i] = (P4f[i] * sc2) * sc2  # the factor for large s
        q = 4 * r
        for i in range(nx):
            for j in range(nx):
                X4[i, j] = P4[i, j]

        # Horner in F⁴ over B_b = Σ_{j=0..3} c_{4b+j} F^j (c_k = 1/k!).  F^0 = I
        # adds c_{4b} to the X block's diagonal and c_{4b}·I to the implicit
        # bottom-right block (tracked as rho), and F⁴·[[R_x, R_y], [0, rho I]]
        # = [[X⁴R_x, X⁴R_y + rho X³Y], [0, 0]].
        a1 = coef[q - 3]
        a2 = coef[q - 2]
        a3 = coef[q - 1]
        a4 = coef[q]
        for i in range(nx * w):
            Rf[i] = a1 * P1f[i] + a2 * P2f[i] + a3 * P3f[i] + a4 * P4f[i]
        rho = coef[q - 4]
        for i in range(nx):
            R[i, i] += rho
        for b in range(r - 2, -1, -1):
            np.dot(X4, R, T)
            a1 = coef[4 * b + 1]
            a2 = coef[4 * b + 2]
            a3 = coef[4 * b + 3]
            for i in range(nx * w):
                Rf[i] = Tf[i] + a1 * P1f[i] + a2 * P2f[i] + a3 * P3f[i]
            for i in range(nx):
                for j in range(nx, w):
                    R[i, j] += rho * P4[i, j]
            rho = coef[4 * b]
            for i in range(nx):
                R[i, i] += rho

        # Squaring: [[Φ, Γ], [0, I]]² = [[Φ², ΦΓ + Γ], [0, I]].
        for _ in range(s):
            for i in range(nx):
                for j in range(nx):
                    X4[i, j] = R[i, j]
            np.dot(X4, R, T)
            for i in range(nx):
                for j in range(nx, w):
                    T[i, j] += R[i, j]
            for i in range(nx * w):
                Rf[i] = Tf[i]

        # Undo balancing: Φ = D Φ̃ D⁻¹, Γ = D Γ̃.  The last rows are set, not
        # computed, so they are exactly (0, …, 0, 1) and 0.
        for i in range(nx):
            di = d[i]
            for j in range(nx):
                A_d[k, i, j] = R[i, j] * di * dinv[j]
            A_d[k, i, nx] = R[i, nx] * di
            for j in range(m):
                B_d[k, i, j] = R[i, nx + 1 + j] * di
        for j in range(nx):
            A_d[k, nx, j] = 0.0
        A_d[k, nx, nx] = 1.0
        for j in range(m):
            B_d[k, nx, j] = 0.0
    return -1


def discretise_zoh(
    A_bar: np.ndarray, B_bar: np.ndarray, dt: float, *, check_finite: bool = True, overwrite_input: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of the augmented affine system (Eq. 36-37).

    The firmware holds u constant over each sample, so the exact discrete system is
    ``exp([[Ā_k, B̄_k], [0, 0]] dt) = [[A_d,k, B_d,k], [0, I]]``.

    Args:
        A_bar: (N, n, n) continuous Ā_k = [[A_k, c_k], [0, 0]]; last row must be zero.
        B_bar: (N, n, m) continuous B̄_k = [[B_k], [0]]; last row must be zero.
        dt: sample time T_s > 0.
        check_finite: check that the inputs are finite (the default). The
            optimiser turns it off for arrays its own kernels built from
            checked inputs: the check is a pass over every (N, n, n) array.
        overwrite_input: write A_d, B_d into A_bar, B_bar (when they are
            C-contiguous float64 already) instead of new arrays: the optimiser
            drops Ā, B̄ once discretised, and reusing their memory keeps an
            update's arrays fewer (step k is read before it is written).

    Returns:
        A_d: (N, n, n) = [[exp(A dt), Γ_c], [0, 1]], last row exactly (0, …, 0, 1).
        B_d: (N, n, m) = [[Γ_B], [0]], last row exactly 0; [Γ_c, Γ_B] = ∫₀^dt exp(A s) ds [c, B].

    Method: with X = A dt and Y = [c, B] dt, a degree q ∈ {8, 12, 16} Taylor
    polynomial of exp([[X, Y], [0, 0]]) is evaluated by Paterson-Stockmeyer
    (4-6 products of (n-1, n-1) by (n-1, n+m)), q chosen from ‖X^p‖^{1/p}
    bounds so that the truncation error is below 2⁻⁵³ relative; scaling and
    squaring only when that is not enough (e.g. dt = 50 ms on the robot).  X is
    first balanced by an exact power-of-two diagonal similarity D, which makes
    the norm bounds sharp for the stiff flexible-joint matrices.  D is computed
    at k = 0 and inherited by later steps (refreshed when it is not good
    enough), so A_d[k] may differ from discretising step k alone by rounding,
    ~1e-16 relative.  Agrees with scipy.linalg.expm to ~1e-15 relative at
    dt = 1 ms.

    Raises:
        ValueError: on wrong shapes, non-finite entries, a nonzero last row of
            A_bar or B_bar, dt not positive and finite, or ‖A dt‖ so large that
            the powers overflow.
    """
    A_bar, B_bar, dt = _validate_continuous(A_bar, B_bar, dt, check_finite)
    N, n, m = B_bar.shape
    A_d = A_bar if overwrite_input else np.empty((N, n, n))
    B_d = B_bar if overwrite_input else np.empty((N, n, m))
    if n == 1:  # no x at all, only the constant component
        A_d[:] = 1.0
        B_d[:] = 0.0
    elif N:
        bad = _zoh_kernel(A_bar, B_bar, dt, np.array(_TAYLOR_THETAS), A_d, B_d)
        if bad >= 0:
            raise ValueError(
                f"‖A_bar[{bad}]‖₁·dt must be small enough for its powers not to overflow (≲ 1e77), "
                f"got {np.abs(A_bar[bad]).sum(axis=0).max() * dt:.3g}"
            )
    return A_d, B_d


def discretise_euler(
    A_bar: np.ndarray, B_bar: np.ndarray, dt: float, *, check_finite: bool = True, overwrite_input: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """First-order (explicit Euler) discretisation, the paper's Eq. 38.

    ``[[A_d, B_d], [0, I]] = I + [[Ā, B̄], [0, 0]] dt``, i.e. A_d = I + Ā dt, B_d = B̄ dt.

    Args:
        A_bar: (N, n, n) continuous Ā_k; last row must be zero.
        B_bar: (N, n, m) continuous B̄_k; last row must be zero.
        dt: sample time T_s > 0.
        check_finite, overwrite_input: as in :func:`discretise_zoh`.

    Returns:
        A_d: (N, n, n), last row exactly (0, …, 0, 1).
        B_d: (N, n, m), last row exactly 0.
    """
    A_bar, B_bar, dt = _validate_continuous(A_bar, B_bar, dt, check_finite)
    n = A_bar.shape[1]
    if overwrite_input:
        A_bar *= dt
        B_bar *= dt
        A_d, B_d = A_bar, B_bar
    else:
        A_d = A_bar * dt
        B_d = B_bar * dt
    A_d += np.eye(n)  # broadcasts over time
    return A_d, B_d


# --------------------------------------------------------------------------- #
# finite-horizon affine LQR (dplqrAffine)
# --------------------------------------------------------------------------- #


@njit(cache=True)
def _first_non_pd(R: np.ndarray) -> int:
    # Index of the first R_k whose symmetric part has no Cholesky factor, or -1.
    T, m, _ = R.shape
    L = np.empty((m, m))
    for k in range(T):
        for j in range(m):
            for i in range(j, m):
                s = 0.5 * (R[k, i, j] + R[k, j, i])
                for l in range(j):
                    s -= L[i, l] * L[j, l]
                if i == j:
                    if not s > 0.0:
                        return k
                    L[j, j] = math.sqrt(s)
                else:
                    L[i, j] = s / L[j, j]
    return -1


@njit(cache=True)
def _dplqr_kernel(A, B, Q, q, R, Q_f, S, K, P) -> int:
    # Backward Riccati recursion (Eq. 40-41 with cross term).  Q and R have a
    # leading dimension of N or 1 (broadcast); S and q have N or 0 (none).
    # P has N + 1 slots (every P_k) or 2: then P_k is in slot k mod 2, P_0 in slot 0.
    # Returns -1 on success, else the step k where H_k was not positive definite.
    N, n, _ = A.shape
    m = B.shape[2]
    w = n + m
    nQ = Q.shape[0]
    nR = R.shape[0]
    nS = S.shape[0]
    nq = q.shape[0]
    AB = np.empty((n, w))   # [A_k, B_k]
    M = np.empty((n, w))    # P_{k+1} [A_k, B_k] = [PA, PB]
    Z = np.empty((w, w))    # [A, B]ᵀ P_{k+1} [A, B] (upper triangle used)
    L = np.empty((m, m))    # Cholesky factor of H_k
    Linv = np.empty(m)      # 1 / diag(L): multiply instead of divide
    Gt = np.empty((m, n))   # L⁻¹ G_k

    # Only the symmetric part of Q_f, Q, R enters the cost (x̄ᵀQx̄ = x̄ᵀ sym(Q) x̄).
    nP = P.shape[0]
    for i in range(n):
        for j in range(n):
            P[N % nP, i, j] = 0.5 * (Q_f[i, j] + Q_f[j, i])

    for k in range(N - 1, -1, -1):
        kq = k if nQ > 1 else 0
        kr = k if nR > 1 else 0
        for i in range(n):
            for j in range(n):
                AB[i, j] = A[k, i, j]
            for j in range(m):
                AB[i, n + j] = B[k, i, j]
        # M = P_{k+1} [A, B] = [PA, PB] and Z = [A, B]ᵀ M, both by BLAS: one
        # (n, n+m) and one (n+m, n+m) product per step instead of four.  The
        # full square Z costs a little more than its triangle but keeps dgemm;
        # only Z's upper triangle is read below.
        np.dot(P[(k + 1) % nP], AB, M)
        Pk = P[k % nP]
        np.dot(AB.T, M, Z)
        # H = R + BᵀPB (Z's lower-right block) -> Cholesky H = L Lᵀ.
        for j in range(m):
            for i in range(j, m):
                s = 0.5 * (R[kr, i, j] + R[kr, j, i]) + Z[n + j, n + i]
                for l in range(j):
                    s -= L[i, l] * L[j, l]
                if i == j:
                    if not s > 0.0:  # also catches NaN from overflow
                        return k
                    L[j, j] = math.sqrt(s)
                    Linv[j] = 1.0 / L[j, j]
                else:
                    L[i, j] = s * Linv[j]
        # Gt = L⁻¹ G, G = BᵀPA + S (Z's upper-right block read transposed).
        for i in range(m):
            for c in range(n):
                Gt[i, c] = Z[c, n + i]
            if nS > 0:
                for c in range(n):
                    Gt[i, c] += S[k, i, c]
            for l in range(i):
                g = L[i, l]
                for c in range(n):
                    Gt[i, c] -= g * Gt[l, c]
            for c in range(n):
                Gt[i, c] *= Linv[i]
        # K = -L⁻ᵀ Gt  (Eq. 41) by back substitution.
        for i in range(m - 1, -1, -1):
            for c in range(n):
                K[k, i, c] = -Gt[i, c]
            for l in range(i + 1, m):
                g = L[l, i]
                for c in range(n):
                    K[k, i, c] -= g * K[k, l, c]
            for c in range(n):
                K[k, i, c] *= Linv[i]
        # P_k = Q + AᵀPA - GᵀH⁻¹G = Q + AᵀPA - Gtᵀ Gt  (Eq. 40).  Upper triangle
        # only, then mirrored: P stays exactly symmetric, so rounding asymmetry
        # cannot build up over hundreds of steps (it would make H and the gains
        # depend on which triangle a product happens to read).
        for i in range(n):
            for j in range(i, n):
                Pk[i, j] = Z[i, j] + 0.5 * (Q[kq, i, j] + Q[kq, j, i])
            if nq > 0:  # q_k e_nᵀ + e_n q_kᵀ: the last column, twice on the diagonal
                Pk[i, n - 1] += q[k, i] if i < n - 1 else 2.0 * q[k, i]
            for l in range(m):
                g = Gt[l, i]
                for j in range(i, n):
                    Pk[i, j] -= g * Gt[l, j]
        for i in range(1, n):
            for j in range(i):
                Pk[i, j] = Pk[j, i]
    return -1


def dplqr_affine(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    Q_f: np.ndarray,
    *,
    q: np.ndarray | None = None,
    S: np.ndarray | None = None,
    check_finite: bool = True,
    all_cost_to_go: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon time-varying LQR by backward dynamic programming (dplqrAffine, Eq. 39-41).

    Minimises ``x̄_Nᵀ Q_f x̄_N + Σ_k x̄_kᵀQ_k x̄_k + u_kᵀR_k u_k + 2 u_kᵀS_k x̄_k``
    subject to ``x̄_{k+1} = A_k x̄_k + B_k u_k`` (see the module docstring).
    Only the symmetric parts of Q, Q_f and R enter the cost and are used.  That
    Q and Q_f are PSD is not checked (an eigendecomposition per step would cost
    more than the recursion); a non-convex problem shows up as an H_k that is
    not positive definite.

    Args:
        A: (N, n, n) discrete system matrices A_k.
        B: (N, n, m) discrete input matrices B_k.
        Q: (N, n, n) or (n, n) (broadcast over time) state cost, symmetric PSD.
        R: (N, m, m) or (m, m) (broadcast over time) input cost, symmetric positive definite.
        Q_f: (n, n) final cost, symmetric PSD.
        q: (N, n) linear cost terms, or None: the state cost of step k is then
            Q_k + q_k e_nᵀ + e_n q_kᵀ, i.e. x̄ᵀQ_k x̄ + 2 q_kᵀx̄ with x̄'s last
            component the constant 1. With Q broadcast (n, n) this is a
            time-varying cost (a tracking term) without an (N, n, n) array.
        S: (N, m, n) cross term, or None for zero.
        check_finite: check that A, B, Q and S are finite (the default; R and
            Q_f are always checked). The optimiser turns it off for arrays its
            own kernels built from checked inputs: the check is a pass over
            every (N, n, n) array (q is always checked). Unchecked non-finite input gives non-finite
            gains or cost-to-go, or an H_k reported as not positive definite.
        all_cost_to_go: return every P_k (the default), or only P_0: the
            recursion then keeps P_k and P_(k+1) in two slots instead of
            writing N + 1 matrices (the optimiser needs P_0 alone).

    Returns:
        K: (N, m, n) feedback gains, u_k = K_k x̄_k (Eq. 41).
        P: (N + 1, n, n) symmetric cost-to-go matrices, P_N = Q_f (sym. part),
           or (1, n, n) = P_0 with all_cost_to_go=False; the optimal cost from
           x̄_0 is x̄_0ᵀ P_0 x̄_0.

    Raises:
        ValueError: on wrong shapes, non-finite entries, R_k not positive definite,
            or R_k + B_kᵀP_{k+1}B_k not positive definite (non-convex problem,
            e.g. an indefinite Q).
    """
    A = _as_float_array("A", A, (3,), "(N, n, n)", check_finite)
    N, n, n2 = A.shape
    if n != n2 or n < 1:
        raise ValueError(f"A must have shape (N, n, n) with n >= 1, got {A.shape}")
    B = _as_float_array("B", B, (3,), "(N, n, m)", check_finite)
    if B.shape[:2] != (N, n):
        raise ValueError(f"B must have shape (N, n, m) = ({N}, {n}, m) to match A, got {B.shape}")
    m = B.shape[2]
    Q = _per_step("Q", Q, N, n, "n", check_finite)
    R = _per_step("R", R, N, m, "m", True)
    Q_f = _as_float_array("Q_f", Q_f, (2,), "(n, n)")
    _check_shape("Q_f", Q_f, (n, n), "(n, n)")
    if q is None:
        q = np.zeros((0, n))
    else:
        q = _as_float_array("q", q, (2,), "(N, n)")
        _check_shape("q", q, (N, n), "(N, n)")
    if S is None:
        S = np.zeros((0, m, n))
    else:
        S = _as_float_array("S", S, (3,), "(N, m, n)", check_finite)
        _check_shape("S", S, (N, m, n), "(N, m, n)")

    bad = _first_non_pd(R)
    if bad >= 0:
        raise ValueError(
            f"R must be symmetric positive definite, got R[{bad}] with eigenvalues "
            f"{np.linalg.eigvalsh(0.5 * (R[bad] + R[bad].T))}"
        )

    K = np.empty((N, m, n))
    P = np.empty((N + 1 if all_cost_to_go else 2, n, n))
    bad = _dplqr_kernel(A, B, Q, q, R, Q_f, S, K, P)
    if bad >= 0:
        raise ValueError(
            f"R_k + B_kᵀ P_(k+1) B_k must be positive definite, but is not at k = {bad}: "
            f"the LQ problem is not convex (Q and Q_f must be positive semidefinite)"
        )
    return K, (P if all_cost_to_go else P[:1])
