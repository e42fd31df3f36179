"""The paper's experiments (Section 8) as in-process runs, summarised in SI units like its Table 3.

Every experiment starts upright at rest and runs the in-process multi-rate
loop (``tloc_core.sim``) up to exactly t = T. A Monte Carlo experiment's
plants deviate from the nominal robot (``monte_carlo_plants``); running them
in parallel and the command line are ``nodes.experiments``'.

Pure numerics.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .optimiser import OptimiserSettings
from .params import Experiment, Parameters, Robot
from .plant import Plant, perturbed_robot
from .sim import Disturbance, SimResult, simulate

__all__ = ["EXPERIMENT_ORDER", "run_single", "run_goal", "monte_carlo_plants", "monte_carlo_summary"]

EXPERIMENT_ORDER = ("elasticity", "a", "b", "c", "friction", "montecarlo-BK", "montecarlo-BKD")


def _disturbance(exp: Experiment, dt: float) -> Disturbance | None:
    if not np.any(exp.disturbance_nm):
        return None
    return Disturbance(torque_nm=exp.disturbance_nm, start_tick=int(round(exp.disturbance_start_s / dt)))


def _simulate(
    params: Parameters, exp: Experiment, plant_robot: Robot, settings: OptimiserSettings, latency_ticks: int
) -> SimResult:
    plant = Plant.from_robot(plant_robot, friction=params.friction if exp.friction else None)
    return simulate(
        robot=params.robot,
        plant=plant,
        timing=params.timing,
        p=exp.p_m,
        v=exp.v_mps,
        hit_time_s=exp.hit_time_s,
        weights=exp.weights,
        settings=settings,
        disturbance=_disturbance(exp, params.timing.firmware_period_s),
        latency_ticks=latency_ticks,
    )


def _summary(exp: Experiment, result: SimResult) -> dict[str, Any]:
    total = np.array([t.total_ms for t in result.timings])
    return {
        "paper": exp.paper,
        "hit_time_s": exp.hit_time_s,
        "desired_position_m": exp.p_m.tolist(),
        "desired_velocity_mps": exp.v_mps.tolist(),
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


def monte_carlo_plants(params: Parameters, exp: Experiment) -> list[Robot]:
    """The experiment's plants: B and K per axis uniform in ±spread, D uniform in [0, fraction·K] (seeded)."""
    rng = np.random.default_rng(exp.seed)
    robot = params.robot
    plants = []
    for _ in range(exp.runs):
        s = exp.inertia_stiffness_spread
        B_scale = rng.uniform(1.0 - s, 1.0 + s, 3)
        K_scale = rng.uniform(1.0 - s, 1.0 + s, 3)
        K = robot.stiffness_nm_per_rad * K_scale
        D = rng.uniform(0.0, 1.0, 3) * exp.damping_max_fraction_of_stiffness * K
        plants.append(perturbed_robot(robot, B_scale=B_scale, K_scale=K_scale, D=D))
    return plants



def run_single(
    params: Parameters,
    name: str,
    *,
    plant_robot: Robot | None = None,
    settings: OptimiserSettings | None = None,
    latency_ticks: int = 0,
) -> dict[str, Any]:
    """One run of a named experiment on ``plant_robot`` (default: the nominal robot); its JSON summary."""
    exp = params.experiment(name)
    result = _simulate(params, exp, plant_robot or params.robot, settings or OptimiserSettings(), latency_ticks)
    return _summary(exp, result)


def monte_carlo_summary(nominal: dict[str, Any], exp: Experiment, runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The nominal run's summary with the distribution of the Monte Carlo ``runs`` (summaries of run_single)."""
    pos = np.array([r["position_error_m"] for r in runs])
    vel = np.array([r["velocity_error_mps"] for r in runs])
    return {
        **nominal,
        "runs": exp.runs,
        "seed": exp.seed,
        "position_errors_m": pos.tolist(),
        "velocity_errors_mps": vel.tolist(),
        "position_error_median_m": float(np.median(pos)),
        "position_error_max_m": float(np.max(pos)),
        "velocity_error_median_mps": float(np.median(vel)),
        "velocity_error_max_mps": float(np.max(vel)),
        "peak_torque_max_nm": np.max([r["peak_torque_nm"] for r in runs], axis=0).tolist(),
    }


def run_goal(
    params: Parameters,
    *,
    p: Sequence[float],
    v: Sequence[float],
    hit_time_s: float,
    settings: OptimiserSettings | None = None,
    latency_ticks: int = 0,
) -> dict[str, Any]:
    """An arbitrary goal from upright at rest on the nominal plant."""
    exp = Experiment(name="goal", p_m=np.asarray(p), v_mps=np.asarray(v), hit_time_s=hit_time_s, weights=params.weights, paper="user goal")
    dt = params.timing.firmware_period_s
    if round(hit_time_s / dt) < 1:
        raise ValueError(f"--T: expected at least one firmware step ({dt} s), got {hit_time_s} s")
    return _summary(exp, _simulate(params, exp, params.robot, settings or OptimiserSettings(), latency_ticks))
