"""Scenario files: ``scenarios/<name>.toml`` of this checkout, or any TOML file a user names.

The layout of a file and its dataclasses are ``tloc_core.scenario``'s; this
module finds and reads files. ``NAME`` is a file in ``scenarios/``, anything
with a ``/`` or ending in ``.toml`` is a path. A bad file raises
:class:`ScenarioError`, one line naming the file, the key and what was expected.
"""

from __future__ import annotations

import argparse
import dataclasses
import tomllib
from functools import cache
from pathlib import Path

import numpy as np

from tloc_core.params import Parameters, Robot, default_parameters
from tloc_core.plant import Plant
from tloc_core.scenario import BALL_GAME_SLOT_S, CAMERAS, MODES, Scenario, ScenarioGoal, ScriptedDisturbance, ball_game, scenario_from_dict
from tloc_core.throws import Throw

__all__ = ["SCENARIO_DIR", "ScenarioError", "Scenario", "ScenarioGoal", "ScriptedDisturbance", "scenario_names",
           "scenario", "load_scenario", "plant_for", "PARAMS_HELP", "add_override_arguments", "with_overrides",
           "catch_scenario", "BALL_GAME_SLOT_S"]

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"


class ScenarioError(ValueError):
    """A scenario that cannot be found or read: the message names the file and the key."""


def scenario_names() -> tuple[str, ...]:
    """The scenarios in ``scenarios/``, sorted."""
    return tuple(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))


def _path(name_or_file: str | Path) -> Path:
    text = str(name_or_file)
    if "/" in text or text.endswith(".toml"):
        return Path(text)
    path = SCENARIO_DIR / f"{text}.toml"
    if not path.exists():
        raise ScenarioError(f"unknown scenario {text!r}; expected one of {list(scenario_names())} or a .toml file")
    return path


def load_scenario(name_or_file: str | Path, params: Parameters | None = None) -> Scenario:
    """The scenario named (a file in scenarios/) or at a path; goal weights default to ``params``' (the robot's)."""
    path = _path(name_or_file)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        return scenario_from_dict(path.stem, data, params)
    except (OSError, tomllib.TOMLDecodeError, ValueError) as error:
        raise ScenarioError(f"{path}: {error}") from None


@cache
def scenario(name: str) -> Scenario:
    """A scenario of scenarios/ on the packaged robot (read once)."""
    return load_scenario(name, default_parameters())


def plant_for(sc: Scenario, plant_params: Parameters | None = None) -> tuple[Robot, Plant]:
    """The plant a scenario runs on: the robot of ``plant_params`` (default: the nominal one), with that
    file's friction if the scenario has friction."""
    params = plant_params or sc.params
    return params.robot, Plant.from_robot(params.robot, friction=params.friction if sc.friction else None)


# --------------------------------------------------------- command-line overrides

PARAMS_HELP = ("the plant's robot file (the layout of tloc_core/data/doggy.toml; its [robot] and [friction]): the "
               "simulated robot deviates from the nominal one, the controller keeps the packaged nominal model, "
               "as in the paper's Monte Carlo runs (default: the nominal robot)")


