"""The in-process multi-rate simulation: plant, 1 ms firmware, 50 ms optimiser.

One loop over integer firmware ticks k (never summed float periods):

    if k is an update tick (k mod 50 = 0) and time is left:
        schedule = optimiser.update(x_k, k)        applies from k + latency
    u_k = firmware_step(latest due schedule, k, x_k)
    x_{k+1} = plant_step(plant, x_k, u_k, τ_dist(k), T_s)

The distributed stack runs exactly these three functions in separate processes.
With zero latency the optimiser's compute time does not exist in simulated
time, as in the paper's Simulink model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .firmware import firmware_step
from .kinematics import f_kin, f_vel
from .optimiser import Goal, Optimiser, OptimiserSettings
from .params import Robot, Timing, Weights
from .plant import Plant, plant_step
from .schedule import GainSchedule, Timings

__all__ = ["Disturbance", "SimResult", "simulate"]


@dataclass(frozen=True)
class Disturbance:
    """A torque step added to u on the plant's motor equation (Section 8.2 c).

    Attributes:
        torque_nm: (3,) [N m].
        start_tick: first tick it acts on (inclusive).
        end_tick: first tick it no longer acts on, or None for "until the end".
    """

    torque_nm: np.ndarray
    start_tick: int
    end_tick: int | None = None

    def at(self, tick: int) -> np.ndarray | None:
        if tick < self.start_tick or (self.end_tick is not None and tick >= self.end_tick):
            return None
        return np.asarray(self.torque_nm, dtype=float)


@dataclass
class SimResult:
    """A finished run. Arrays have time as axis 0.

    Attributes:
        x: plant state at ticks 0 … T, (T + 1, 12).
        u: commanded torque at ticks 0 … T − 1, (T, 3) [N m].
        tau_dist: disturbance torque per tick, (T, 3) [N m].
        update_ticks: ticks at which the optimiser ran.
        timings: one Timings per update.
        schedules_applied: per tick, the id of the schedule the firmware used (0: none).
        goal: the goal.
        dt: firmware period [s].
    """

    x: np.ndarray
    u: np.ndarray
    tau_dist: np.ndarray
    update_ticks: list[int]
    timings: list[Timings]
    schedules_applied: np.ndarray
    goal: Goal
    dt: float
    robot: Robot = field(repr=False)

    @property
    def final_state(self) -> np.ndarray:
        return self.x[self.goal.T_tick]

    @property
    def reached_position(self) -> np.ndarray:
        return f_kin(self.robot, self.final_state[0:3])

    @property
    def reached_velocity(self) -> np.ndarray:
        return f_vel(self.robot, self.final_state[0:3], self.final_state[3:6])

    @property
    def position_error(self) -> float:
        return float(np.linalg.norm(self.reached_position - self.goal.p_m))

    @property
    def velocity_error(self) -> float:
        return float(np.linalg.norm(self.reached_velocity - self.goal.v_mps))

    @property
    def peak_torque(self) -> np.ndarray:
        return np.max(np.abs(self.u), axis=0)


def simulate(
    *,
    robot: Robot,
    plant: Plant,
    timing: Timing,
    p: np.ndarray,
    v: np.ndarray,
    hit_time_s: float,
    weights: Weights | None = None,
    settings: OptimiserSettings | None = None,
    disturbance: Disturbance | None = None,
    latency_ticks: int = 0,
    x0: np.ndarray | None = None,
) -> SimResult:
    """Run one goal from x0 (default: upright at rest) to T and return the trajectory.

    Args:
        robot: the controller's (nominal) model.
        plant: the simulated robot.
        timing: firmware and optimiser periods.
        p, v: goal position (3,) [m] and velocity (3,) [m/s].
        hit_time_s: goal time after the start [s]; rounded to the nearest tick.
        weights: cost weights (default: the paper's).
        settings: Algorithm 1 settings.
        disturbance: torque step on the plant.
        latency_ticks: optimiser delay; a schedule built from x_k applies from k + latency.
        x0: start state, (12,).
    """
    dt = timing.firmware_period_s
    T_tick = int(round(hit_time_s / dt))
    goal = Goal(p_m=p, v_mps=v, T_tick=T_tick, weights=weights or Weights())
    optimiser = Optimiser(robot, timing, settings=settings)
    optimiser.set_goal(goal)
    x = np.zeros(12) if x0 is None else np.asarray(x0, dtype=float).copy()
    xs, us, taus = np.empty((T_tick + 1, 12)), np.empty((T_tick, 3)), np.zeros((T_tick, 3))
    applied = np.zeros(T_tick, dtype=np.int64)
    xs[0] = x
    active: GainSchedule | None = None
    pending: list[GainSchedule] = []
    update_ticks, timings = [], []
    for k in range(T_tick):
        if k % timing.ticks_per_update == 0 and k + latency_ticks < T_tick:
            schedule = optimiser.update(x, k, latency_ticks=latency_ticks)
            pending.append(schedule)
            update_ticks.append(k)
            timings.append(schedule.timings)
        while pending and pending[0].first_tick <= k:
            active = pending.pop(0)
        u, covered = firmware_step(active, k, x)
        applied[k] = active.schedule_id if covered else 0
        tau = disturbance.at(k) if disturbance is not None else None
        if tau is not None:
            taus[k] = tau
        x = plant_step(plant, x, u, tau, dt)
        xs[k + 1], us[k] = x, u
    return SimResult(
        x=xs, u=us, tau_dist=taus, update_ticks=update_ticks, timings=timings,
        schedules_applied=applied, goal=goal, dt=dt, robot=robot,
    )
