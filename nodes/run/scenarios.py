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

from tloc_core.params import Parameters, Robot, default_parameters
from tloc_core.plant import Plant
from tloc_core.scenario import MODES, Scenario, ScenarioGoal, ScriptedDisturbance, scenario_from_dict

__all__ = ["SCENARIO_DIR", "ScenarioError", "Scenario", "ScenarioGoal", "ScriptedDisturbance", "scenario_names",
           "scenario", "load_scenario", "plant_for", "PARAMS_HELP", "add_override_arguments", "with_overrides"]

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


_SETTINGS_OPTIONS = {"iterations": "iterations_per_update", "proximal_weight": "proximal_weight",
                     "disturbance_estimate": "estimate_disturbance", "discretisation": "discretisation",
                     "forecast": "forecast", "running_cost": "running_cost_scale"}


def with_overrides(sc: Scenario, args: argparse.Namespace) -> Scenario:
    """``sc`` with the options of :func:`add_override_arguments` that were given; ValueError on a bad value."""
    changes = {field: getattr(args, option) for option, field in _SETTINGS_OPTIONS.items() if getattr(args, option) is not None}
    settings = dataclasses.replace(sc.settings, **changes)
    if args.latency_ms is not None and args.latency_ms < 0:
        raise ValueError(f"--latency-ms: expected >= 0, got {args.latency_ms}")
    return dataclasses.replace(sc, settings=settings, mode=args.mode or sc.mode,
                               latency_ms=sc.latency_ms if args.latency_ms is None else args.latency_ms)
