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

from .optimiser import OptimiserSettings
from .params import Parameters, Weights, default_parameters

__all__ = [
    "MODES",
    "ScenarioGoal",
    "ScriptedDisturbance",
    "MonteCarlo",
    "Scenario",
    "scenario_from_dict",
    "scenario_to_dict",
    "default_latency_ms",
]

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

    @property
    def end_tick(self) -> int:
        return round(max(g.hit_time_s for g in self.goals) / self.params.timing.firmware_period_s)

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


_TOP = {"description", "paper", "mode", "latency_ms", "goals", "disturbances", "plant", "optimiser"}


def scenario_from_dict(name: str, data: Mapping[str, Any], params: Parameters | None = None) -> Scenario:
    """The scenario of a TOML table (layout in the module docstring); goal weights default to ``params.weights``.

    Raises ValueError naming the key and what was expected.
    """
    params = params or default_parameters()
    table = _table(data, "", _TOP, {"goals"})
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
    )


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
    return out
