"""Issue 13's ratio: one Algorithm 1 iteration against one Crocoddyl DDP iteration on the same LQ problem.

    python benchmarks/bench_crocoddyl.py [--sizes 300 500] [--rounds 20] [--form affine] [--json FILE]

Issue 13 sets the optimiser's speed relative to a C++ solver: one Algorithm 1
iteration (nonlinear forecast, exact linearisation, ZOH, final cost, DP)
within 1.6× of one Crocoddyl DDP iteration on the linear-quadratic problem
alone. Absolute times differ from host to host; the ratio, both measured in
one process, is the figure that transfers.

The LQ problem is tloc's own: the A_d, B_d, Q̄_n, R and Q̄_f of a warm update
on experiment a's goal at T = N ms (as ``bench_optimiser.py``), put into
Crocoddyl as N time-varying ``ActionModelLQR`` and a terminal one. Crocoddyl
writes the cost as ½ xᵀQx + ½ uᵀRu + qᵀx and the dynamics as
x' = Ax + Bu + f, so the matrices go in doubled, and the augmented state
x̄ = (x, 1) either as x (12) with f and q from x̄'s last column (``--form
affine``, the default: what a Crocoddyl user would write) or as x̄ itself (13,
``--form homogeneous``: the very matrices tloc's DP gets). Before timing, the
policy of one Crocoddyl solve (gains and feedforward) is checked against
tloc's K̄ (``dplqr_affine``).

Timed per N, in batches of ``--batch`` calls that alternate (Crocoddyl, tloc,
tloc, Crocoddyl, …) so that the host's load hits both alike:

* Crocoddyl's DDP iteration, ``solve(xs, us, maxiter=1)`` from a feasible warm
  start (the LQ model's rollout of the forecast's torques): calc and calcDiff
  of every model, the backward pass, one full-step forward pass;
* Crocoddyl's backward pass alone (``backwardPass()``);
* tloc's Algorithm 1 iteration (``Optimiser.update``, warm, as ``bench_optimiser.py``);
* tloc's ``dplqr_affine`` alone on the same matrices (the optimiser's call).

Prints per N the medians and the fastest of each, and the ratios tloc
iteration / Crocoddyl iteration and tloc DP / Crocoddyl backward pass. One
BLAS thread and, for Crocoddyl, one OpenMP thread (``ShootingProblem.nthreads
= 1``: its parallel calc and calcDiff take their thread count from the
problem, 2 by default, not from OMP_NUM_THREADS); the process's CPU time over
the wall time of Crocoddyl's batches is printed, 1.00 when single-threaded.

Crocoddyl is not a dependency of tloc. Install it beside the project, not
into its environment (its wheel needs Pinocchio's, which the test extra has)::

    .venv/bin/python -m pip install --no-deps --target /tmp/crocpkgs crocoddyl libcrocoddyl
    PYTHONPATH=.:/tmp/crocpkgs/cmeel.prefix/lib/python3.11/site-packages \\
        .venv/bin/python benchmarks/bench_crocoddyl.py
"""

from __future__ import annotations

import os

# One thread everywhere, as in the control loop and as the Crocoddyl figures; before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_optimiser import warm_optimiser  # noqa: E402

from tloc_core.costs import linearise_final_cost  # noqa: E402
from tloc_core.lqr import dplqr_affine  # noqa: E402
from tloc_core.optimiser import Optimiser, OptimiserSettings, warm_up  # noqa: E402
from tloc_core.params import default_parameters  # noqa: E402

from _machine import argument_parser, count, machine  # noqa: E402

TARGET_RATIO = 1.6  # issue 13: an Algorithm 1 iteration within 1.6× of a C++ DDP iteration on the LQ problem
TIMED = ("crocoddyl_iteration", "crocoddyl_backward", "tloc_iteration", "tloc_dp")


