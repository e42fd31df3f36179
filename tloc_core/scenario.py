"""A scenario: what a run asks of the robot, as typed frozen dataclasses built from a TOML table.

A scenario is a list of goals (bat position p_d [m], velocity v_d [m/s] and
goal time T [s] after the start, with the cost weights of Eq. 12-17), scripted
disturbance torques on the plant's motor equation (Section 8.2 c), the plant's
extras (friction, Section 8.3; Monte Carlo parameter deviations, Section
8.4), the optimiser's settings, the clock mode and the optimiser latency D.
The run starts upright at rest and ends at the last goal's T.

The file layout (``scenarios/*.toml``; every key but ``goals`` optional)::

    description = "..."
    paper = "8.2, Table 2"
    mode = "lockstep"                 # or "realtime"
    latency_ms = 0                    # default: 0 in lockstep, 10 in realtime
    [[goals]]
    p_m = [0.0, 0.0, 1.9]
    v_mps = [5.0, 0.0, 0.0]
    hit_time_s = 0.3
    weights = { q_p = 5e6 }           # over the robot's [weights]
    [[disturbances]]
    torque_nm = [10.0, 0.0, 2.0]
    start_s = 0.054
    end_s = 0.1                       # default: until the end
    [plant]
    friction = true
    [plant.monte_carlo]
    runs = 100
    seed = 20140101
    inertia_stiffness_spread = 0.10
    damping_max_fraction_of_stiffness = 0.10
    [optimiser]                       # tloc_core.optimiser.OptimiserSettings' fields
    iterations_per_update = 1

A ball game (Sections 1.2, 7) has a ``[ball_game]`` table and then needs no
goals (the tracker makes the hits' goals from the camera)::

    [ball_game]
    camera = "default"                # or "perfect" (no noise, no misses)
    seed = 1                          # the camera's (and the generated throws') seed
    throws = 20                       # that many generated playable throws (game.generated_throw)
    [[throws]]                        # or given throws, instead of a count
    release_m = [3.9, -0.58, 1.21]
    velocity_mps = [-3.39, 0.94, 6.24]
    target_m = [3.9, -0.58, 1.21]     # default: back to the thrower
    release_time_s = 0.0              # absolute; throw i must lie in slot i (below)

Throw i (ball id i + 1) is played in slot i of ``BALL_GAME_SLOT_S``: a
generated one is released at the slot's start plus its own phase. A slot
holds the longest throw the game plays (release, the players' latest reach
time, the intercept horizon, the rest goal's 0.5 s). Unless given, the goals
are a rest goal (upright, zero velocity) at every slot's end, which holds the
robot between throws; the run ends with the last slot.

Parsing is pure (a dict in, dataclasses out): reading files is the caller's.
A bad table raises ValueError naming the key (``goals[2].p_m``) and what was
expected.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .optimiser import OptimiserSettings
from .params import Parameters, Weights, default_parameters
from .throws import Throw

__all__ = [
    "MODES",
    "ScenarioGoal",
    "ScriptedDisturbance",
    "MonteCarlo",
    "Scenario",
    "scenario_from_dict",
    "scenario_to_dict",
    "default_latency_ms",
    "CAMERAS",
    "BALL_GAME_SLOT_S",
    "ball_game",
]

CAMERAS = ("default", "perfect")

BALL_GAME_SLOT_S = 3.75
"""One throw's slot [s], a multiple of the 50 ms update period: at least the players' latest reach time
(1.2 s) + the intercept horizon (2 s) + the rest goal's 0.5 s + one period (tests/test_game_nodes.py checks
it against the ball world and the game's settings)."""

MODES = ("lockstep", "realtime")


def default_latency_ms(mode: str) -> int:
    """D when neither the scenario nor the user gives one: 0 in lockstep (the paper's timing), 10 in
    realtime (the optimiser's planning budget: it plans from where the running policy will have
    brought the robot by then, so a schedule that arrives in time fits)."""
    return 10 if mode == "realtime" else 0


