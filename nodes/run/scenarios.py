"""Scenarios the stack can play: the paper's single-goal experiments and ``batting``.

A scenario is a list of goals (p, v, T absolute), optional scripted
disturbances, the plant's extras, and the tick at which the run ends (the
last goal's T). ``batting`` is the paper's intended use (Section 8.5): four
hits, each followed by a return to the upright rest with zero velocity.
Goal times lie on the 50 ms update grid so that the next goal is planned at
the very tick the previous one is due.

``catch`` is the ball game (Sections 1.2, 7): N seeded playable throws
(``tloc_core.game.generated_throw``, throw i from ``throw_rngs(seed, i)``,
ball id i + 1), one per slot of ``CATCH_SLOT_S``, released at the slot's
start plus the throw's own phase. A slot holds the longest throw the game
plays (release, the players' latest reach time and the intercept horizon,
then the rest goal's 0.5 s). Its goals are not the hits (the tracker makes
those from the camera) but a rest goal at the end of every slot, so the
robot is held upright between throws and to the end of the run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np

import math

from tloc_core.params import Parameters, Robot, Weights, default_parameters
from tloc_core.plant import Plant
from tloc_core.throws import Throw

__all__ = ["ScenarioGoal", "ScriptedDisturbance", "Scenario", "SCENARIOS", "CAMERAS", "CATCH_SLOT_S", "scenario",
           "plant_for", "catch_scenario", "add_scenario_arguments", "scenario_from_args", "scenario_arguments"]

CAMERAS = ("default", "perfect")


@dataclass(frozen=True)
class ScenarioGoal:
    """Be at p_m with v_mps at hit_time_s (absolute sim time)."""

    p_m: tuple[float, float, float]
    v_mps: tuple[float, float, float]
    hit_time_s: float
    weights: Weights = field(default_factory=Weights)


@dataclass(frozen=True)
class ScriptedDisturbance:
    torque_nm: tuple[float, float, float]
    start_s: float
    end_s: float | None = None


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    goals: tuple[ScenarioGoal, ...]
    disturbances: tuple[ScriptedDisturbance, ...] = ()
    friction: bool = False
    params: Parameters = field(default_factory=default_parameters, repr=False)
    throws: tuple[Throw, ...] = ()
    camera: str = "default"
    seed: int = 0
    duration_s: float | None = None  # the run's length; default: the last goal's T

    @property
    def end_tick(self) -> int:
        end_s = self.duration_s if self.duration_s is not None else max(g.hit_time_s for g in self.goals)
        return round(end_s / self.params.timing.firmware_period_s)

    @property
    def ball_game(self) -> bool:
        """Whether balls are thrown: the plant then simulates the world and its camera, and a tracker plays."""
        return bool(self.throws)

    def goal_ticks(self) -> list[int]:
        return [round(g.hit_time_s / self.params.timing.firmware_period_s) for g in self.goals]


def _on_sphere(direction: tuple[float, float, float], robot: Robot) -> tuple[float, float, float]:
    d = np.asarray(direction, dtype=float)
    return tuple((robot.pivot_m + robot.arm_length_m * d / np.linalg.norm(d)).round(4).tolist())


def _tangent(p: tuple[float, float, float], direction: tuple[float, float, float], speed: float, robot: Robot):
    r = np.asarray(p) - robot.pivot_m
    t = np.asarray(direction, dtype=float)
    t = t - (t @ r) / (r @ r) * r
    return tuple((speed * t / np.linalg.norm(t)).round(4).tolist())


def _from_experiment(params: Parameters, name: str) -> Scenario:
    e = params.experiment(name)
    disturbances = ()
    if np.any(e.disturbance_nm):
        disturbances = (ScriptedDisturbance(tuple(e.disturbance_nm.tolist()), e.disturbance_start_s),)
    goal = ScenarioGoal(tuple(e.p_m.tolist()), tuple(e.v_mps.tolist()), e.hit_time_s, e.weights)
    return Scenario(name, f"paper Section {e.paper}", (goal,), disturbances, e.friction, params)


def _batting(params: Parameters) -> Scenario:
    robot = params.robot
    rest = (0.0, 0.0, float(robot.pivot_m[2] + robot.arm_length_m))
    hits = []
    for direction, velocity_hint, speed in (
        ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), 5.0),
        ((0.5, 0.7, -0.5), (0.0, -1.0, 1.0), 1.7),
        ((-0.6, 0.3, 0.6), (0.0, 1.0, 0.5), 3.0),
        ((0.2, -0.7, 0.55), (-1.0, 0.0, 0.3), 4.0),
    ):
        p = _on_sphere(direction, robot)
        hits.append((p, _tangent(p, velocity_hint, speed, robot)))
    goals, t = [], 0.0
    for p, v in hits:
        t += 0.40
        goals.append(ScenarioGoal(p, v, round(t, 3), params.weights))
        t += 0.50
        goals.append(ScenarioGoal(rest, (0.0, 0.0, 0.0), round(t, 3), params.weights))
    return Scenario("batting", "paper Section 8.5: four hits, each followed by a return to rest", tuple(goals), (), False, params)


@cache
def _scenarios() -> dict[str, Scenario]:
    params = default_parameters()
    out = {name: _from_experiment(params, name) for name in ("elasticity", "a", "b", "c", "friction")}
    out["batting"] = _batting(params)
    return out


SCENARIOS = ("a", "b", "c", "elasticity", "friction", "batting", "catch")


def _catch_slot_s() -> float:
    from tloc_core.ball import default_ball_world
    from tloc_core.game import GameSettings
    from tloc_core.rebound import ReboundSettings

    params, settings = default_parameters(), GameSettings()
    longest = (default_ball_world().players.reach_time_s[1] + ReboundSettings().horizon_s
               + settings.rest_after_hit_s + params.timing.optimiser_period_s)
    period = params.timing.optimiser_period_s
    return math.ceil(longest / period - 1e-9) * period


CATCH_SLOT_S = round(_catch_slot_s(), 3)
"""One throw's slot in a catch scenario [s], a multiple of the 50 ms update period."""


