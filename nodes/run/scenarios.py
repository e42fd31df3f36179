"""Scenarios the stack can play: the paper's single-goal experiments and ``batting``.

A scenario is a list of goals (p, v, T absolute), optional scripted
disturbances, the plant's extras, and the tick at which the run ends (the
last goal's T). ``batting`` is the paper's intended use (Section 8.5): four
hits, each followed by a return to the upright rest with zero velocity.
Goal times lie on the 50 ms update grid so that the next goal is planned at
the very tick the previous one is due.

``throw`` is one throw given on the command line (``--release``,
``--velocity``, ``--target``, ``--release-time``; checked by
``throws.check_throw``), played in one slot like a catch's throw.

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
           "plant_for", "catch_scenario", "throw_scenario", "add_ball_game_arguments", "add_scenario_arguments", "scenario_from_args", "scenario_arguments"]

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


SCENARIOS = ("a", "b", "c", "elasticity", "friction", "batting", "catch", "throw")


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


def _ball_game(name: str, description: str, throws: list[Throw], *, camera: str, seed: int) -> Scenario:
    """Throw i in slot i, its release put on the integer-ns grid of the wire (so that the stack and the
    in-process game fly the same ball), a hold goal at every slot's end."""
    from dataclasses import replace

    if camera not in CAMERAS:
        raise ValueError(f"--camera: expected one of {list(CAMERAS)}, got {camera!r}")
    params = default_parameters()
    placed = [replace(t, release_time_s=round((i * CATCH_SLOT_S + t.release_time_s) * 1e9) * 1e-9)
              for i, t in enumerate(throws)]
    rest = (0.0, 0.0, float(params.robot.pivot_m[2] + params.robot.arm_length_m))
    holds = tuple(ScenarioGoal(rest, (0.0, 0.0, 0.0), round((i + 1) * CATCH_SLOT_S, 3), params.weights)
                  for i in range(len(throws)))
    return Scenario(name, description, holds, params=params, throws=tuple(placed), camera=camera, seed=seed,
                    duration_s=round(len(throws) * CATCH_SLOT_S, 3))


@cache
def catch_scenario(throws: int = 1, seed: int = 0, camera: str = "default") -> Scenario:
    """``throws`` generated playable throws, seeded ``seed``, one per slot (module docstring)."""
    from tloc_core.ball import default_ball_world
    from tloc_core.game import generated_throw, make_game, throw_rngs

    if isinstance(throws, bool) or not isinstance(throws, int) or throws < 1:
        raise ValueError(f"--throws: expected an integer >= 1, got {throws!r}")
    game = make_game(default_parameters(), default_ball_world())
    drawn = [generated_throw(game, throw_rngs(seed, i)[0], ball_id=i + 1) for i in range(throws)]
    return _ball_game("catch", f"the ball game: {throws} generated throw(s), seed {seed}, {camera} camera", drawn,
                      camera=camera, seed=seed)


def throw_scenario(*, release_m, velocity_mps, target_m=None, release_time_s: float = 0.0, seed: int = 0,
                   camera: str = "default") -> Scenario:
    """One throw from the command line (ball id 1, its camera drawing as throw 0 of a catch seeded ``seed``).

    Raises:
        ValueError: the throw is not physically possible (NaN, a release or target below the ground or
            inside the robot's reach), or its release is not within the slot's first 50 ms.
    """
    from tloc_core.ball import default_ball_world
    from tloc_core.throws import check_throw

    params = default_parameters()
    throw = Throw(1, release_time_s, np.asarray(release_m, dtype=float), np.asarray(velocity_mps, dtype=float),
                  None if target_m is None else np.asarray(target_m, dtype=float))
    check_throw(throw, world=default_ball_world(), robot=params.robot)
    if throw.release_time_s >= params.timing.optimiser_period_s:
        raise ValueError(f"--release-time: expected within the first {params.timing.optimiser_period_s} s "
                         f"(the throw's phase in its slot), got {release_time_s}")
    return _ball_game("throw", f"one throw from {throw.release_m.round(3).tolist()} m at "
                      f"{throw.velocity_mps.round(3).tolist()} m/s, {camera} camera", [throw], camera=camera, seed=seed)


def scenario(name: str, *, throws: int = 1, seed: int = 0, camera: str = "default", **throw) -> Scenario:
    """A scenario by name; ``throws``, ``seed`` and ``camera`` make the ``catch`` one, ``throw`` the keyword
    arguments of :func:`throw_scenario` (release_m, velocity_mps, target_m, release_time_s)."""
    if name == "catch":
        return catch_scenario(throws, seed, camera)
    if name == "throw":
        if throw.get("release_m") is None or throw.get("velocity_mps") is None:
            raise ValueError("--scenario throw: expected --release X Y Z and --velocity VX VY VZ")
        return throw_scenario(seed=seed, camera=camera, **throw)
    try:
        return _scenarios()[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; expected one of {list(SCENARIOS)}") from None


def add_scenario_arguments(parser) -> None:
    """--scenario, and the ball games' arguments (:func:`add_ball_game_arguments`)."""
    parser.add_argument("--scenario", default="a", choices=SCENARIOS, help="what to play (default: %(default)s)")
    add_ball_game_arguments(parser)


def add_ball_game_arguments(parser) -> None:
    """catch's --throws, --seed and --camera; throw's --release, --velocity, --target, --release-time."""
    parser.add_argument("--throws", type=int, default=1, help="catch: how many generated throws (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="catch: the throws' and the camera's seed (default: %(default)s)")
    parser.add_argument("--camera", default="default", choices=CAMERAS,
                        help="catch, throw: the stereo camera of reference-ball.md, or a perfect one (default: %(default)s)")
    for name, meta, what in (("--release", ("X", "Y", "Z"), "release point of the ball centre [m]"),
                             ("--velocity", ("VX", "VY", "VZ"), "release velocity [m/s]"),
                             ("--target", ("X", "Y", "Z"), "where the ball shall go [m] (default: back to the thrower)")):
        parser.add_argument(name, type=float, nargs=3, metavar=meta, help=f"throw: {what}")
    parser.add_argument("--release-time", type=float, default=0.0, metavar="SECONDS",
                        help="throw: release time, within the first 50 ms (default: %(default)s)")


_THROW_OPTIONS = (("release", "release_m"), ("velocity", "velocity_mps"), ("target", "target_m"))


def scenario_from_args(parser, args) -> Scenario:
    """The scenario the arguments name; a bad value is the parser's error (one line, exit code 2)."""
    throw = {key: getattr(args, option) for option, key in _THROW_OPTIONS}
    try:
        return scenario(args.scenario, throws=args.throws, seed=args.seed, camera=args.camera,
                        release_time_s=args.release_time, **throw)
    except ValueError as error:
        parser.error(str(error))


def scenario_arguments(args) -> list[str]:
    """The command-line arguments that give a node the same scenario."""
    out = ["--scenario", args.scenario, "--throws", str(args.throws), "--seed", str(args.seed), "--camera", args.camera,
           "--release-time", repr(args.release_time)]
    for option, _ in _THROW_OPTIONS:
        if getattr(args, option) is not None:
            out += [f"--{option}", *map(repr, getattr(args, option))]
    return out


def plant_for(sc: Scenario) -> tuple[Robot, Plant]:
    """The plant a scenario runs on (nominal robot, friction if the scenario has it)."""
    robot = sc.params.robot
    return robot, Plant.from_robot(robot, friction=sc.params.friction if sc.friction else None)