@dataclass(frozen=True)
class ScenarioGoal:
    """Be at p_m (3,) [m] with v_mps (3,) [m/s] at hit_time_s [s] after the start, costed with ``weights``."""

    p_m: tuple[float, float, float]
    v_mps: tuple[float, float, float]
    hit_time_s: float
    weights: Weights = field(default_factory=Weights)


@dataclass(frozen=True)
class ScriptedDisturbance:
    """torque_nm (3,) [N m] added to u from start_s [s] until end_s [s] (None: to the end)."""

    torque_nm: tuple[float, float, float]
    start_s: float
    end_s: float | None = None


@dataclass(frozen=True)
class MonteCarlo:
    """Plants that deviate from the nominal robot (Section 8.4), drawn with ``seed``.

    Attributes:
        runs: how many plants.
        seed: seed of numpy's default generator.
        inertia_stiffness_spread: each B and K entry uniform in ±spread of nominal [-].
        damping_max_fraction_of_stiffness: each D entry uniform in [0, fraction·K] [s].
    """

    runs: int
    seed: int
    inertia_stiffness_spread: float = 0.0
    damping_max_fraction_of_stiffness: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A run: goals, disturbances, plant extras, optimiser settings, mode and latency.

    Attributes:
        name: the file's stem, e.g. "a".
        description: one line for people.
        goals: in order of hit_time_s.
        disturbances: scripted torques.
        friction: the plant has motor-side friction (the controller never models it).
        params: the nominal robot, timing and weight defaults (not compared: the robot is the run's, not the scenario's).
        paper: the section of the paper it reproduces ("" for none).
        monte_carlo: deviating plants for in-process runs, or None.
        settings: how the optimiser carries out Algorithm 1.
        mode: "lockstep" or "realtime".
        latency_ms: D [ms], or None for the mode's default (:func:`default_latency_ms`).
        throws: a ball game's throws, in slots (module docstring); empty: no ball game.
        camera: a ball game's camera, "default" or "perfect".
        seed: a ball game's seed (the camera's; the generated throws').
        generated: how many of the throws were generated from ``seed`` (0: given).
        duration_s: the run's length [s]; None: the last goal's T.
    """

    name: str
    description: str
    goals: tuple[ScenarioGoal, ...]
    disturbances: tuple[ScriptedDisturbance, ...] = ()
    friction: bool = False
    params: Parameters = field(default_factory=default_parameters, repr=False, compare=False)
    paper: str = ""
    monte_carlo: MonteCarlo | None = None
    settings: OptimiserSettings = field(default_factory=OptimiserSettings)
    mode: str = "lockstep"
    latency_ms: int | None = None
    throws: tuple[Throw, ...] = field(default=(), compare=False)  # arrays: compared through generated, seed
    camera: str = "default"
    seed: int = 0
    generated: int = 0
    duration_s: float | None = None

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


# ----------------------------------------------------------------- parsing

def _table(value: Any, where: str, known: set[str], required: set[str] = frozenset()) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ValueError(f"{where or 'the file'}: expected a table, got {value!r}")
    prefix = f"{where}." if where else ""
    if unknown := sorted(set(value) - known):
        raise ValueError(f"{prefix}{unknown[0]}: unknown key; expected some of {sorted(known)}")
    if missing := sorted(required - set(value)):
        raise ValueError(f"{prefix}{missing[0]}: missing; expected it in {where or 'the file'}")
    return value


def _number(value: Any, where: str, *, minimum: float | None = None, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{where}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{where}: expected a positive number, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{where}: expected a number >= {minimum}, got {value!r}")
    return float(value)


def _integer(value: Any, where: str, *, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{where}: expected a whole number >= {minimum}, got {value!r}")
    return value


def _vector3(value: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ValueError(f"{where}: expected 3 numbers, got {value!r}")
    return tuple(_number(x, f"{where}[{i}]") for i, x in enumerate(value))  # type: ignore[return-value]


def _string(value: Any, where: str, choices: tuple[str, ...] = ()) -> str:
    if not isinstance(value, str) or (choices and value not in choices):
        raise ValueError(f"{where}: expected {' or '.join(map(repr, choices)) if choices else 'a string'}, got {value!r}")
    return value


def _boolean(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{where}: expected true or false, got {value!r}")
    return value


def _weights(value: Any, where: str, default: Weights) -> Weights:
    names = {f.name for f in dataclasses.fields(Weights)}
    table = _table(value, where, names)
    return dataclasses.replace(default, **{k: _number(v, f"{where}.{k}", positive=True) for k, v in table.items()})


def _goal(value: Any, where: str, default_weights: Weights) -> ScenarioGoal:
    table = _table(value, where, {"p_m", "v_mps", "hit_time_s", "weights"}, {"p_m", "v_mps", "hit_time_s"})
    return ScenarioGoal(
        p_m=_vector3(table["p_m"], f"{where}.p_m"),
        v_mps=_vector3(table["v_mps"], f"{where}.v_mps"),
        hit_time_s=_number(table["hit_time_s"], f"{where}.hit_time_s", positive=True),
        weights=_weights(table.get("weights", {}), f"{where}.weights", default_weights),
    )


def _disturbance(value: Any, where: str) -> ScriptedDisturbance:
    table = _table(value, where, {"torque_nm", "start_s", "end_s"}, {"torque_nm"})
    start = _number(table.get("start_s", 0.0), f"{where}.start_s", minimum=0.0)
    end = None if "end_s" not in table else _number(table["end_s"], f"{where}.end_s", minimum=start)
    return ScriptedDisturbance(_vector3(table["torque_nm"], f"{where}.torque_nm"), start, end)


def _monte_carlo(value: Any, where: str) -> MonteCarlo:
    names = {f.name for f in dataclasses.fields(MonteCarlo)}
    table = _table(value, where, names, {"runs", "seed"})
    return MonteCarlo(
        runs=_integer(table["runs"], f"{where}.runs", minimum=1),
        seed=_integer(table["seed"], f"{where}.seed", minimum=0),
        inertia_stiffness_spread=_number(table.get("inertia_stiffness_spread", 0.0), f"{where}.inertia_stiffness_spread", minimum=0.0),
        damping_max_fraction_of_stiffness=_number(
            table.get("damping_max_fraction_of_stiffness", 0.0), f"{where}.damping_max_fraction_of_stiffness", minimum=0.0),
    )


def _settings(value: Any, where: str) -> OptimiserSettings:
    defaults = OptimiserSettings()
    fields = {f.name: getattr(defaults, f.name) for f in dataclasses.fields(OptimiserSettings)}
    table = _table(value, where, set(fields))
    kwargs: dict[str, Any] = {}
    for key, item in table.items():
        name, default = f"{where}.{key}", fields[key]
        if isinstance(default, bool):
            kwargs[key] = _boolean(item, name)
        elif isinstance(default, int):
            kwargs[key] = _integer(item, name, minimum=1)
        elif isinstance(default, float):
            kwargs[key] = _number(item, name, minimum=0.0)
        else:
            kwargs[key] = _string(item, name)
    try:
        return OptimiserSettings(**kwargs)
    except ValueError as error:
        raise ValueError(f"{where}.{error}") from None


_TOP = {"description", "paper", "mode", "latency_ms", "goals", "disturbances", "plant", "optimiser", "ball_game", "throws",
        "duration_s"}


def _given_throw(value: Any, where: str, index: int) -> Throw:
    table = _table(value, where, {"release_m", "velocity_mps", "target_m", "release_time_s"},
                   {"release_m", "velocity_mps"})
    target = table.get("target_m")
    return Throw(ball_id=index + 1, release_time_s=_number(table.get("release_time_s", 0.0), f"{where}.release_time_s",
                                                           minimum=0.0),
                 release_m=np.array(_vector3(table["release_m"], f"{where}.release_m")),
                 velocity_mps=np.array(_vector3(table["velocity_mps"], f"{where}.velocity_mps")),
                 target_m=None if target is None else np.array(_vector3(target, f"{where}.target_m")))


def _on_the_wire(time_s: float) -> float:
    """A release time on the integer-ns grid of the wire, so that the stack and the game fly the same ball."""
    return round(time_s * 1e9) * 1e-9


def ball_game(sc: Scenario, *, generate: int = 0, seed: int, camera: str, throws: tuple[Throw, ...] = (),
              params: Parameters | None = None) -> Scenario:
    """``sc`` as a ball game: ``generate`` playable throws drawn with ``seed`` (``game.generated_throw``,
    throw i from ``throw_rngs(seed, i)``), or the given ``throws`` (release times within their slot's first
    50 ms, relative to it); throw i in slot i, a rest goal at every slot's end. ValueError on a throw that is
    not physically possible (``throws.check_throw``) or out of its slot."""
    from dataclasses import replace

    from .ball import default_ball_world
    from .game import generated_throw, make_game, throw_rngs
    from .throws import check_throw

    params = params or sc.params
    camera = _string(camera, "ball_game.camera", CAMERAS)
    world = default_ball_world()
    if generate:
        game = make_game(params, world)
        throws = tuple(generated_throw(game, throw_rngs(seed, i)[0], ball_id=i + 1) for i in range(generate))
    if not throws:
        raise ValueError("ball_game: expected throws = N or [[throws]] tables")
    period = params.timing.optimiser_period_s
    placed = []
    for i, t in enumerate(throws):
        check_throw(t, world=world, robot=params.robot)
        if not t.release_time_s < period:
            raise ValueError(f"throws[{i}].release_time_s: expected within its slot's first {period} s, "
                             f"got {t.release_time_s}")
        placed.append(replace(t, ball_id=i + 1, release_time_s=_on_the_wire(i * BALL_GAME_SLOT_S + t.release_time_s)))
    rest = (0.0, 0.0, float(params.robot.pivot_m[2] + params.robot.arm_length_m))
    holds = tuple(ScenarioGoal(rest, (0.0, 0.0, 0.0), round((i + 1) * BALL_GAME_SLOT_S, 3), params.weights)
                  for i in range(len(placed)))
    return dataclasses.replace(sc, goals=holds, throws=tuple(placed), camera=camera, seed=seed, generated=generate,
                               duration_s=round(len(placed) * BALL_GAME_SLOT_S, 3))


def scenario_from_dict(name: str, data: Mapping[str, Any], params: Parameters | None = None) -> Scenario:
    """The scenario of a TOML table (layout in the module docstring); goal weights default to ``params.weights``.

    Raises ValueError naming the key and what was expected.
    """
    params = params or default_parameters()
    table = _table(data, "", _TOP)
    if "ball_game" in table and "goals" not in table:
        return _ball_game_from_dict(name, table, params)
    if "goals" not in table:
        raise ValueError("goals: missing; expected it in the file")
    goals = table["goals"]
    if not isinstance(goals, list) or not goals:
        raise ValueError(f"goals: expected at least one [[goals]] table, got {goals!r}")
    parsed = tuple(_goal(g, f"goals[{i}]", params.weights) for i, g in enumerate(goals))
    times = [g.hit_time_s for g in parsed]
    if times != sorted(times) or len(set(times)) != len(times):
        raise ValueError(f"goals: expected strictly increasing hit_time_s, got {times}")
    disturbances = table.get("disturbances", [])
    if not isinstance(disturbances, list):
        raise ValueError(f"disturbances: expected [[disturbances]] tables, got {disturbances!r}")
    plant = _table(table.get("plant", {}), "plant", {"friction", "monte_carlo"})
    mode = _string(table.get("mode", "lockstep"), "mode", MODES)
    return Scenario(
        name=name,
        description=_string(table.get("description", ""), "description"),
        goals=parsed,
        disturbances=tuple(_disturbance(d, f"disturbances[{i}]") for i, d in enumerate(disturbances)),
        friction=_boolean(plant.get("friction", False), "plant.friction"),
        params=params,
        paper=_string(table.get("paper", ""), "paper"),
        monte_carlo=_monte_carlo(plant["monte_carlo"], "plant.monte_carlo") if "monte_carlo" in plant else None,
        settings=_settings(table.get("optimiser", {}), "optimiser"),
        mode=mode,
        latency_ms=_integer(table["latency_ms"], "latency_ms", minimum=0) if "latency_ms" in table else None,
        **_played_throws(table, params),
    )


def _played_throws(table: Mapping[str, Any], params: Parameters) -> dict[str, Any]:
    """A table with its goals given (as :func:`scenario_to_dict` writes a ball game): its throws, absolute."""
    if "ball_game" not in table:
        return {}
    game = _table(table["ball_game"], "ball_game", {"camera", "seed", "throws"})
    throws = tuple(_given_throw(t, f"throws[{i}]", i) for i, t in enumerate(table.get("throws", [])))
    return {"throws": throws, "camera": _string(game.get("camera", "default"), "ball_game.camera", CAMERAS),
            "seed": _integer(game.get("seed", 0), "ball_game.seed", minimum=0),
            "generated": _integer(game.get("throws", 0), "ball_game.throws", minimum=0),
            "duration_s": _number(table["duration_s"], "duration_s", positive=True) if "duration_s" in table else None}


def _ball_game_from_dict(name: str, table: Mapping[str, Any], params: Parameters) -> Scenario:
    """A ball game's file: generated or given throws, placed in their slots, the hold goals made."""
    game = _table(table["ball_game"], "ball_game", {"camera", "seed", "throws"})
    given = table.get("throws", [])
    if not isinstance(given, list):
        raise ValueError(f"throws: expected [[throws]] tables, got {given!r}")
    generate = _integer(game["throws"], "ball_game.throws", minimum=1) if "throws" in game else 0
    if bool(generate) == bool(given):
        raise ValueError("ball_game.throws: expected either a number of generated throws or [[throws]] tables")
    base = Scenario(name=name, description=_string(table.get("description", ""), "description"), goals=(),
                    params=params, paper=_string(table.get("paper", ""), "paper"),
                    settings=_settings(table.get("optimiser", {}), "optimiser"),
                    mode=_string(table.get("mode", "lockstep"), "mode", MODES),
                    latency_ms=_integer(table["latency_ms"], "latency_ms", minimum=0) if "latency_ms" in table else None)
    return ball_game(base, generate=generate, seed=_integer(game.get("seed", 0), "ball_game.seed", minimum=0),
                     camera=game.get("camera", "default"),
                     throws=tuple(_given_throw(t, f"throws[{i}]", i) for i, t in enumerate(given)), params=params)


