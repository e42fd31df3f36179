"""Median time of one Algorithm 1 iteration and of each part, and of one 1 ms plant step.

    python benchmarks/bench_optimiser.py [--sizes 300 500] [--repeat 50] [--json FILE]
    python benchmarks/bench_optimiser.py --against DIR [--sizes 300 500] [--rounds 20]

Each size also prints the time per horizon step (iteration / N): every part
is one pass over the horizon, so it should be flat in N
(``--sizes 100 300 500 1000 2000``), and the fastest update and fastest
part, what the code costs when it has the CPU (``fastest_ms`` in the JSON).

One iteration = systemForecast (nonlinear rollout of the previous policy),
linearisation along it, zero-order-hold discretisation, lineariseFpv and the
DP, for a horizon of N steps (the goal of experiment a at T = N ms). Numba
kernels are warmed up first, so compilation is not timed.

``--against DIR`` compares this checkout's ``Optimiser.update`` with the one
in DIR (another checkout, e.g. ``git worktree`` or ``git archive`` of an older
commit): one worker process per checkout, batches of 10 updates interleaved
(this, other, other, this, …) so that the host's load hits both alike; it
prints per N the median of the batch medians and the fastest update of each,
and their ratios.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tloc_core.optimiser import Goal, Optimiser, OptimiserSettings, warm_up  # noqa: E402
from tloc_core.params import default_parameters  # noqa: E402
from tloc_core.plant import Plant, plant_step  # noqa: E402

from _machine import argument_parser, count, machine  # noqa: E402

PARTS = ("forecast", "linearise", "discretise", "dp")


def warm_optimiser(N: int, settings: OptimiserSettings) -> Optimiser:
    """An optimiser on experiment a's goal at T = N ms, past its initial guess."""
    params = default_parameters()
    optimiser = Optimiser(params.robot, params.timing, settings=settings)
    optimiser.set_goal(Goal(p_m=np.array([0.0, 0.0, 1.9]), v_mps=np.array([5.0, 0.0, 0.0]), T_tick=N))
    optimiser.update(np.zeros(12), 0)  # the initial guess; the timed updates are forecasts of the previous policy
    return optimiser


def bench_iteration(N: int, repeat: int, settings: OptimiserSettings) -> tuple[dict[str, float], dict[str, float]]:
    """Median and fastest [ms] of the total and of each part over ``repeat`` updates."""
    optimiser = warm_optimiser(N, settings)
    x0 = np.zeros(12)
    samples = {part: [] for part in (*PARTS, "total")}
    for _ in range(repeat):
        t = optimiser.update(x0, 0).timings
        for part in PARTS:
            samples[part].append(getattr(t, f"{part}_ms"))
        samples["total"].append(t.total_ms)
    return ({part: float(np.median(values)) for part, values in samples.items()},
            {part: float(np.min(values)) for part, values in samples.items()})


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


BATCH = 10


def serve(sizes: list[int]) -> int:
    """Worker of --against: answer each line "N" on stdin with the median and minimum of BATCH updates [ms]."""
    params = default_parameters()
    warm_up(params.robot, params.timing, OptimiserSettings())
    optimisers = {N: warm_optimiser(N, OptimiserSettings()) for N in sizes}
    print("ready", flush=True)
    for line in sys.stdin:
        optimiser, times = optimisers[int(line)], []
        for _ in range(BATCH):
            t0 = time.perf_counter()
            optimiser.update(np.zeros(12), 0)
            times.append((time.perf_counter() - t0) * 1e3)
        print(np.median(times), np.min(times), flush=True)
    return 0


