"""Time of one f_dyn evaluation (Eq. 10), alone and in the forecast's RK4 chain, and of one exact Jacobian.

    python benchmarks/bench_dynamics.py [--repeat 200] [--json FILE]

What is timed (the compiled kernels themselves, no Python entry point; numba warmed up first):
    f_dyn independent   _f_dyn_kernel over 2 400 random states at once, per evaluation: the arithmetic
    rollout             the forecast's rollout (_policy_rollout_kernel: 300 steps of RK4 with the optimiser's
                        rollout_substeps, 4 stages each), and per evaluation, each waiting for the one before
    jacobian            _f_dyn_jacobian_kernel (ẋ, ∂f/∂x, ∂f/∂u, Eq. 20) over the same 2 400 states, per point
The timings take turns (one batch of each, repeat times); the states are seeded, angles within ±1.5 rad.
Run it in two checkouts alternately to compare them.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tloc_core import dynamics  # noqa: E402
from tloc_core import plant as plant_module  # noqa: E402
from tloc_core.optimiser import OptimiserSettings  # noqa: E402
from tloc_core.params import default_parameters  # noqa: E402

from _machine import argument_parser, count, machine  # noqa: E402

POINTS = 2400
STEPS = 300  # the forecast of an N = 300 update
SUBSTEPS = OptimiserSettings().rollout_substeps


def timings_us(calls: dict[str, tuple[Callable[[], object], int]], repeat: int) -> dict[str, dict[str, float]]:
    """Median and fastest over ``repeat`` turns of the time per unit of each call [µs] (a call does ``units``)."""
    times: dict[str, list[float]] = {name: [] for name in calls}
    for call, _ in calls.values():
        call()
    for _ in range(repeat):
        for name, (call, units) in calls.items():
            t0 = time.perf_counter()
            call()
            times[name].append((time.perf_counter() - t0) * 1e6 / units)
    return {name: {"median": float(np.median(v)), "fastest": float(np.min(v))} for name, v in times.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argument_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=count(), default=200, help="timed turns of each call (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the medians and fastest as JSON")
    args = parser.parse_args(argv)
    robot = default_parameters().robot
    m = dynamics.Model.from_robot(robot)
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-1.5, 1.5, (POINTS, 3)), rng.uniform(-3, 3, (POINTS, 3)),
                        rng.uniform(-1.5, 1.5, (POINTS, 3)), rng.uniform(-3, 3, (POINTS, 3))], axis=1)
    u = rng.uniform(-20, 20, (POINTS, 3))
    zero = np.zeros((POINTS, 3))
    xdot, A, B = np.empty((POINTS, 12)), np.empty((POINTS, 12, 12)), np.empty((POINTS, 12, 3))
    gains = np.zeros((STEPS, 3, 13))
    gains[:, :, :12] = rng.normal(scale=1e-3, size=(STEPS, 3, 12))
    gains[:, :, 12] = rng.uniform(-5, 5, (STEPS, 3))
    xs, us = np.empty((STEPS + 1, 12)), np.empty((STEPS, 3))
    friction = plant_module.Plant(model=m)._friction_array()
    model_arrays = (m.inertia, m.mass_com, m.gravity, m.B, m.K, m.D)

    def rollout() -> None:
        plant_module._policy_rollout_kernel(x[0], gains, np.zeros(3), 1e-3, SUBSTEPS, friction, *model_arrays, xs, us)

    calls: dict[str, tuple[Callable[[], object], int]] = {
        "f_dyn independent": (lambda: dynamics._f_dyn_kernel(x, u, zero, *model_arrays, xdot), POINTS),
        "rollout": (rollout, 1),
        "jacobian": (lambda: dynamics._f_dyn_jacobian_kernel(x, u, *model_arrays, xdot, A, B), POINTS),
    }
    info = machine()
    print(f"machine: {info.get('cpu_model', info['processor'])}, {info['cpus']} cpus, {info['platform']}")
    print(f"numpy {info['numpy']}, scipy {info['scipy']}, numba {info['numba']}; median (fastest) of {args.repeat} turns")
    result = timings_us(calls, args.repeat)
    evaluations = STEPS * SUBSTEPS * 4
    result["f_dyn in the rollout"] = {k: v / evaluations for k, v in result["rollout"].items()}
    for name, t in result.items():
        unit = f"µs for {STEPS} steps" if name == "rollout" else "µs each"
        print(f"{name:>20}: {t['median']:8.3f} ({t['fastest']:.3f}) {unit}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"us": result, "points": POINTS, "rollout_steps": STEPS, "substeps": SUBSTEPS,
                                         "repeat": args.repeat, "machine": info}, indent=2))
        print(f"written {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