@cache
def catch_scenario(throws: int = 1, seed: int = 0, camera: str = "default") -> Scenario:
    """``throws`` generated playable throws, seeded ``seed``, one per slot (module docstring)."""
    from dataclasses import replace

    from tloc_core.ball import default_ball_world
    from tloc_core.game import generated_throw, make_game, throw_rngs

    if isinstance(throws, bool) or not isinstance(throws, int) or throws < 1:
        raise ValueError(f"--throws: expected an integer >= 1, got {throws!r}")
    if camera not in CAMERAS:
        raise ValueError(f"--camera: expected one of {list(CAMERAS)}, got {camera!r}")
    params = default_parameters()
    game = make_game(params, default_ball_world(), perfect_camera=camera == "perfect")
    drawn = []
    for i in range(throws):
        throw = generated_throw(game, throw_rngs(seed, i)[0], ball_id=i + 1)
        # On the integer-ns grid of the wire, so that the stack and an in-process replay fly the same ball.
        release_ns = round((i * CATCH_SLOT_S + throw.release_time_s) * 1e9)
        drawn.append(replace(throw, release_time_s=release_ns * 1e-9))
    rest = (0.0, 0.0, float(params.robot.pivot_m[2] + params.robot.arm_length_m))
    holds = tuple(ScenarioGoal(rest, (0.0, 0.0, 0.0), round((i + 1) * CATCH_SLOT_S, 3), params.weights)
                  for i in range(throws))
    return Scenario("catch", f"the ball game: {throws} generated throw(s), seed {seed}, {camera} camera", holds,
                    params=params, throws=tuple(drawn), camera=camera, seed=seed,
                    duration_s=round(throws * CATCH_SLOT_S, 3))


def scenario(name: str, *, throws: int = 1, seed: int = 0, camera: str = "default") -> Scenario:
    """A scenario by name; ``throws``, ``seed`` and ``camera`` make the ``catch`` one."""
    if name == "catch":
        return catch_scenario(throws, seed, camera)
    try:
        return _scenarios()[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; expected one of {list(SCENARIOS)}") from None


def add_scenario_arguments(parser) -> None:
    """--scenario, and the catch scenario's --throws, --seed and --camera."""
    parser.add_argument("--scenario", default="a", choices=SCENARIOS, help="what to play (default: %(default)s)")
    parser.add_argument("--throws", type=int, default=1, help="catch: how many generated throws (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="catch: the throws' and the camera's seed (default: %(default)s)")
    parser.add_argument("--camera", default="default", choices=CAMERAS,
                        help="catch: the stereo camera of reference-ball.md, or a perfect one (default: %(default)s)")


def scenario_from_args(parser, args) -> Scenario:
    """The scenario the arguments name; a bad value is the parser's error (one line, exit code 2)."""
    try:
        return scenario(args.scenario, throws=args.throws, seed=args.seed, camera=args.camera)
    except ValueError as error:
        parser.error(str(error))


def scenario_arguments(args) -> list[str]:
    """The command-line arguments that give a node the same scenario."""
    return ["--scenario", args.scenario, "--throws", str(args.throws), "--seed", str(args.seed), "--camera", args.camera]


def plant_for(sc: Scenario) -> tuple[Robot, Plant]:
    """The plant a scenario runs on (nominal robot, friction if the scenario has it)."""
    robot = sc.params.robot
    return robot, Plant.from_robot(robot, friction=sc.params.friction if sc.friction else None)
