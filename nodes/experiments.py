"""The paper's experiments (Section 8) in one process, printed like its Table 3.

    python -m nodes.experiments a b c          # some
    python -m nodes.experiments --all          # all, Monte Carlo included
    python -m nodes.experiments my.toml        # a scenario file of one goal
    python -m nodes.experiments goal --p 0.3 0.5 1.6 --v 0 -2 0 --T 0.5
    python -m nodes.experiments throw --release 4 0.5 1.5 --velocity -4.5 -0.5 3.5 [--camera perfect]
    python -m nodes.experiments catch --throws 100 --seed 1 [--camera perfect] [--json FILE]

An experiment is a scenario file (scenarios/NAME.toml, or a path), the same
files launch.py plays on the distributed stack. Every experiment starts upright at rest and runs the in-process multi-rate loop
(tloc_core.sim, through tloc_core.experiments) up to exactly t = T. (Importing the
nodes package first sets one BLAS thread per process.) Monte Carlo runs its plants in parallel
worker processes with a progress bar and writes a scatter plot like the
paper's Figure 11.

``throw`` and ``catch`` play the ball game (tloc_core.game): one given throw, or N
generated playable throws in sequence, each from the upright rest, seeded per
throw so that the worker processes give the same results as one process.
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
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from nodes.bus.node import UsageParser
from nodes.run.scenarios import PARAMS_HELP, add_override_arguments, load_scenario, with_overrides
from tloc_core.ball import default_ball_world
from tloc_core.experiments import (
    EXPERIMENT_ORDER,
    check_in_process,
    goal_scenario,
    monte_carlo_plants,
    monte_carlo_summary,
    run_single,
)
from tloc_core.game import Game, GameSettings, ThrowResult, catch_summary, generated_throw, make_game, play_throw, throw_rngs
from tloc_core.optimiser import OptimiserSettings, warm_up
from tloc_core.params import Parameters, Robot, default_parameters, load_parameters
from tloc_core.scenario import Scenario
from tloc_core.throws import Throw, check_throw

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
                f"runs here. Example: python -m nodes.experiments a c --json out.json. The ball game: "
                "python -m nodes.experiments throw --help, python -m nodes.experiments catch --help"),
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


# ------------------------------------------------------------- the ball game

def _game_parser(command: str) -> argparse.ArgumentParser:
    what = {"throw": "Play one throw: the camera, the tracker refining the goal every 50 ms, the hit, the return "
                     "to rest; print where the ball went.",
            "catch": "Play N generated playable throws in sequence (each from the upright rest) and print the "
                     "summary: hit rate, landing error, peak torque, rest error."}[command]
    parser = UsageParser(prog=f"python -m nodes.experiments {command}", description=what)
    if command == "throw":
        parser.add_argument("--release", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"),
                            help="release point of the ball centre [m]")
        parser.add_argument("--velocity", type=float, nargs=3, required=True, metavar=("VX", "VY", "VZ"),
                            help="release velocity [m/s]")
        parser.add_argument("--target", type=float, nargs=3, metavar=("X", "Y", "Z"),
                            help="where the ball shall go [m] (default: the release point, back to the thrower)")
        parser.add_argument("--release-time", type=float, default=0.0, metavar="SECONDS",
                            help="release time after the start [s] (default: %(default)s)")
    else:
        parser.add_argument("--throws", type=int, required=True, metavar="N", help="number of throws")
        parser.add_argument("--workers", type=int, default=2, help="worker processes (default: %(default)s)")
        parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--seed", type=int, default=1, help="seed of the throws and the camera (default: %(default)s)")
    parser.add_argument("--camera", choices=("perfect", "default"), default="default",
                        help="perfect: no noise, no misses; default: the reference stereo camera (default: %(default)s)")
    parser.add_argument("--restart-each-refinement", action="store_true",
                        help="send every goal revision as a new goal id: the optimiser restarts from the initial "
                             "guess instead of warm-starting")
    parser.add_argument("--min-refinement-lead-ms", type=float, default=GameSettings().min_refinement_lead_s * 1e3,
                        help="no refinement whose T is less than this ahead [ms] (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the results (SI units)")
    return parser


_GAME: Game | None = None


def _game(camera: str) -> Game:
    return make_game(default_parameters(), default_ball_world(), perfect_camera=camera == "perfect")


def _catch_init(camera: str, settings: GameSettings) -> None:
    global _GAME
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    warm_up(default_parameters().robot, default_parameters().timing, settings.optimiser)
    _GAME = _game(camera)


def _catch_task(args: tuple[int, int, GameSettings]) -> ThrowResult:
    index, seed, settings = args
    return play_generated(_GAME, seed=seed, index=index, settings=settings)


def play_generated(game: Game, *, seed: int, index: int, settings: GameSettings) -> ThrowResult:
    """Throw ``index`` of the sequence seeded ``seed``: generated and played with its own rngs."""
    throw_rng, camera_rng = throw_rngs(seed, index)
    throw = generated_throw(game, throw_rng, ball_id=index + 1, settings=settings)
    return play_throw(game, throw, rng=camera_rng, settings=settings)


def play_catch(*, throws: int, seed: int, camera: str, settings: GameSettings, workers: int,
               progress: bool) -> list[ThrowResult]:
    """N generated throws, in ``workers`` processes (1: in this one); the same results either way."""
    from tqdm import tqdm

    tasks = [(i, seed, settings) for i in range(throws)]
    bar = dict(total=throws, desc="catch", disable=not progress, file=sys.stderr)
    if workers <= 1:
        _catch_init(camera, settings)
        return list(tqdm(map(_catch_task, tasks), **bar))
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_catch_init,
                             initargs=(camera, settings)) as pool:
        return list(tqdm(pool.map(_catch_task, tasks), **bar))


def _fmt(value: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "—" if value is None else f"{value * scale:.{digits}f}"


def format_throw(r: dict[str, Any]) -> str:
    """One throw's outcome in a few lines (mm, m/s, N m)."""
    if not r["playable"]:
        return f"not played: {r['reason']}; no goal sent, the robot stayed at rest"
    vec = lambda a, s=1.0, d=2: "—" if a is None else "(" + ", ".join(f"{x * s:.{d}f}" for x in a) + ")"  # noqa: E731
    lines = [
        f"hit: {'yes' if r['hit'] else 'NO'} at {_fmt(r['contact_time_s'], 1, 4)} s (last revision's T "
        f"{_fmt(r['planned_T_s'], 1, 4)} s, {r['goal_revisions']} goal revisions)",
        f"ball at contact {vec(r['contact_ball_position_m'], 1e3, 1)} mm, velocity in "
        f"{vec(r['ball_velocity_before_mps'])} m/s, out {vec(r['ball_velocity_after_mps'])} m/s",
        f"bat at contact {vec(r['bat_position_at_contact_m'], 1e3, 1)} mm, velocity {vec(r['bat_velocity_at_contact_mps'])} m/s, "
        f"normal {vec(r['contact_normal'], 1, 3)}, m_eff {_fmt(r['effective_mass_kg'], 1, 3)} kg, "
        f"impulse {_fmt(r['impulse_ns'], 1, 3)} N s",
        f"target {vec(r['target_m'], 1e3, 0)} mm: landing error {_fmt(r['landing_error_m'], 1e3)} mm",
        f"peak |u| {vec(r['peak_torque_nm'], 1, 1)} N m; rest error {_fmt(r['rest_error_m'], 1e3, 3)} mm",
    ]
    return "\n".join(lines)