def scenario_to_dict(sc: Scenario) -> dict[str, Any]:
    """The table :func:`scenario_from_dict` reads back into an equal scenario, every value explicit."""
    plant: dict[str, Any] = {"friction": sc.friction}
    if sc.monte_carlo is not None:
        plant["monte_carlo"] = dataclasses.asdict(sc.monte_carlo)
    out: dict[str, Any] = {
        "description": sc.description,
        "paper": sc.paper,
        "mode": sc.mode,
        "goals": [{"p_m": list(g.p_m), "v_mps": list(g.v_mps), "hit_time_s": g.hit_time_s,
                   "weights": dataclasses.asdict(g.weights)} for g in sc.goals],
        "disturbances": [{"torque_nm": list(d.torque_nm), "start_s": d.start_s,
                          **({} if d.end_s is None else {"end_s": d.end_s})} for d in sc.disturbances],
        "plant": plant,
        "optimiser": dataclasses.asdict(sc.settings),
    }
    if sc.latency_ms is not None:
        out["latency_ms"] = sc.latency_ms
    if sc.ball_game:  # the throws as played (absolute times) and the goals made for them: read back as they are
        out["ball_game"] = {"camera": sc.camera, "seed": sc.seed, "throws": sc.generated}
        out["throws"] = [{"release_m": t.release_m.tolist(), "velocity_mps": t.velocity_mps.tolist(),
                          "target_m": t.target_m.tolist(), "release_time_s": t.release_time_s} for t in sc.throws]
    if sc.duration_s is not None:
        out["duration_s"] = sc.duration_s
    return out
