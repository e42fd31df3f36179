"""Scenarios the stack can play: the paper's single-goal experiments and ``batting``.

A scenario is a list of goals (p, v, T absolute), optional scripted
disturbances, the plant's extras, and the tick at which the run ends (the
last goal's T). ``batting`` is the paper's intended use (Section 8.5): four
hits, each followed by a return to the upright rest with zero velocity.
Goal times lie on the 50 ms update grid so that the next goal is planned at
the very tick the previous one is due.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np

from tloc_core.params import Parameters, Robot, Weights, default_parameters
from tloc_core.plant import Plant

__all__ = ["ScenarioGoal", "ScriptedDisturbance", "Scenario", "SCENARIOS", "scenario", "plant_for"]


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

    @property
    def end_tick(self) -> int:
        return round(max(g.hit_time_s for g in self.goals) / self.params.timing.firmware_period_s)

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


SCENARIOS = ("a", "b", "c", "elasticity", "friction", "batting")


def scenario(name: str) -> Scenario:
    try:
        return _scenarios()[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; expected one of {list(SCENARIOS)}") from None


def plant_for(sc: Scenario) -> tuple[Robot, Plant]:
    """The plant a scenario runs on (nominal robot, friction if the scenario has it)."""
    robot = sc.params.robot
    return robot, Plant.from_robot(robot, friction=sc.params.friction if sc.friction else None)
