"""Benchmark of tloc_core.lqr on realistic flexible-joint matrices (n = 13, m = 3).

Usage::

    .venv/bin/python benchmarks/bench_lqr.py [--sizes 300 500] [--repeat 50] [--json FILE]

Prints, per horizon N, the median wall time of discretise_zoh, discretise_euler
and dplqr_affine (after one warm-up call that also triggers/loads numba's
compilation cache) and the machine it ran on.
"""

from __future__ import annotations

import os

# Single-threaded BLAS, as in the control loop; must precede the numpy import.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import json
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from tloc_core.lqr import discretise_euler, discretise_zoh, dplqr_affine  # noqa: E402

from _machine import argument_parser, count, machine  # noqa: E402

N_STATE, N_INPUT = 13, 3
DT = 1e-3


def realistic_continuous(rng: np.random.Generator, N: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 13, 13) Ā and (N, 13, 3) B̄ of the flexible-joint form (B_m = 0.05, K = 1500)."""
    Bm, K = 0.05, 1500.0
    I3, Z3 = np.eye(3), np.zeros((3, 3))
    A_bar = np.zeros((N, N_STATE, N_STATE))
    B_bar = np.zeros((N, N_STATE, N_INPUT))
    for k in range(N):
        U = np.linalg.qr(rng.standard_normal((3, 3)))[0]
        Minv = U @ np.diag(rng.uniform(0.8, 30.0, 3)) @ U.T
        X1 = -Minv * K + 5.0 * rng.standard_normal((3, 3))
        X2 = rng.standard_normal((3, 3))
        A_bar[k, :12, :12] = np.block(
            [[Z3, I3, Z3, Z3], [X1, X2, Minv * K, Z3], [Z3, Z3, Z3, I3], [I3 * K / Bm, Z3, -I3 * K / Bm, Z3]]
        )
        A_bar[k, :12, 12] = 10.0 * rng.standard_normal(12)
        B_bar[k, 9:12] = I3 / Bm
    return A_bar, B_bar


def lq_costs(rng: np.random.Generator, N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Q (N, 13, 13) = J̄ᵀWJ̄ as in Eq. 32, R (3, 3), Q_f (13, 13) as in Eq. 28."""
    J = rng.standard_normal((N, 3, N_STATE))
    Q = 10.0 * np.einsum("kai,kaj->kij", J, J)
    R = 1e-4 * np.eye(N_INPUT)
    J_f = rng.standard_normal((6, N_STATE))
    Q_f = 1e3 * J_f.T @ J_f
    return Q, R, Q_f


def median_time(fn, repeat: int) -> float:
    fn()  # warm-up: numba compile / cache load, page faults of the outputs
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    parser = argument_parser(__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=count(2), nargs="+", default=[300, 500], help="horizons N")
    parser.add_argument("--repeat", type=count(), default=50, help="timed calls per function")
    parser.add_argument("--json", type=Path, default=None, help="also write results to this file")
    args = parser.parse_args(argv)

    info = machine() | {"OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")}
    for key, value in info.items():
        print(f"{key:>21}: {value}")
    print(f"\nmedian of {args.repeat} calls, n = {N_STATE}, m = {N_INPUT}, dt = {DT}")
    print(f"{'N':>6} {'discretise_zoh':>16} {'discretise_euler':>18} {'dplqr_affine':>14}")

    results = []
    rng = np.random.default_rng(0)
    for N in args.sizes:
        A_bar, B_bar = realistic_continuous(rng, N)
        Q, R, Q_f = lq_costs(rng, N)
        A_d, B_d = discretise_zoh(A_bar, B_bar, DT)
        row = {
            "N": N,
            "discretise_zoh_s": median_time(partial(discretise_zoh, A_bar, B_bar, DT), args.repeat),
            "discretise_euler_s": median_time(partial(discretise_euler, A_bar, B_bar, DT), args.repeat),
            "dplqr_affine_s": median_time(partial(dplqr_affine, A_d, B_d, Q, R, Q_f), args.repeat),
        }
        results.append(row)
        print(
            f"{N:>6} {row['discretise_zoh_s'] * 1e3:>13.3f} ms {row['discretise_euler_s'] * 1e3:>15.3f} ms "
            f"{row['dplqr_affine_s'] * 1e3:>11.3f} ms"
        )

    if args.json is not None:
        args.json.write_text(json.dumps({"machine": info, "repeat": args.repeat, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