def format_catch(summary: dict[str, Any]) -> str:
    """The catch summary as a table (mm and N m)."""
    rows = [("landing error [mm] (hits)", summary["landing_error_m"], 1e3, 1),
            ("peak |u| max over axes [N m]", summary["peak_torque_nm"], 1.0, 1),
            ("rest error [mm]", summary["rest_error_m"], 1e3, 3),
            ("bat position error at contact [mm]", summary["bat_position_error_m"], 1e3, 2),
            ("bat velocity error at contact [m/s]", summary["bat_velocity_error_mps"], 1.0, 3),
            ("goal revisions", summary["goal_revisions"], 1.0, 0),
            ("m_eff rel. error, first revision [%]", summary["effective_mass_relative_error_first_revision"], 100, 2),
            ("m_eff rel. error, last revision [%]", summary["effective_mass_relative_error_last_revision"], 100, 2)]
    header = f"{'':<38} {'median':>9} {'p95':>9} {'max':>9}"
    lines = [f"hit rate {summary['hits']}/{summary['throws']} = {summary['hit_rate'] * 100:.1f} % "
             f"({summary['unplayable']} not played)", header, "-" * len(header)]
    for name, d, scale, digits in rows:
        lines.append(f"{name:<38} {_fmt(d['median'], scale, digits):>9} {_fmt(d['p95'], scale, digits):>9} "
                     f"{_fmt(d['max'], scale, digits):>9}")
    lines.append("peak |u| per axis, max over throws [N m]: "
                 + ", ".join(f"{v:.1f}" for v in summary["peak_torque_per_axis_max_nm"]))
    return "\n".join(lines)


def _write_json(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2))
    print(f"results written to {path}")


def main_game(command: str, argv: Sequence[str]) -> int:
    """``throw`` or ``catch`` (see the module docstring)."""
    parser = _game_parser(command)
    args = parser.parse_args(argv)
    try:
        settings = GameSettings(warm_start=not args.restart_each_refinement,
                                min_refinement_lead_s=args.min_refinement_lead_ms * 1e-3)
    except ValueError as error:
        parser.error(str(error))
    common = {"camera": args.camera, "seed": args.seed, "warm_start": settings.warm_start}
    if command == "throw":
        try:
            throw = Throw(1, args.release_time, np.array(args.release), np.array(args.velocity),
                          None if args.target is None else np.array(args.target))
            game = _game(args.camera)
            check_throw(throw, world=game.ball_world, robot=game.params.robot)  # before compiling anything
            warm_up(game.params.robot, game.params.timing, settings.optimiser)
            # The camera draws as throw 0 of a catch seeded --seed does, and the stack's `throw` scenario.
            result = play_throw(game, throw, rng=throw_rngs(args.seed, 0)[1], settings=settings).as_dict()
        except ValueError as error:
            parser.error(str(error))
        print(format_throw(result))
        if args.json is not None:
            _write_json(args.json, {"throw": result, **common})
        return 0
    if args.throws < 1 or args.workers < 1:
        parser.error(f"--throws and --workers: expected >= 1, got {args.throws} and {args.workers}")
    results = play_catch(throws=args.throws, seed=args.seed, camera=args.camera, settings=settings,
                         workers=args.workers, progress=not args.no_progress)
    summary = catch_summary(results)
    print(format_catch(summary))
    if args.json is not None:
        _write_json(args.json, {"summary": summary, "throws": [r.as_dict() for r in results], **common})
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in ("throw", "catch"):
        return main_game(argv[0], argv[1:])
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