@dataclass(frozen=True)
class LQProblem:
    """The discrete LQ problem of one update (Eq. 39): x̄_{k+1} = A_k x̄_k + B_k u_k, x̄ = (x, 1).

    Attributes:
        A: (N, 13, 13); B: (N, 13, 3); Q: (13, 13) and q: (N, 13), Q̄_n = Q + q_n e₁₃ᵀ + e₁₃ q_nᵀ;
        R: (3, 3); Q_f: (13, 13) Q̄_f.
        x0: the first state x(0), (12,).
        u_guess: the forecast's torques u*_n, (N, 3) [N m] (Crocoddyl's warm start).
    """

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    q: np.ndarray
    R: np.ndarray
    Q_f: np.ndarray
    x0: np.ndarray
    u_guess: np.ndarray

    def Q_bar(self, k: int) -> np.ndarray:
        """Q̄_k, the whole state cost of step k, (13, 13)."""
        Q = self.Q.copy()
        Q[:, 12] += self.q[k]
        Q[12, :] += self.q[k]
        return Q


def lq_problem(optimiser: Optimiser) -> LQProblem:
    """The matrices the DP of the optimiser's latest update got (its plan's A_d, B_d; its costs rebuilt)."""
    plan, goal = optimiser.plan, optimiser.goal
    Q, q, R = optimiser.running_costs(plan.x_star[:-1], goal.weights)
    Q_f = linearise_final_cost(optimiser.robot, plan.x_star[-1], goal.p_m, goal.v_mps, goal.weights)
    return LQProblem(plan.A_d, plan.B_d, Q, q, R, Q_f, plan.x_star[0].copy(), plan.u_star.copy())


def tloc_dp(lq: LQProblem) -> np.ndarray:
    """dplqr_affine as the optimiser calls it; the gains K̄_n, (N, 3, 13)."""
    K, _ = dplqr_affine(lq.A, lq.B, lq.Q, lq.R, lq.Q_f, q=lq.q, check_finite=False, all_cost_to_go=False)
    return K


def crocoddyl_problem(croc, lq: LQProblem, form: str):
    """A crocoddyl.ShootingProblem of N ActionModelLQR and a terminal one, single-threaded; the shift of Q̄_f.

    x̄ᵀQ̄x̄ = xᵀQ̄₁₁x + 2 xᵀQ̄₁₂ + const. and Crocoddyl's cost is ½ xᵀQx + qᵀx: Q = 2 Q̄₁₁, q = 2 Q̄₁₂,
    R = 2 R (the constant does not change the minimiser). affine: x (12), f = A's last column;
    homogeneous: x̄ (13), f = q = 0.

    Q̄_f = J̄ᵀWJ̄ has rank 6, and its zero eigenvalues come out of rounding as ±1e-17 · max |Q̄_f|, which
    ActionModelLQR may reject as not PSD. Then the terminal model gets Q̄_f + ε I with the smallest
    ε = 10⁻ᵏ · max |Q̄_f| (k = 16 … 12) it accepts; ε is returned (0 when none was needed). Along Q̄_f's
    null space only the running costs hold the final state, so ε = 1e-12 · max |Q̄_f| would move the final
    gains by 3e-6 of their largest (N = 300).
    """
    n = 12 if form == "affine" else 13
    m = lq.B.shape[2]
    zeros_nm, zeros_m = np.zeros((n, m)), np.zeros(m)

    def model(A, B, Q):
        f = A[:n, 12] if form == "affine" else np.zeros(n)
        q = 2.0 * Q[:n, 12] if form == "affine" else np.zeros(n)
        return croc.ActionModelLQR(np.ascontiguousarray(A[:n, :n]), np.ascontiguousarray(B[:n]),
                                   2.0 * Q[:n, :n], 2.0 * lq.R, zeros_nm, f, q, zeros_m)

    running = [model(lq.A[k], lq.B[k], lq.Q_bar(k)) for k in range(lq.A.shape[0])]
    scale = float(np.max(np.abs(lq.Q_f)))
    for shift in (0.0, *(10.0 ** -k * scale for k in range(16, 11, -1))):
        try:  # only its cost enters: a terminal model has no step
            terminal = model(lq.A[-1], lq.B[-1], lq.Q_f + shift * np.eye(lq.Q_f.shape[0]))
            break
        except croc.Exception:
            continue
    else:
        raise RuntimeError(f"crocoddyl rejects Q̄_f + εI as not PSD up to ε = {shift:.3g}")
    x0 = lq.x0 if form == "affine" else np.append(lq.x0, 1.0)
    problem = croc.ShootingProblem(x0, running, terminal)
    problem.nthreads = 1
    return problem, shift