def add_override_arguments(parser: argparse.ArgumentParser) -> None:
    """Options that override a scenario file's mode, latency and optimiser settings (absent: the file's)."""
    group = parser.add_argument_group("overrides of the scenario file (absent: the file's values)")
    group.add_argument("--mode", choices=MODES, help="lockstep: deterministic, as fast as the machine allows; realtime: "
                                                     "1 kHz wall clock (file default: lockstep)")
    group.add_argument("--latency-ms", type=int, metavar="D",
                       help="a schedule built from the state at t applies from t + D; in lockstep a simulated delay "
                            "(default 0), in realtime the optimiser's planning budget (default 10)")
    group.add_argument("--iterations", type=int, help="Algorithm 1 iterations per update (default: 1)")
    group.add_argument("--proximal-weight", type=float, help="weight of the proximal term on x − x* (0: off; default: 1)")
    group.add_argument("--disturbance-estimate", action=argparse.BooleanOptionalAction, default=None,
                       help="estimate and compensate unmodelled torque (default: on)")
    group.add_argument("--discretisation", choices=("zoh", "euler"),
                       help="exact zero-order hold, or the paper's first order I + F T_s (default: zoh)")
    group.add_argument("--forecast", choices=("nonlinear", "linear"),
                       help="systemForecast through the nonlinear model or the previous linear models (default: nonlinear)")
    group.add_argument("--running-cost", choices=("per_step", "integral"),
                       help="sum running costs per step (Eq. 39) or times T_s (default: per_step)")
    game = parser.add_argument_group("overrides of a ball game's scenario (catch, throw)")
    game.add_argument("--throws", type=int, metavar="N", help="that many generated playable throws")
    game.add_argument("--seed", type=int, help="the camera's and the generated throws' seed")
    game.add_argument("--camera", choices=CAMERAS, help="the reference stereo camera, or a perfect one")
    for name, meta, what in (("--release", ("X", "Y", "Z"), "one throw's release point of the ball centre [m]"),
                             ("--velocity", ("VX", "VY", "VZ"), "its release velocity [m/s]"),
                             ("--target", ("X", "Y", "Z"), "where it shall go [m] (default: back to the thrower)")):
        game.add_argument(name, type=float, nargs=3, metavar=meta, help=what)
    game.add_argument("--release-time", type=float, metavar="SECONDS", help="its release time, within the first 50 ms")


_SETTINGS_OPTIONS = {"iterations": "iterations_per_update", "proximal_weight": "proximal_weight",
                     "disturbance_estimate": "estimate_disturbance", "discretisation": "discretisation",
                     "forecast": "forecast", "running_cost": "running_cost_scale"}


def with_overrides(sc: Scenario, args: argparse.Namespace) -> Scenario:
    """``sc`` with the options of :func:`add_override_arguments` that were given; ValueError on a bad value."""
    changes = {field: getattr(args, option) for option, field in _SETTINGS_OPTIONS.items() if getattr(args, option) is not None}
    settings = dataclasses.replace(sc.settings, **changes)
    if args.latency_ms is not None and args.latency_ms < 0:
        raise ValueError(f"--latency-ms: expected >= 0, got {args.latency_ms}")
    sc = dataclasses.replace(sc, settings=settings, mode=args.mode or sc.mode,
                             latency_ms=sc.latency_ms if args.latency_ms is None else args.latency_ms)
    return _ball_game_overrides(sc, args)


_BALL_GAME_OPTIONS = ("throws", "seed", "camera", "release", "velocity", "target", "release_time")


def _ball_game_overrides(sc: Scenario, args: argparse.Namespace) -> Scenario:
    """``sc`` with the ball-game options given: generated throws (--throws, --seed) or one given throw
    (--release, --velocity, --target, --release-time), and the camera; ValueError on a bad value."""
    given = [option for option in _BALL_GAME_OPTIONS if getattr(args, option, None) is not None]
    if not given:
        return sc
    if not sc.ball_game:
        raise ValueError(f"--{given[0].replace('_', '-')}: scenario {sc.name} is no ball game (catch, throw)")
    seed = sc.seed if args.seed is None else args.seed
    camera = args.camera or sc.camera
    if args.release is not None or args.velocity is not None:
        if args.release is None or args.velocity is None:
            raise ValueError("--release, --velocity: expected both for a throw")
        throw = Throw(1, args.release_time or 0.0, np.array(args.release), np.array(args.velocity),
                      None if args.target is None else np.array(args.target))
        return ball_game(sc, seed=seed, camera=camera, throws=(throw,))
    if args.throws is not None and args.throws < 1:
        raise ValueError(f"--throws: expected an integer >= 1, got {args.throws}")
    if sc.generated or args.throws is not None:
        return ball_game(sc, generate=args.throws or sc.generated, seed=seed, camera=camera)
    relative = tuple(dataclasses.replace(t, release_time_s=t.release_time_s - i * BALL_GAME_SLOT_S)
                     for i, t in enumerate(sc.throws))
    return ball_game(sc, seed=seed, camera=camera, throws=relative)


def catch_scenario(throws: int = 1, seed: int = 0, camera: str = "default") -> Scenario:
    """scenarios/catch.toml with ``throws`` generated throws, seeded ``seed``."""
    return ball_game(scenario("catch"), generate=throws, seed=seed, camera=camera)