def alternate(against: Path, sizes: list[int], rounds: int) -> dict[str, dict[str, float]]:
    """Interleaved batches in this checkout and in ``against``; per N medians, minima and ratios [ms]."""
    roots = {"this": Path(__file__).resolve().parent.parent, "other": against.resolve()}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--sizes", *map(str, sizes)]
    workers = {name: subprocess.Popen(cmd, cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, text=True,
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE) for name, root in roots.items()}
    try:
        for w in workers.values():
            if w.stdout.readline().strip() != "ready":
                raise RuntimeError("a worker did not start (see its stderr above)")
        batches = {name: {N: [] for N in sizes} for name in workers}
        for r in range(rounds):
            for N in sizes:
                for name in (("this", "other") if r % 2 == 0 else ("other", "this")):
                    workers[name].stdin.write(f"{N}\n")
                    workers[name].stdin.flush()
                    batches[name][N].append([float(v) for v in workers[name].stdout.readline().split()])
    finally:
        for w in workers.values():
            w.stdin.close()
            w.wait(timeout=60)
    result = {}
    for N in sizes:
        this, other = np.array(batches["this"][N]), np.array(batches["other"][N])
        result[str(N)] = dict(this_median=float(np.median(this[:, 0])), other_median=float(np.median(other[:, 0])),
                              this_min=float(this[:, 1].min()), other_min=float(other[:, 1].min()))
        result[str(N)]["ratio_median"] = result[str(N)]["this_median"] / result[str(N)]["other_median"]
        result[str(N)]["ratio_min"] = result[str(N)]["this_min"] / result[str(N)]["other_min"]
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argument_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=count(2), nargs="+", default=[300, 500], help="horizons N [steps] (default: 300 500)")
    parser.add_argument("--repeat", type=count(), default=50, help="timed iterations per size (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the medians as JSON")
    parser.add_argument("--against", type=Path, metavar="DIR", help="compare with the checkout in DIR, alternating")
    parser.add_argument("--rounds", type=count(), default=20, help="alternating rounds with --against (default: %(default)s)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.against is not None and not (args.against / "tloc_core").is_dir():
        parser.error(f"--against: expected a checkout with a tloc_core directory, got {args.against}")
    if args.worker:
        return serve(args.sizes)
    if args.against is not None:
        return report_alternating(args)
    settings = OptimiserSettings()
    params = default_parameters()
    warm_up(params.robot, params.timing, settings)
    info = machine()
    print(f"machine: {info.get('cpu_model', info['processor'])}, {info['cpus']} cpus, {info['platform']}")
    print(f"numpy {info['numpy']}, scipy {info['scipy']}, numba {info['numba']}; medians of {args.repeat} runs")
    iteration, parts, per_step, fastest = {}, {}, {}, {}
    for N in args.sizes:
        r, f = bench_iteration(N, args.repeat, settings)
        iteration[str(N)] = r["total"]
        parts[str(N)] = {part: r[part] for part in PARTS}
        per_step[str(N)] = r["total"] / N * 1e3
        fastest[str(N)] = f
        detail = ", ".join(f"{part} {r[part]:.3f}" for part in PARTS)
        print(f"N = {N:4d}: one Algorithm 1 iteration {r['total']:.3f} ms ({detail} ms), "
              f"{per_step[str(N)]:.2f} µs per step")
        detail = ", ".join(f"{part} {f[part]:.3f}" for part in PARTS)
        print(f"          fastest {f['total']:.3f} ms ({detail} ms)")
    step = bench_plant_step(max(3, args.repeat // 5))
    print(f"one 1 ms plant step (RK4, {Plant.from_robot(params.robot).substeps} substeps): {step * 1e3:.1f} µs")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"iteration_ms": iteration, "parts_ms": parts, "per_step_us": per_step,
                                              "fastest_ms": fastest, "plant_step_ms": step, "machine": info},
                                             indent=2))
        print(f"written {args.json}")
    return 0


def report_alternating(args: argparse.Namespace) -> int:
    info = machine()
    print(f"machine: {info.get('cpu_model', info['processor'])}, {info['cpus']} cpus, {info['platform']}")
    print(f"this checkout against {args.against}: {args.rounds} rounds of {BATCH} updates each, interleaved")
    result = alternate(args.against, args.sizes, args.rounds)
    for N, r in result.items():
        print(f"N = {int(N):4d}: median {r['this_median']:.3f} ms against {r['other_median']:.3f} "
              f"(ratio {r['ratio_median']:.3f}); fastest {r['this_min']:.3f} ms against {r['other_min']:.3f} "
              f"(ratio {r['ratio_min']:.3f}, {r['this_min'] / int(N) * 1e3:.2f} µs per step)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"alternating_ms": result, "against": str(args.against), "machine": info},
                                        indent=2))
        print(f"written {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