@dataclass
class CrocoddylRun:
    """A DDP solver on the problem and its feasible warm start (the LQ model's rollout of the forecast's torques).

    Regularisation 0 (Crocoddyl's default, 1e-9 on Vxx and Quu, changes the gains by 1e-8 of their largest
    here): the solver then solves exactly tloc's problem, and adding 0 costs what adding 1e-9 does.
    """

    solver: object
    xs: object
    us: object
    terminal_shift: float

    def iteration(self) -> None:
        self.solver.solve(self.xs, self.us, 1, True, 0.0)

    def backward(self) -> None:
        self.solver.backwardPass()


def crocoddyl_run(croc, lq: LQProblem, form: str) -> CrocoddylRun:
    problem, shift = crocoddyl_problem(croc, lq, form)
    solver = croc.SolverDDP(problem)
    solver.reg_min = 0.0
    # The warm start in the solver's own vector type: solve() then copies it, without converting N + 1 arrays.
    vector = type(solver.xs)
    us = vector([np.array(u) for u in lq.u_guess])
    xs = vector([np.array(x) for x in problem.rollout(us)])
    return CrocoddylRun(solver, xs, us, shift)


def gain_mismatch(run: CrocoddylRun, lq: LQProblem) -> float:
    """max |K̄_croc − K̄| / max |K̄| after one solve, over every gain and feedforward term, (N, 3, 13).

    Crocoddyl's policy u = u_s − k − K (x − x_s) about its warm start (x_s, u_s) is K̄_croc x̄ with the
    first n columns −K and u_s − k + K x_s added to the last (the affine form's feedforward; 0 in the
    homogeneous form, where x̄'s 1 is in x). One DDP iteration solves an LQ problem exactly: the mismatch is
    rounding (below 1e-13 here) or the terminal shift.
    """
    run.iteration()
    if run.solver.stepLength != 1.0:
        raise RuntimeError(f"crocoddyl took a step of {run.solver.stepLength}, not the full step: not one forward pass")
    K = tloc_dp(lq)
    K_c = np.array([np.asarray(g) for g in run.solver.K])  # (N, 3, n)
    k_c = np.array([np.asarray(g) for g in run.solver.k])  # (N, 3)
    xs, us = np.array(list(run.xs)[:-1]), np.array(list(run.us))
    K_croc = np.zeros_like(K)
    K_croc[:, :, : K_c.shape[2]] = -K_c
    K_croc[:, :, 12] += us - k_c + np.einsum("kij,kj->ki", K_c, xs)
    return float(np.max(np.abs(K_croc - K)) / np.max(np.abs(K)))


def timed_batch(fn, batch: int) -> tuple[list[float], float]:
    """Wall time [ms] of each of ``batch`` calls of fn, and the process's CPU time [ms] over them all."""
    times, cpu0 = [], time.process_time()
    for _ in range(batch):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return times, (time.process_time() - cpu0) * 1e3


def bench(croc, N: int, form: str, rounds: int, batch: int) -> tuple[dict[str, list[float]], dict[str, float]]:
    """Every timed call [ms] of the four things at horizon N, alternating batches, and the checks:
    the gain mismatch, the terminal shift and Crocoddyl's CPU time over its wall time (1 when single-threaded)."""
    optimiser = warm_optimiser(N, OptimiserSettings())
    x0 = np.zeros(12)
    optimiser.update(x0, 0)  # a warm update: the LQ problem the timed updates solve
    lq = lq_problem(optimiser)
    run = crocoddyl_run(croc, lq, form)
    checks = {"gain_mismatch": gain_mismatch(run, lq), "terminal_shift": run.terminal_shift}
    calls = {"crocoddyl_iteration": run.iteration, "crocoddyl_backward": run.backward,
             "tloc_iteration": lambda: optimiser.update(x0, 0), "tloc_dp": lambda: tloc_dp(lq)}
    for fn in calls.values():
        fn()
    samples = {name: [] for name in TIMED}
    croc_cpu = croc_wall = 0.0
    for r in range(rounds):
        # Crocoddyl first in even rounds, tloc first in odd ones; the backward pass follows a solve.
        order = TIMED if r % 2 == 0 else ("tloc_iteration", "tloc_dp", "crocoddyl_iteration", "crocoddyl_backward")
        for name in order:
            times, cpu = timed_batch(calls[name], batch)
            samples[name].extend(times)
            if name.startswith("crocoddyl"):
                croc_cpu, croc_wall = croc_cpu + cpu, croc_wall + sum(times)
    checks["crocoddyl_cpu_per_wall"] = croc_cpu / croc_wall
    return samples, checks


