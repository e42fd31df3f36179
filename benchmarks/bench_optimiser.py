"""Median time of one Algorithm 1 iteration and of each part, and of one 1 ms plant step.

    python benchmarks/bench_optimiser.py [--sizes 300 500] [--repeat 50] [--json FILE]

One iteration = systemForecast (nonlinear rollout of the previous policy),
linearisation along it, zero-order-hold discretisation, lineariseFpv and the
DP, for a horizon of N steps (the goal of experiment a at T = N ms). Numba
kernels are warmed up first, so compilation is not timed.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tloc_core.optimiser import Goal, Optimiser, OptimiserSettings, warm_up  # noqa: E402
from tloc_core.params import default_parameters  # noqa: E402
from tloc_core.plant import Plant, plant_step  # noqa: E402

from _machine import machine  # noqa: E402

PARTS = ("forecast", "linearise", "discretise", "dp")


def bench_iteration(N: int, repeat: int, settings: OptimiserSettings) -> dict[str, float]:
    params = default_parameters()
    optimiser = Optimiser(params.robot, params.timing, settings=settings)
    optimiser.set_goal(Goal(p_m=np.array([0.0, 0.0, 1.9]), v_mps=np.array([5.0, 0.0, 0.0]), T_tick=N))
    x0 = np.zeros(12)
    optimiser.update(x0, 0)  # the initial guess; the timed updates are forecasts of the previous policy
    samples = {part: [] for part in (*PARTS, "total")}
    for _ in range(repeat):
        t = optimiser.update(x0, 0).timings
        for part in PARTS:
            samples[part].append(getattr(t, f"{part}_ms"))
        samples["total"].append(t.total_ms)
    return {part: float(np.median(values)) for part, values in samples.items()}


def bench_plant_step(repeat: int) -> float:
    params = default_parameters()
    plant = Plant.from_robot(params.robot)
    x, u = np.zeros(12), np.array([1.0, 2.0, 3.0])
    plant_step(plant, x, u, None, 1e-3)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(100):
            x = plant_step(plant, x, u, None, 1e-3)
        times.append((time.perf_counter() - t0) * 1e3 / 100)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[300, 500], help="horizons N [steps] (default: 300 500)")
    parser.add_argument("--repeat", type=int, default=50, help="timed iterations per size (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the medians as JSON")
    args = parser.parse_args(argv)
    if any(n < 2 for n in args.sizes) or args.repeat < 1:
        parser.error("sizes must be >= 2 and repeat >= 1")
    settings = OptimiserSettings()
    params = default_parameters()
    warm_up(params.robot, params.timing, settings)
    info = machine()
    print(f"machine: {info.get('cpu_model', info['processor'])}, {info['cpus']} cpus, {info['platform']}")
    print(f"numpy {info['numpy']}, scipy {info['scipy']}, numba {info['numba']}; medians of {args.repeat} runs")
    iteration, parts = {}, {}
    for N in args.sizes:
        r = bench_iteration(N, args.repeat, settings)
        iteration[str(N)] = r["total"]
        parts[str(N)] = {part: r[part] for part in PARTS}
        detail = ", ".join(f"{part} {r[part]:.3f}" for part in PARTS)
        print(f"N = {N:4d}: one Algorithm 1 iteration {r['total']:.3f} ms ({detail} ms)")
    step = bench_plant_step(max(3, args.repeat // 5))
    print(f"one 1 ms plant step (RK4, {Plant.from_robot(params.robot).substeps} substeps): {step * 1e3:.1f} µs")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"iteration_ms": iteration, "parts_ms": parts, "plant_step_ms": step, "machine": info}, indent=2))
        print(f"written {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
