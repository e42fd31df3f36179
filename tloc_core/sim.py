"""The in-process multi-rate simulation: plant, 1 ms firmware, 50 ms optimiser.

One loop over integer firmware ticks k (never summed float periods):

    if k is an update tick (k mod 50 = 0) and time is left:
        schedule = optimiser.update(x_k, k)        applies from k + latency
    u_k = firmware_step(latest due schedule, k, x_k)
    x_{k+1} = plant_step(plant, x_k, u_k, τ_dist(k), T_s)

The distributed stack runs exactly these three functions in separate processes.
With zero latency the optimiser's compute time does not exist in simulated
time, as in the paper's Simulink model.

Goal events (tick, Goal), e.g. a tracker's refinements, are set on the
optimiser at their update tick, just before its update there: the same goal
id with a higher revision refines the goal (the update warm-starts), another
id is a new goal (initial guess). The run lasts until the T of the goal in
force at the end, the last event's goal.
"""

from __future__ import annotations

from collections.abc import Sequence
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
        goal: the goal in force at the end (its T ends the run).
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
    goal_events: Sequence[tuple[int, Goal]] = (),
) -> SimResult:
    """Run a goal from x0 (default: upright at rest) to T and return the trajectory.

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
        goal_events: (tick, Goal) pairs, ticks increasing update ticks: each goal is set on the
            optimiser before the update at its tick. The goal (p, v, hit_time_s) has id 0 and revision 0;
            an event at tick 0 refines or replaces it before the first update.
    """
    dt = timing.firmware_period_s
    goal = Goal(p_m=p, v_mps=v, T_tick=int(round(hit_time_s / dt)), weights=weights or Weights())
    events = _checked_events(goal_events, timing.ticks_per_update, latency_ticks)
    T_tick = events[-1][1].T_tick if events else goal.T_tick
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
        if events and events[0][0] == k:
            optimiser.set_goal(events.pop(0)[1])
        if k % timing.ticks_per_update == 0 and k + latency_ticks < optimiser.goal.T_tick:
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
        schedules_applied=applied, goal=optimiser.goal, dt=dt, robot=robot,
    )


def _checked_events(
    goal_events: Sequence[tuple[int, Goal]], ticks_per_update: int, latency_ticks: int
) -> list[tuple[int, Goal]]:
    """The events as a list, or a ValueError naming the first that is not (update tick, Goal) in tick order
    with T after the first tick its update plans for."""
    events, previous = [], -1
    for i, event in enumerate(goal_events):
        tick, goal = event if isinstance(event, tuple) and len(event) == 2 else (None, event)
        if isinstance(tick, bool) or not isinstance(tick, (int, np.integer)) or not isinstance(goal, Goal):
            raise ValueError(f"goal_events[{i}]: expected a pair (tick, Goal), got {event!r}")
        if tick <= previous or tick % ticks_per_update != 0:
            raise ValueError(
                f"goal_events[{i}]: expected an update tick (a multiple of {ticks_per_update}) after {previous}, got {tick}"
            )
        if goal.T_tick <= tick + latency_ticks:
            raise ValueError(
                f"goal_events[{i}]: expected T after the first tick planned at tick {tick} ({tick + latency_ticks}), "
                f"got T at tick {goal.T_tick}"
            )
        events.append((int(tick), goal))
        previous = int(tick)
    return events
