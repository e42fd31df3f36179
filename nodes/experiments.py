"""The paper's experiments (Section 8) in one process, printed like its Table 3.

    python -m nodes.experiments a b c          # some
    python -m nodes.experiments --all          # all, Monte Carlo included
    python -m nodes.experiments my.toml        # a scenario file of one goal
    python -m nodes.experiments goal --p 0.3 0.5 1.6 --v 0 -2 0 --T 0.5

An experiment is a scenario file (scenarios/NAME.toml, or a path), the same
files launch.py plays on the distributed stack. Every experiment starts upright at rest and runs the in-process multi-rate loop
(tloc_core.sim, through tloc_core.experiments) up to exactly t = T. (Importing the
nodes package first sets one BLAS thread per process.) Monte Carlo runs its plants in parallel
worker processes with a progress bar and writes a scatter plot like the
paper's Figure 11.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import platform
import sys
import textwrap
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from nodes.run.scenarios import PARAMS_HELP, add_override_arguments, load_scenario, with_overrides
from tloc_core.experiments import (EXPERIMENT_ORDER, check_in_process, goal_scenario, monte_carlo_plants,
                                   monte_carlo_summary, run_single)
from tloc_core.optimiser import OptimiserSettings, warm_up
from tloc_core.params import Parameters, Robot, default_parameters, load_parameters
from tloc_core.scenario import Scenario

__all__ = ["run_experiment", "main"]


# ------------------------------------------------------------------ running

def _worker_init(params: Parameters, settings: OptimiserSettings) -> None:
    # Belt and braces: the env var above covers numpy's BLAS; threadpoolctl covers any already loaded.
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    warm_up(params.robot, params.timing, settings)


def _monte_carlo_task(args: tuple[Scenario, Robot]) -> dict[str, Any]:
    sc, plant_robot = args
    return run_single(sc, plant_robot=plant_robot)


def _run_monte_carlo(sc: Scenario, plant_robot: Robot, workers: int, progress: bool) -> dict[str, Any]:
    from tqdm import tqdm

    tasks = [(sc, robot) for robot in monte_carlo_plants(plant_robot, sc.monte_carlo)]
    context = multiprocessing.get_context("spawn")  # fresh interpreters: no forked numba/BLAS state
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_worker_init, initargs=(sc.params, sc.settings)
    ) as pool:
        runs = list(
            tqdm(pool.map(_monte_carlo_task, tasks), total=len(tasks), desc=sc.name, disable=not progress, file=sys.stderr)
        )
    # The nominal run gives the table row; the distribution is reported beside it.
    nominal = run_single(sc, plant_robot=plant_robot)
    return monte_carlo_summary(nominal, sc.monte_carlo, runs)


def run_experiment(sc: Scenario, *, plant_robot: Robot | None = None, workers: int = 2,
                   progress: bool = False) -> dict[str, Any]:
    """Run one scenario of one goal in-process on ``plant_robot`` (default: the nominal robot; a Monte Carlo
    scenario's plants deviate from it, in ``workers`` processes) and return its JSON summary."""
    plant_robot = plant_robot or sc.params.robot
    if sc.monte_carlo is not None:
        return _run_monte_carlo(sc, plant_robot, workers, progress)
    return run_single(sc, plant_robot=plant_robot)


# ----------------------------------------------------------------- reporting

def format_table(results: dict[str, dict[str, Any]]) -> str:
    """A table like the paper's Table 3 (positions in mm, velocities in m/s)."""
    def vec(values, scale=1.0, digits=1):
        return "(" + ", ".join(f"{x * scale:.{digits}f}" for x in values) + ")"

    header = (
        f"{'experiment':<15} {'desired p [mm]':<22} {'reached p [mm]':<26} {'|Δp| [mm]':>10}  "
        f"{'desired v [m/s]':<22} {'reached v [m/s]':<28} {'|Δv| [m/s]':>10}  {'peak |u| [N m]':<22} {'opt. [ms] med/max':>18}"
    )
    lines = [header, "-" * len(header)]
    for name, r in results.items():
        opt = r["optimiser_ms"]
        lines.append(
            f"{name:<15} {vec(r['desired_position_m'], 1e3):<22} {vec(r['reached_position_m'], 1e3, 2):<26} "
            f"{r['position_error_m'] * 1e3:>10.3f}  {vec(r['desired_velocity_mps'], 1, 3):<22} "
            f"{vec(r['reached_velocity_mps'], 1, 4):<28} {r['velocity_error_mps']:>10.5f}  "
            f"{vec(r['peak_torque_nm']):<22} {opt['median']:>8.2f}/{opt['max']:<8.2f}"
        )
        if "position_errors_m" in r:
            lines.append(
                f"{'':<15} {r['runs']} plants (seed {r['seed']}): |Δp| median {r['position_error_median_m'] * 1e3:.2f} mm, "
                f"max {r['position_error_max_m'] * 1e3:.2f} mm; |Δv| median {r['velocity_error_median_mps']:.4f} m/s, "
                f"max {r['velocity_error_max_mps']:.4f} m/s"
            )
    return "\n".join(lines)


def monte_carlo_figure(results: dict[str, dict[str, Any]], path: Path) -> Path | None:
    """Scatter of position vs velocity error per Monte Carlo run, like the paper's Figure 11."""
    runs = {name: r for name, r in results.items() if "position_errors_m" in r}
    if not runs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    markers = {"montecarlo-BK": "x", "montecarlo-BKD": "+"}
    for name, r in runs.items():
        ax.scatter(np.array(r["position_errors_m"]) * 1e3, r["velocity_errors_mps"], marker=markers.get(name, "o"), label=name)
    ax.set_xlabel("|p(T) − p_d| [mm]")
    ax.set_ylabel("|v(T) − v_d| [m/s]")
    ax.set_title("Deviating plant parameters (cf. paper Fig. 11)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------- CLI

class _HelpFormatter(argparse.HelpFormatter):
    """Wraps text without breaking scenario names such as montecarlo-BKD at their hyphen."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return textwrap.fill(" ".join(text.split()), width, initial_indent=indent, subsequent_indent=indent,
                             break_on_hyphens=False)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m nodes.experiments",
        formatter_class=_HelpFormatter,
        description=(
            "Run the paper's experiments (Schütte & Frese, Section 8) in one process and print a table like its "
            "Table 3: desired and reached bat position and velocity at exactly t = T, the errors, peak torque per "
            "axis and optimiser timing. 'goal' runs an arbitrary goal instead."
        ),
        epilog=(f"Experiments (--all): {', '.join(EXPERIMENT_ORDER)}; every scenario in scenarios/ with one goal "
                f"runs here. Example: python -m nodes.experiments a c --json out.json"),
    )
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help="scenarios to run (scenarios/NAME.toml or a .toml path, one goal each), or 'goal' (with --p --v --T)")
    parser.add_argument("--all", action="store_true", help="run every experiment, Monte Carlo included")
    parser.add_argument("--p", type=float, nargs=3, metavar=("X", "Y", "Z"), help="goal: bat position [m]")
    parser.add_argument("--v", type=float, nargs=3, metavar=("X", "Y", "Z"), help="goal: bat velocity [m/s]")
    parser.add_argument("--T", type=float, metavar="SECONDS", help="goal: time from the start [s]")
    parser.add_argument("--json", type=Path, metavar="FILE", help='write {"experiments": {NAME: {...}}} (SI units)')
    parser.add_argument("--params", type=Path, metavar="TOML", help=PARAMS_HELP)
    parser.add_argument("--figure", type=Path, default=Path("results/montecarlo.png"), metavar="PNG",
                        help="Monte Carlo scatter plot (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=2, help="Monte Carlo worker processes (default: %(default)s)")
    add_override_arguments(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _scenario(name: str, params: Parameters, args: argparse.Namespace) -> Scenario:
    if name == "goal":
        return goal_scenario(params, p=args.p, v=args.v, hit_time_s=args.T)
    return load_scenario(name, params)


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    names = list(EXPERIMENT_ORDER) if args.all else list(args.names)
    if not names:
        parser.error("name at least one experiment, or --all, or 'goal --p X Y Z --v X Y Z --T SECONDS'")
    if "goal" in names and (args.p is None or args.v is None or args.T is None):
        parser.error("goal needs --p X Y Z, --v X Y Z and --T SECONDS")
    params = default_parameters()
    try:
        plant_robot = load_parameters(args.params).robot if args.params else params.robot
        scenarios = [with_overrides(_scenario(name, params, args), args) for name in names]
        for sc in scenarios:
            check_in_process(sc)
    except (ValueError, OSError) as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")
    results: dict[str, dict[str, Any]] = {}
    for sc in scenarios:
        warm_up(params.robot, params.timing, sc.settings)  # so that no update is charged for compilation
        if not args.no_progress:
            print(f"running {sc.name} …", file=sys.stderr, flush=True)
        results[sc.name] = run_experiment(sc, plant_robot=plant_robot, workers=args.workers, progress=not args.no_progress)
    print(format_table(results))
    figure = monte_carlo_figure(results, args.figure)
    if figure is not None:
        print(f"\nMonte Carlo scatter plot: {figure}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "experiments": results,
            "settings": {sc.name: dataclasses.asdict(sc.settings) for sc in scenarios},
            "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count()},
        }
        args.json.write_text(json.dumps(payload, indent=2))
        print(f"results written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
