"""Algorithm 1: one iteration of task-level optimal control per optimiser update.

Problem (Eq. 11-17, 39): bring the bat to position p with velocity v at the
absolute tick T, i.e. over the N = T − k remaining 1 ms steps minimise

    q_p |f_kin(q_N) − p|² + q_v |f_vel(x_N) − v|² + Σ_n q_vib |q̇_n − θ̇_n|² + r_τ |u_n|²

subject to the flexible-joint dynamics ẋ = f_dyn(x, u) with u held over each step.

Each ``update(x, tick)`` (every 50 ms, from the measured state) does:

1. systemForecast (Eq. 18-19): roll the previous policy u_n = K̄_n x̄_n forward
   from the measured state, giving the linearisation points x*_n, u*_n. By
   default through the nonlinear model (the forecast then says what the
   robot will really do under that policy, as an iLQR forward pass does);
   ``forecast="linear"`` uses the previous discrete linear models, as the
   paper writes it.
2. linearise f_dyn along the forecast (Eq. 20-24) with exact Jacobians, and
   discretise (exact zero-order hold by default, Eq. 36-37; Eq. 38 optional).
3. lineariseFpv: the final cost around x*_N (Eq. 25-29).
4. dplqrAffine (Eq. 39-41) gives the new gain schedule K̄_n.

The first update after a new goal uses the initial guess (Eq. 42-45) instead
of step 1.

With a latency D the schedule applies from k + D. Over ticks k … k + D − 1
the firmware runs what it already has (at each tick the handed-out schedule
that began last; zero torque where none covers it), so every iteration of
the update forecasts from the state those schedules lead to at k + D
(through the nonlinear model, whatever ``forecast`` says: this is a
prediction of the robot, not a linearisation point).

A moving goal. ``set_goal`` with the goal id being planned for and a higher
``revision`` (a tracker's newer p, v, T for the same hit) is a refinement:
the plan is kept, and the next update forecasts from the measured state
with the existing gains, as any update does; only the final cost and the
horizon change. A revision not above the current one is stale (ValueError);
another id is a new goal (initial guess). When T moved, the M gains left
from k + D are re-timed onto the N = T − k − D steps: step n uses gain
⌊n M / N⌋, the whole schedule stretched or compressed, so the steep final
gains still act at the new T and the forecast stays near the old one, where
the linearisation was made. Extending by repeating the last gain instead
(trimming when T came earlier) did no better when T moved by a few ms, and
when it moved by tens of ms it broke 11 of 33 tracker-like runs
(benchmarks/bench_refinement.py --first-T-error-ms 50 --T-step-ms 10): the final
gain, built to null the error at T, held for even 3 steps past it drove the
forecast to NaN.

The disturbance estimate d̂ (below) is a property of the robot, not of the
goal: it is kept across refinements and new goals. ``forget_disturbance``
drops it when the world changed (an impact is no constant torque), and the
next update does not estimate, since its residual contains the change.

Two measures beyond the paper, each switchable (OptimiserSettings):

* ``proximal_weight``: a Levenberg-Marquardt style term ρ |x_n − x*_n|² on
  the deviation from the forecast, added to the running cost. The final cost
  depends on x only through p and v, so along the redundancy it has a null
  space in joint space; without the term, an iteration may move far along it,
  where the linearisation no longer holds. The term keeps each step within
  the region where the linear model is valid; as the iterations converge
  the forecast moves and the term fades (x_n → x*_n).
* ``estimate_disturbance``: an unmodelled constant motor torque d̂ is estimated
  from how far the measured state departs from the forecast made at the
  previous update, through the closed-loop sensitivity of the state to a
  torque (S_{n+1} = (A_n + B_n K_n) S_n + B_n, least squares). d̂ enters the
  model's affine term (f_dyn(x, u + d̂)), so the next policy compensates it.

Pure numerics: no I/O, no bus, no clock but the perf counter that times the parts.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numba import njit

from .checks import check_state
from .costs import linearise_final_cost, torque_cost, vibration_cost
from .dynamics import Model
from .initial_guess import straight_line_forecast
from .linearise import augmented_models
from .lqr import discretise_euler, discretise_zoh, dplqr_affine
from .params import Robot, Timing, Weights
from .plant import Plant, simulate_policy
from .schedule import GainSchedule, Timings

__all__ = ["Goal", "OptimiserSettings", "Plan", "Optimiser", "warm_up"]

InitialGuess = Callable[[Robot, Model, np.ndarray, np.ndarray, np.ndarray, int], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Goal:
    """Be at p with velocity v at absolute time T (Section 1.2).

    Attributes:
        p_m: desired bat position, (3,) [m].
        v_mps: desired bat velocity, (3,) [m/s].
        T_tick: absolute firmware tick at which p and v are due.
        weights: cost weights.
        goal_id: id, so that schedules can name the goal they serve.
        revision: refinement count of this goal id (a tracker's newer prediction of the same hit), >= 0.
    """

    p_m: np.ndarray
    v_mps: np.ndarray
    T_tick: int
    weights: Weights = field(default_factory=Weights)
    goal_id: int = 0
    revision: int = 0

    def __post_init__(self) -> None:
        for name in ("p_m", "v_mps"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise ValueError(f"Goal.{name}: expected 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        for name in ("T_tick", "revision"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"Goal.{name}: expected an integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.revision < 0:
            raise ValueError(f"Goal.revision: expected an integer >= 0, got {self.revision}")


@dataclass(frozen=True)
class OptimiserSettings:
    """How Algorithm 1 is carried out.

    Attributes:
        discretisation: "zoh" (exact zero-order hold, default) or "euler" (Eq. 38).
        forecast: "nonlinear" (roll the policy through f_dyn) or "linear" (Eq. 18-19 with the previous models).
        rollout_substeps: RK4 substeps per 1 ms in the nonlinear forecast, the linearisation points x*_n.
        prediction_substeps: RK4 substeps per 1 ms where the update predicts the robot's state: the state at
            k + D the schedules handed out lead to, and the prediction d̂ is estimated against.
        iterations_per_update: Algorithm 1 iterations from the same measured state (the paper: 1).
        proximal_weight: ρ of the proximal term on x − x* (0 disables it) [per state unit²].
        estimate_disturbance: estimate and compensate a constant unmodelled motor torque.
        disturbance_limit_nm: the estimate is clipped to ± this per axis [N m].
        running_cost_scale: "per_step" (Eq. 39 as written) or "integral" (running costs times T_s).
    """

    discretisation: Literal["zoh", "euler"] = "zoh"
    forecast: Literal["nonlinear", "linear"] = "nonlinear"
    # One RK4 step per 1 ms puts x*_n within 1e-6 rad of the model's exact motion, where the linearisation
    # error and the plant's own departure from the nominal model (mrad) dwarf it; the predictions are
    # compared with measured states, so they integrate finer (docs/model-and-verification.md, the nonlinear forecast).
    rollout_substeps: int = 1
    prediction_substeps: int = 2
    iterations_per_update: int = 1
    proximal_weight: float = 1.0
    estimate_disturbance: bool = True
    disturbance_limit_nm: float = 50.0
    running_cost_scale: Literal["per_step", "integral"] = "per_step"

    def __post_init__(self) -> None:
        if self.discretisation not in ("zoh", "euler"):
            raise ValueError(f"discretisation: expected 'zoh' or 'euler', got {self.discretisation!r}")
        if self.forecast not in ("nonlinear", "linear"):
            raise ValueError(f"forecast: expected 'nonlinear' or 'linear', got {self.forecast!r}")
        if self.running_cost_scale not in ("per_step", "integral"):
            raise ValueError(f"running_cost_scale: expected 'per_step' or 'integral', got {self.running_cost_scale!r}")
        counts = ("iterations_per_update", "rollout_substeps", "prediction_substeps")
        if any(int(getattr(self, name)) < 1 for name in counts):
            raise ValueError(f"{', '.join(counts)}: expected >= 1, got "
                             f"{', '.join(str(getattr(self, name)) for name in counts)}")
        if not (np.isfinite(self.proximal_weight) and self.proximal_weight >= 0.0):
            raise ValueError(f"proximal_weight: expected a finite number >= 0, got {self.proximal_weight!r}")


@dataclass(frozen=True)
class Plan:
    """What one update produced, over ticks first_tick … first_tick + N.

    Attributes:
        first_tick: absolute tick of index 0.
        x_star: forecast x*_n, (N + 1, 12).
        u_star: forecast inputs u*_n, (N, 3) [N m].
        A_d: discrete affine models Ā_n, (N, 13, 13).
        B_d: discrete input matrices B̄_n, (N, 13, 3).
        gains: K̄_n, (N, 3, 13).
        cost_to_go: P̄_0 of the DP, (13, 13); x̄_0ᵀ P̄_0 x̄_0 is the linearised optimal cost.
        disturbance: the torque estimate d̂ the models include, (3,) [N m].
    """

    first_tick: int
    x_star: np.ndarray
    u_star: np.ndarray
    A_d: np.ndarray
    B_d: np.ndarray
    gains: np.ndarray
    cost_to_go: np.ndarray
    disturbance: np.ndarray

    @property
    def N(self) -> int:
        return int(self.gains.shape[0])

    @property
    def end_tick(self) -> int:
        """First tick past the plan."""
        return self.first_tick + self.N


@njit(cache=True)
def _linear_forecast(A_d, B_d, gains, x0, xs, us):
    """x̄_{n+1} = Ā_n x̄_n + B̄_n K̄_n x̄_n (Eq. 18-19) from x0, filling xs (M+1, 12), us (M, 3)."""
    xbar = np.empty(13)
    xbar[:12] = x0
    xbar[12] = 1.0
    xs[0, :] = x0
    for n in range(gains.shape[0]):
        u = gains[n] @ xbar
        us[n, :] = u
        xbar = A_d[n] @ xbar + B_d[n] @ u
        xbar[12] = 1.0
        xs[n + 1, :] = xbar[:12]


@njit(cache=True)
def _torque_sensitivity(A_d, B_d, gains):
    """∂x_M/∂d for a constant extra torque d over M closed-loop steps, (12, 3)."""
    S = np.zeros((13, 3))
    for n in range(gains.shape[0]):
        closed = A_d[n] + B_d[n] @ gains[n]
        S = closed @ S + B_d[n]
    return S[:12]


@njit(cache=True)
def _proximal_terms(rho, x_star, q):
    """The linear terms q_n (N, 13) of ρ |x − x*_n|² in augmented form, x_star (N, 12).

    ρ |x − x*_n|² = x̄ᵀ [[ρI, 0], [0, 0]] x̄ + 2 q_nᵀ x̄ with q_n = (−ρ x*_n, ρ |x*_n|² / 2): the ρI block is
    the same at every step and goes into the constant Q̄; dplqr_affine adds q_n e₁₃ᵀ + e₁₃ q_nᵀ.
    """
    for n in range(q.shape[0]):
        sq = 0.0
        for i in range(12):
            q[n, i] = -rho * x_star[n, i]
            sq += x_star[n, i] * x_star[n, i]
        q[n, 12] = 0.5 * (rho * sq)


class Optimiser:
    """Algorithm 1 for one robot: set a goal, then call ``update`` every optimiser period.

    Args:
        robot: the controller's model of the robot (always the nominal one).
        timing: firmware and optimiser periods.
        settings: how Algorithm 1 is carried out.
        initial_guess: the first forecast for a new goal, called as
            ``initial_guess(robot, model, x, p, v, N) -> (x* (N + 1, 12), u* (N, 3))``.
    """

    def __init__(
        self,
        robot: Robot,
        timing: Timing,
        *,
        settings: OptimiserSettings | None = None,
        initial_guess: InitialGuess = straight_line_forecast,
    ) -> None:
        self.robot = robot
        self.timing = timing
        self.settings = settings or OptimiserSettings()
        self.model = Model.from_robot(robot)
        self.initial_guess = initial_guess
        # Forecast and predictions integrate the nominal, frictionless model.
        self._forecast_plant = Plant(model=self.model, friction=None, substeps=self.settings.rollout_substeps)
        self._prediction_plant = Plant(model=self.model, friction=None, substeps=self.settings.prediction_substeps)
        self.goal: Goal | None = None
        self.plan: Plan | None = None  # the current goal's latest plan, which the next update warm-starts from
        self._handed_out: list[Plan] = []  # plans the firmware may still run, by first tick
        self._latest_tick = 0  # the latest tick planned from
        self._disturbance = np.zeros(3)
        self._residual_spans_change = False
        self._schedule_id = 0

    # ------------------------------------------------------------------ goals
    def set_goal(self, goal: Goal) -> None:
        """Set the goal the next updates plan for.

        The same goal id with a higher revision is a refinement: the plan is
        kept and the next update warm-starts from it. Another id is a new goal:
        the next update starts from the initial guess.

        Raises:
            ValueError: ``goal`` is not a Goal, or it is a revision of the current
                goal that is not newer than the one set (stale).
        """
        if not isinstance(goal, Goal):
            raise ValueError(f"set_goal: expected a Goal, got {type(goal).__name__}")
        current = self.goal
        if current is not None and goal.goal_id == current.goal_id:
            if goal.revision <= current.revision:
                raise ValueError(
                    f"set_goal: goal {goal.goal_id} revision {goal.revision} is stale: "
                    f"expected a revision above {current.revision}, the one set"
                )
        else:
            self.plan = None
        self.goal = goal

    # ------------------------------------------------------------ disturbance
    @property
    def disturbance(self) -> np.ndarray:
        """d̂, the constant unmodelled motor torque the next update starts from, (3,) [N m]."""
        return self._disturbance.copy()

    def forget_disturbance(self) -> None:
        """Reset d̂ to zero when the world changed (e.g. after an impact, which is not a constant torque).

        The next update does not estimate: the measured state it would compare
        with the forecast has the change in it.
        """
        self._disturbance = np.zeros(3)
        self._residual_spans_change = True

    # ----------------------------------------------------------------- update
    def update(
        self, x_measured: np.ndarray, tick: int, *, latency_ticks: int = 0, measured: bool = True
    ) -> GainSchedule:
        """One Algorithm 1 update from the state measured at ``tick``.

        Args:
            x_measured: measured state x(0), (12,).
            tick: absolute firmware tick of the measurement.
            latency_ticks: the schedule applies from tick + latency_ticks (a delayed
                optimiser plans from the state the schedules it handed out lead to there).
            measured: False when x is a forecast (a hand-over's state at the previous goal's T):
                it holds nothing to estimate d̂ from, which is then kept.

        Returns:
            the gain schedule for ticks tick + latency_ticks … T − 1.
        """
        t_start = time.perf_counter()
        x = check_state(x_measured, "x_measured")
        if self.goal is None:
            raise ValueError("update: no goal set; call set_goal(Goal(...)) first")
        if latency_ticks < 0:
            raise ValueError(f"latency_ticks: expected >= 0, got {latency_ticks}")
        tick = int(tick)
        first_tick = tick + int(latency_ticks)
        N = self.goal.T_tick - first_tick
        if N < 1:
            raise ValueError(
                f"goal time: expected T after the first planned tick {first_tick} by at least one step "
                f"({self.timing.firmware_period_s * 1e3:g} ms), got T at tick {self.goal.T_tick}"
            )
        parts = dict(forecast_ms=0.0, linearise_ms=0.0, discretise_ms=0.0, dp_ms=0.0)
        disturbance = self._estimate_disturbance(x, tick) if measured else self._disturbance
        t0 = time.perf_counter()
        x_first = self._state_at(first_tick, x, tick, disturbance)
        parts["forecast_ms"] += (time.perf_counter() - t0) * 1e3
        for _ in range(self.settings.iterations_per_update):
            t0 = time.perf_counter()
            x_star, u_star = self._forecast(x_first, first_tick, N, disturbance)
            parts["forecast_ms"] += (time.perf_counter() - t0) * 1e3
            self.plan = self._solve(first_tick, x_star, u_star, disturbance, parts)
        self._disturbance = disturbance
        self._hand_out(self.plan, tick)
        self._schedule_id += 1
        timings = Timings(**parts, total_ms=(time.perf_counter() - t_start) * 1e3)
        return GainSchedule(
            schedule_id=self._schedule_id,
            first_tick=first_tick,
            gains=self.plan.gains,
            forecast=self.plan.x_star,
            goal_id=self.goal.goal_id,
            timings=timings,
        )

    # ------------------------------------------------------------ the parts
    def _state_at(self, first_tick: int, x: np.ndarray, tick: int, disturbance: np.ndarray) -> np.ndarray:
        """The state at first_tick that the schedules handed out lead to from x at tick, (12,).

        Over ticks tick … first_tick − 1 (the latency) the firmware runs what it
        already has, whatever this update computes; every iteration starts there.
        """
        if first_tick == tick:
            return x
        gains = self._running_gains(tick, first_tick)
        xs, _ = simulate_policy(self._prediction_plant, x, gains, disturbance, self.timing.firmware_period_s)
        return xs[-1]

    def _running_gains(self, start: int, end: int) -> np.ndarray:
        """K̄ the firmware applies at ticks start … end − 1, (end − start, 3, 13).

        As the firmware does: at each tick the handed-out plan that began last
        (none covering the tick: zero gains, the safe zero torque).
        """
        gains = np.zeros((end - start, 3, 13))
        plans = self._handed_out
        for i, plan in enumerate(plans):
            until = plans[i + 1].first_tick if i + 1 < len(plans) else end
            lo, hi = max(start, plan.first_tick), min(end, until, plan.end_tick)
            if lo < hi:
                gains[lo - start : hi - start] = plan.gains[lo - plan.first_tick : hi - plan.first_tick]
        return gains

    def _hand_out(self, plan: Plan, tick: int) -> None:
        """Note that the firmware runs ``plan`` from its first tick on (until a later-beginning one)."""
        plans = sorted([p for p in self._handed_out if p.first_tick != plan.first_tick] + [plan],
                       key=lambda p: p.first_tick)  # the newer wins a tie, as in the firmware
        self._latest_tick = max(self._latest_tick, tick)
        # No update measures a state more than two periods before the latest tick planned from (a hand-over
        # plans from its goal's T, less than one period plus the latency ahead of the next update):
        # drop the plans superseded before then.
        oldest = self._latest_tick - 2 * self.timing.ticks_per_update
        while len(plans) > 1 and plans[1].first_tick <= oldest:
            plans.pop(0)
        self._handed_out = plans

    def _forecast(self, x_first: np.ndarray, first_tick: int, N: int, disturbance: np.ndarray):
        """systemForecast (Eq. 18-19) of the current plan, or the initial guess (Eq. 42-45) for a new goal.

        A refinement may have moved T: the plan's remaining gains are re-timed
        onto the new horizon (``_retimed``).

        Returns (x* (N + 1, 12), u* (N, 3)) for ticks first_tick … T.
        """
        plan, goal = self.plan, self.goal
        if plan is None or not (plan.first_tick <= first_tick < plan.end_tick):
            return self.initial_guess(self.robot, self.model, x_first, goal.p_m, goal.v_mps, N)
        j = first_tick - plan.first_tick
        if plan.N - j == N:  # T did not move: the remaining gains as they are (a view, not a copy)
            steps = slice(j, j + N)
        else:
            steps = j + _retimed(plan.N - j, N)
        gains = plan.gains[steps]
        if self.settings.forecast == "linear":
            xs, us = np.empty((N + 1, 12)), np.empty((N, 3))
            _linear_forecast(plan.A_d[steps], plan.B_d[steps], gains, x_first, xs, us)
            return xs, us
        return simulate_policy(self._forecast_plant, x_first, gains, disturbance, self.timing.firmware_period_s)

    def _solve(self, first_tick: int, x_star: np.ndarray, u_star: np.ndarray, disturbance: np.ndarray, parts) -> Plan:
        """Linearise along the forecast, discretise, linearise the final cost, run the DP."""
        dt = self.timing.firmware_period_s
        t0 = time.perf_counter()
        # Eq. 20-24: the model is f_dyn(x, u + d̂); d̂ only shifts the affine term.
        A_bar, B_bar = augmented_models(self.model, x_star[:-1], u_star, disturbance=disturbance)
        t1 = time.perf_counter()
        # A_bar, B_bar, A_d, B_d and Q come from compiled kernels on the forecast, which augmented_models
        # checked: no finiteness pass over each (N, 13, 13) array. An overflow still fails (the ZOH's
        # norm bound, H_k of the DP, or the schedule's finite gains).
        discretise = discretise_zoh if self.settings.discretisation == "zoh" else discretise_euler
        A_d, B_d = discretise(A_bar, B_bar, dt, check_finite=False, overwrite_input=True)
        t2 = time.perf_counter()
        goal = self.goal
        Q_f = linearise_final_cost(self.robot, x_star[-1], goal.p_m, goal.v_mps, goal.weights)  # Eq. 28
        Q, q, R = self.running_costs(x_star[:-1], goal.weights)
        K, P = dplqr_affine(A_d, B_d, Q, R, Q_f, q=q, check_finite=False, all_cost_to_go=False)  # Eq. 40-41
        t3 = time.perf_counter()
        parts["linearise_ms"] += (t1 - t0) * 1e3
        parts["discretise_ms"] += (t2 - t1) * 1e3
        parts["dp_ms"] += (t3 - t2) * 1e3
        return Plan(first_tick, x_star, u_star, A_d, B_d, K, P[0], disturbance)

    def running_costs(self, x_star: np.ndarray, weights: Weights) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The running cost of the LQ problem along a forecast x_star (N, 12): vibration (Eq. 32), the proximal
        term and the torque cost (Eq. 34).

        Returns:
            Q: (13, 13) the same at every step: Q_vib plus ρI on the x block.
            q: (N, 13) per-step linear terms of the proximal term (all zero when ρ = 0): the state cost of
                step n is Q + q_n e₁₃ᵀ + e₁₃ q_nᵀ (as dplqr_affine takes it).
            R: (3, 3).
        """
        scale = self.timing.firmware_period_s if self.settings.running_cost_scale == "integral" else 1.0
        rho = float(self.settings.proximal_weight)
        Q, R = _constant_running_costs(weights, scale, rho)
        q = np.empty((x_star.shape[0], 13))
        _proximal_terms(rho, np.ascontiguousarray(x_star), q)
        return Q.copy(), q, R.copy()  # writable, as numba's kernels are compiled for

    def _estimate_disturbance(self, x: np.ndarray, tick: int) -> np.ndarray:
        """d̂ after comparing the measured state with what the applied policy predicts for this tick.

        The prediction rolls the schedule the firmware ran last (the handed-out
        plan that began last before this tick, from its first state) through
        the nominal model with the d̂ it was built with; the residual is then
        due to what the model lacks, and the closed-loop sensitivity S maps a
        constant torque error onto it.
        """
        if self._residual_spans_change:
            self._residual_spans_change = False
            return self._disturbance
        before = [p for p in self._handed_out if p.first_tick < tick]
        plan = before[-1] if before else None
        if plan is None or not self.settings.estimate_disturbance or tick - plan.first_tick > plan.N:
            return self._disturbance
        j = tick - plan.first_tick
        dt = self.timing.firmware_period_s
        predicted, _ = simulate_policy(self._prediction_plant, plan.x_star[0], plan.gains[:j], plan.disturbance, dt)
        S = _torque_sensitivity(plan.A_d[:j], plan.B_d[:j], plan.gains[:j])
        residual = x - predicted[-1]
        # Positions weighted by 1/interval so that they count like the velocities they integrate.
        w = np.concatenate([np.full(3, 1.0 / (j * dt)), np.ones(3)] * 2)
        delta, *_ = np.linalg.lstsq(w[:, None] * S, w * residual, rcond=None)
        estimate = plan.disturbance + delta
        if not np.all(np.isfinite(estimate)):
            return self._disturbance
        # A constant unmodelled torque beyond what the motors could produce is not a disturbance
        # but a broken prediction (e.g. a schedule applied late): do not let it drive the plan.
        limit = self.settings.disturbance_limit_nm
        return np.clip(estimate, -limit, limit)


@functools.lru_cache(maxsize=16)
def _constant_running_costs(weights: Weights, scale: float, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """Q̄ = Q_vib + ρI on the x block (13, 13) and R (3, 3) of one goal's weights, read-only (callers copy).

    Cached: they are the same at every update of a goal, and building them (a dozen small numpy calls)
    was a tenth of an update's Python.
    """
    Q = vibration_cost(weights, scale=scale)
    Q[np.arange(12), np.arange(12)] += rho
    R = torque_cost(weights, scale=scale)
    for a in (Q, R):
        a.setflags(write=False)
    return Q, R


def _retimed(M: int, N: int) -> np.ndarray:
    """Which of the M remaining plan steps serves each of the N steps to the goal time, (N,) int.

    Proportional re-timing, step n ↦ ⌊n M / N⌋: the identity when T did not
    move, else the whole remaining schedule stretched or compressed onto the
    new horizon, so the final gains still act at the end (see the module docstring).
    """
    return (np.arange(N) * M) // N


def warm_up(robot: Robot, timing: Timing, settings: OptimiserSettings | None = None) -> None:
    """Run two tiny updates and one long one so that nothing is loaded or mapped for the first time later.

    numba compiles (or loads from its cache) on first call; a node or an
    experiment calls this once at start so that its first real update is not
    charged hundreds of milliseconds of compilation. The long update (500
    ticks, the longest horizon the benchmarks plan) makes the allocator map
    the memory a real update needs: without it the first real update at
    N = 300 took 7.0 ms instead of 4.6 (benchmarks/bench_optimiser.py machine).
    """
    optimiser = Optimiser(robot, timing, settings=settings)
    optimiser.set_goal(Goal(p_m=np.array([0.0, 0.3, 1.85]), v_mps=np.array([0.5, 0.0, 0.0]), T_tick=20, goal_id=1))
    optimiser.update(np.zeros(12), 0)
    optimiser.update(np.zeros(12), 5)
    optimiser.set_goal(Goal(p_m=np.array([0.0, 0.3, 1.85]), v_mps=np.array([0.5, 0.0, 0.0]), T_tick=WARM_UP_HORIZON,
                            goal_id=2))
    optimiser.update(np.zeros(12), 0)


WARM_UP_HORIZON = 500