def summarise(samples: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """Median and fastest [ms] of each timed thing, and the two ratios (tloc / Crocoddyl) of each."""
    out = {f"{name}_ms": {"median": float(np.median(v)), "fastest": float(np.min(v))} for name, v in samples.items()}
    for ratio, (num, den) in {"ratio_iteration": ("tloc_iteration", "crocoddyl_iteration"),
                              "ratio_dp_backward": ("tloc_dp", "crocoddyl_backward")}.items():
        out[ratio] = {stat: out[f"{num}_ms"][stat] / out[f"{den}_ms"][stat] for stat in ("median", "fastest")}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argument_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=count(2), nargs="+", default=[300, 500], help="horizons N [steps] (default: 300 500)")
    parser.add_argument("--rounds", type=count(), default=20, help="alternating rounds (default: %(default)s)")
    parser.add_argument("--batch", type=count(), default=10, help="timed calls per batch (default: %(default)s)")
    parser.add_argument("--form", choices=("affine", "homogeneous"), default="affine",
                        help="Crocoddyl's state: x (12) with affine terms, or x̄ = (x, 1) (13) (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the figures as JSON")
    args = parser.parse_args(argv)
    try:
        import crocoddyl
    except ImportError:
        print("bench_crocoddyl: crocoddyl is not installed (not a tloc dependency): pip install crocoddyl, "
              "into a separate directory on PYTHONPATH (see --help)", file=sys.stderr)
        return 2
    params = default_parameters()
    warm_up(params.robot, params.timing, OptimiserSettings())
    info = machine()
    info["crocoddyl"] = crocoddyl.__version__
    load_before = os.getloadavg()
    print(f"machine: {info.get('cpu_model', info['processor'])}, {info['cpus']} cpus, {info['platform']}")
    print(f"numpy {info['numpy']}, numba {info['numba']}, crocoddyl {info['crocoddyl']}; load average "
          f"{load_before[0]:.2f}; {args.rounds} rounds of {args.batch} calls each, alternating; form {args.form}")
    result: dict[str, dict[str, object]] = {}
    for N in args.sizes:
        samples, checks = bench(crocoddyl, N, args.form, args.rounds, args.batch)
        s = {**summarise(samples), **checks}
        for key, value in s.items():
            result.setdefault(key, {})[str(N)] = value
        fig = {name: s[f"{name}_ms"] for name in TIMED}
        print(f"N = {N:4d}: gains agree to {checks['gain_mismatch']:.1e} of the largest (terminal shift "
              f"{checks['terminal_shift']:.2g}); crocoddyl's CPU / wall time {checks['crocoddyl_cpu_per_wall']:.2f}")
        print("  median (fastest) [ms]:")
        print(f"  crocoddyl DDP iteration {fig['crocoddyl_iteration']['median']:.3f} "
              f"({fig['crocoddyl_iteration']['fastest']:.3f}), backward pass {fig['crocoddyl_backward']['median']:.3f} "
              f"({fig['crocoddyl_backward']['fastest']:.3f})")
        print(f"  tloc Algorithm 1 iteration {fig['tloc_iteration']['median']:.3f} ({fig['tloc_iteration']['fastest']:.3f}), "
              f"dplqr_affine {fig['tloc_dp']['median']:.3f} ({fig['tloc_dp']['fastest']:.3f})")
        print(f"  ratio iteration {s['ratio_iteration']['median']:.2f} ({s['ratio_iteration']['fastest']:.2f}), "
              f"target <= {TARGET_RATIO}; ratio dp / backward pass {s['ratio_dp_backward']['median']:.2f} "
              f"({s['ratio_dp_backward']['fastest']:.2f})")
    load_after = os.getloadavg()
    print(f"load average at the end {load_after[0]:.2f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({**result, "target_ratio_iteration": TARGET_RATIO, "form": args.form,
                                         "rounds": args.rounds, "batch": args.batch,
                                         "load_average": [load_before[0], load_after[0]], "machine": info}, indent=2))
        print(f"written {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
