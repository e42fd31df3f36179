"""The paper's experiments (Section 8) as in-process runs, summarised in SI units like its Table 3.

An experiment is a scenario (``tloc_core.scenario``) of one goal and at most
one disturbance. It starts upright at rest and runs the in-process multi-rate
loop (``tloc_core.sim``) up to exactly t = T, with the scenario's optimiser
settings and latency D. A Monte Carlo scenario's plants deviate from the
nominal robot (``monte_carlo_plants``); running them in parallel and the
command line are ``nodes.experiments``'.

Pure numerics.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .params import Parameters, Robot
from .plant import Plant, perturbed_robot
from .scenario import MonteCarlo, Scenario, ScenarioGoal
from .sim import Disturbance, SimResult, simulate

__all__ = ["EXPERIMENT_ORDER", "check_in_process", "run_single", "goal_scenario", "monte_carlo_plants", "monte_carlo_summary",
           "random_reachable_goals"]

EXPERIMENT_ORDER = ("elasticity", "a", "b", "c", "friction", "montecarlo-BK", "montecarlo-BKD")


def check_in_process(sc: Scenario) -> None:
    """Raise ValueError unless the in-process loop can run ``sc`` (one goal, at most one disturbance)."""
    if len(sc.goals) != 1 or len(sc.disturbances) > 1:
        raise ValueError(f"{sc.name}: in-process runs take one goal and at most one disturbance, got "
                         f"{len(sc.goals)} goals and {len(sc.disturbances)} disturbances (run it with launch.py)")


def _disturbance(sc: Scenario) -> Disturbance | None:
    if not sc.disturbances:
        return None
    d, dt = sc.disturbances[0], sc.params.timing.firmware_period_s
    return Disturbance(torque_nm=np.asarray(d.torque_nm), start_tick=int(round(d.start_s / dt)),
                       end_tick=None if d.end_s is None else int(round(d.end_s / dt)))


def _simulate(sc: Scenario, plant_robot: Robot) -> SimResult:
    check_in_process(sc)
    params, goal = sc.params, sc.goals[0]
    plant = Plant.from_robot(plant_robot, friction=params.friction if sc.friction else None)
    return simulate(
        robot=params.robot,
        plant=plant,
        timing=params.timing,
        p=np.asarray(goal.p_m),
        v=np.asarray(goal.v_mps),
        hit_time_s=goal.hit_time_s,
        weights=goal.weights,
        settings=sc.settings,
        disturbance=_disturbance(sc),
        latency_ticks=sc.latency_ms or 0,
    )


def _summary(sc: Scenario, result: SimResult) -> dict[str, Any]:
    total = np.array([t.total_ms for t in result.timings])
    goal = sc.goals[0]
    return {
        "paper": sc.paper,
        "hit_time_s": goal.hit_time_s,
        "desired_position_m": list(goal.p_m),
        "desired_velocity_mps": list(goal.v_mps),
        "reached_position_m": result.reached_position.tolist(),
        "reached_velocity_mps": result.reached_velocity.tolist(),
        "position_error_m": result.position_error,
        "velocity_error_mps": result.velocity_error,
        "peak_torque_nm": result.peak_torque.tolist(),
        "final_state": result.final_state.tolist(),
        "updates": len(result.timings),
        "optimiser_ms": {
            "median": float(np.median(total)),
            "max": float(np.max(total)),
            **{
                part: float(np.median([getattr(t, f"{part}_ms") for t in result.timings]))
                for part in ("forecast", "linearise", "discretise", "dp")
            },
        },
    }


def monte_carlo_plants(robot: Robot, mc: MonteCarlo) -> list[Robot]:
    """The deviating plants: B and K per axis uniform in ±spread, D uniform in [0, fraction·K] (seeded)."""
    rng = np.random.default_rng(mc.seed)
    plants = []
    for _ in range(mc.runs):
        s = mc.inertia_stiffness_spread
        B_scale = rng.uniform(1.0 - s, 1.0 + s, 3)
        K_scale = rng.uniform(1.0 - s, 1.0 + s, 3)
        K = robot.stiffness_nm_per_rad * K_scale
        D = rng.uniform(0.0, 1.0, 3) * mc.damping_max_fraction_of_stiffness * K
        plants.append(perturbed_robot(robot, B_scale=B_scale, K_scale=K_scale, D=D))
    return plants


def run_single(sc: Scenario, *, plant_robot: Robot | None = None) -> dict[str, Any]:
    """One run of a one-goal scenario on ``plant_robot`` (default: the nominal robot); its JSON summary."""
    return _summary(sc, _simulate(sc, plant_robot or sc.params.robot))


def monte_carlo_summary(nominal: dict[str, Any], mc: MonteCarlo, runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The nominal run's summary with the distribution of the Monte Carlo ``runs`` (summaries of run_single)."""
    pos = np.array([r["position_error_m"] for r in runs])
    vel = np.array([r["velocity_error_mps"] for r in runs])
    return {
        **nominal,
        "runs": mc.runs,
        "seed": mc.seed,
        "position_errors_m": pos.tolist(),
        "velocity_errors_mps": vel.tolist(),
        "position_error_median_m": float(np.median(pos)),
        "position_error_max_m": float(np.max(pos)),
        "velocity_error_median_mps": float(np.median(vel)),
        "velocity_error_max_mps": float(np.max(vel)),
        "peak_torque_max_nm": np.max([r["peak_torque_nm"] for r in runs], axis=0).tolist(),
    }


def goal_scenario(params: Parameters, *, p: Sequence[float], v: Sequence[float], hit_time_s: float) -> Scenario:
    """A user's goal from upright at rest on the nominal plant, with the robot's weights."""
    dt = params.timing.firmware_period_s
    if round(hit_time_s / dt) < 1:
        raise ValueError(f"hit_time_s: expected at least one firmware step ({dt} s), got {hit_time_s} s")
    goal = ScenarioGoal(tuple(map(float, p)), tuple(map(float, v)), float(hit_time_s), params.weights)
    return Scenario("goal", "user goal", (goal,), params=params, paper="user goal")


def random_reachable_goals(robot: Robot, rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """``n`` seeded goals (p (3,) [m], v (3,) [m/s], T [s]) the bat can reach: p on the sphere the bat
    sweeps (pivot + arm length, a uniform direction, at least 1.3 m high so the arm is not folded
    down), v tangent to it (the bat cannot move radially) at 0..5 m/s, T in 0.3..0.8 s."""
    goals: list[tuple[np.ndarray, np.ndarray, float]] = []
    while len(goals) < n:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        p = robot.pivot_m + robot.arm_length_m * d
        if p[2] < 1.3:
            continue
        t = rng.normal(size=3)
        t -= (t @ d) * d
        goals.append((p, t / np.linalg.norm(t) * rng.uniform(0.0, 5.0), rng.uniform(0.3, 0.8)))
    return goals
