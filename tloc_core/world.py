"""The physical world on the plant side: the robot and one ball, stepped together over each firmware step.

Problem. Over one step [t, t + Δt) with u and τ_dist held (the firmware holds u):

    robot   x(t + Δt) = plant_step(x(t), u, τ_dist, Δt)     RK4 with substeps, friction, disturbance (plant.py)
    ball    s(t + Δt) = flight_step(s(t), Δt)                drag-ballistic RK4 (ball.py)

with two events inside the step, both located in continuous time, not at the tick:

    contact  the first τ ∈ [0, Δt] with gap(τ) = ‖b(τ) − p(q(τ))‖ − (r_b + r_bat) = 0
             (b the ball centre, p = f_kin(q) the bat point). If the ball approaches, the impact law
             (impact.py) changes ḃ and q̇ there, and robot and ball are integrated over the rest [τ, Δt).
    landing  the first τ with z_b(τ) = ground + r_b: the ball then lies still on the ground.

Trial states. x(τ) = plant_step(x(t), u, τ_dist, τ) and s(τ) = flight_step(s(t), τ), both from the
step's start, so gap(τ) is a smooth function of τ and the contact is a root of it.

Finding the contact (cheap unless a contact is possible):

1. Screen with the end states: the relative position d(τ) = b − p leaves its chord
   d(0) + (d(Δt) − d(0)) τ/Δt by at most A Δt²/8, A a bound on ‖b̈ − p̈‖. With A = 1e4 m/s² (the bat
   point reaches ~100 m/s² in the paper's experiments, the ball ~20 m/s² at throwing speeds) the ball cannot
   touch the bat in this step when the chord passes farther than A Δt²/8 = 1.25 mm (Δt = 1 ms) from
   the bat sphere: one compiled call, no extra integration.
2. gap(0) ≤ 0: contact at τ = 0. (A throw cannot start inside the bat, so this only follows a
   tangential touch that gave no impulse: if the bat then pushes into the ball, the impact comes
   at the next step's start.)
3. gap(Δt) ≤ 0: the root of gap on (0, Δt].
4. Both ends apart, the gap falling at the start and rising at the end (ġ = (ḃ − ṗ)·n): the ball
   may graze the bat inside the step. The minimum of the cubic Hermite interpolant of gap (values
   and rates at both ends; error ~Δt⁴ |g⁗|/384, a few nm for a 10 m/s ball) locates it; if the
   true gap there is ≤ 0 the contact is the root on (0, τ_min]. Otherwise the gap is convex over
   the step (nearly straight relative motion), its minimum at an end, and there is no contact.

Roots (contact and landing) by the Illinois method (regula falsi keeping a bracket, halving the
stale end): stopped when the bracket is at most 1e-12 s wide or |gap| ≤ 1e-14 m (some 30 times the
rounding of the gap), so the event time is within 1e-12 s, or 1e-14 m / |ġ|, of the root of the
integrated trajectories; it takes 1–8 trial integrations.

The landing test at the step's end is exact: a falling ball falls on (drag slows it towards the
terminal velocity, never upwards), so z_b crosses the landing height at most once per step.

One impact per ball: after its impact the ball's phase is HIT and no contact is looked for again;
a new throw needs a new ball id. A landed ball lies still and is out of play.

Without a ball in flight, and in every step without an impact, the robot's state is exactly
plant_step(x, u, τ_dist, Δt) (the same call), so runs without a ball are unchanged bit for bit.

Pure numerics.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import TypeVar

import numpy as np
from numba import njit

from .ball import Ball, Contact, check_ball_state, flight_step
from .checks import check_state
from .impact import Impact, apply_impact
from .params import Robot
from .plant import Plant, _bat_kernel, plant_step

__all__ = ["BallPhase", "World", "WorldState", "world_step", "throw_ball", "contact_gap_m",
           "MAX_RELATIVE_ACCELERATION_MPS2", "EVENT_TOLERANCE_S", "EVENT_TOLERANCE_M"]

MAX_RELATIVE_ACCELERATION_MPS2 = 1e4
"""A, the bound on ‖b̈ − p̈‖ behind the contact screen (about 100 × what the bat point reaches)."""

EVENT_TOLERANCE_S = 1e-12
"""Width of the final bracket of an event time [s]."""

EVENT_TOLERANCE_M = 1e-14
"""|gap| or |z_b − (ground + r_b)| at which an event time is accepted at once [m]."""

_MAX_ROOT_ITERATIONS = 100  # Illinois converges superlinearly (1–8 are used); this only bounds the loop


class BallPhase(StrEnum):
    """Where the world's ball is in its life."""

    NONE = "none"        # no ball
    FLYING = "flying"    # thrown, not yet hit: contact with the bat is looked for
    HIT = "hit"          # hit once, flying on: no further contact
    LANDED = "landed"    # lies still on the ground (hit or not)


@dataclass(frozen=True)
class World:
    """What the world is made of (constant over a run).

    Attributes:
        robot: the robot's kinematics: the bat point p(q) and its Jacobian (the plant's robot).
        plant: the simulated robot; its model's M(q) takes the impulse.
        ball: the ball and the ground.
        contact: the bat sphere and the restitution.
    """

    robot: Robot
    plant: Plant
    ball: Ball
    contact: Contact

    @property
    def reach_m(self) -> float:
        """r_b + r_bat: the distance of the ball centre from the bat point at contact [m]."""
        return self.ball.radius_m + self.contact.bat_radius_m


@dataclass(frozen=True)
class WorldState:
    """The world at one tick. Arrays are owned by the state: do not modify them.

    Attributes:
        x: robot state (q, q̇, θ, θ̇), (12,) [rad, rad/s].
        ball_state: the ball (b, ḃ), (6,) [m, m/s], or None without a ball.
        ball_id: id of the current ball (0: none thrown yet).
        phase: the ball's phase.
        impact: the current ball's impact, or None if it has not been hit.
        contact_time_s: when that impact happened [s], or None.
        landed_time_s: when the current ball reached the ground [s], or None.
    """

    x: np.ndarray
    ball_state: np.ndarray | None = None
    ball_id: int = 0
    phase: BallPhase = BallPhase.NONE
    impact: Impact | None = None
    contact_time_s: float | None = None
    landed_time_s: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.phase, BallPhase):
            raise ValueError(f"WorldState.phase: expected a BallPhase, got {self.phase!r}")
        if (self.ball_state is None) != (self.phase is BallPhase.NONE):
            raise ValueError(f"WorldState.ball_state: expected a ball state exactly when the phase is not 'none', "
                             f"got phase {self.phase.value!r} with ball_state {self.ball_state!r}")


# ------------------------------------------------------------------ geometry

@njit(cache=True)
def _gap_kernel(x, s, pivot, offset, reach):
    """(gap [m], ġ [m/s], d = b − p) for robot state x (12,) and ball state s (6,)."""
    pv = np.empty(6)
    _bat_kernel(x, pivot, offset, pv)
    d0, d1, d2 = s[0] - pv[0], s[1] - pv[1], s[2] - pv[2]
    distance = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    rate = ((s[3] - pv[3]) * d0 + (s[4] - pv[4]) * d1 + (s[5] - pv[5]) * d2) / distance
    return distance - reach, rate, (d0, d1, d2)


@njit(cache=True)
def _screen_kernel(x0, s0, x1, s1, pivot, offset, reach):
    """Gap and rate at both ends of a step, and the gap of the chord of d = b − p at its closest [m]."""
    g0, r0, a = _gap_kernel(x0, s0, pivot, offset, reach)
    g1, r1, b = _gap_kernel(x1, s1, pivot, offset, reach)
    w = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
    ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    sigma = 0.0 if ww == 0.0 else min(1.0, max(0.0, -(a[0] * w[0] + a[1] * w[1] + a[2] * w[2]) / ww))
    c = (a[0] + sigma * w[0], a[1] + sigma * w[1], a[2] + sigma * w[2])
    return g0, r0, g1, r1, math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]) - reach


def _gap(world: World, x: np.ndarray, s: np.ndarray) -> tuple[float, float]:
    g, rate, _ = _gap_kernel(x, s, world.robot.pivot_m, world.robot.bat_offset_m, world.reach_m)
    return g, rate


def contact_gap_m(world: World, x: np.ndarray, s: np.ndarray) -> float:
    """‖b − p(q)‖ − (r_b + r_bat) [m] for a robot state x (12,) and a ball state s (6,): < 0 overlaps."""
    return _gap(world, check_state(x), check_ball_state(s))[0]


# ------------------------------------------------------------------ events

P = TypeVar("P")


def _falling_root(f: Callable[[float], tuple[float, P]], hi: float, f_lo: float, f_hi: float, payload_hi: P, *,
                  tol: float, tol_value: float) -> tuple[float, P]:
    """A zero of f on [0, hi] with f(0) = f_lo > 0 >= f(hi) = f_hi, by the Illinois method.

    f(τ) returns (value, payload); returns (τ, payload at τ). τ is the bracket's upper end (value <= 0)
    once the bracket is at most ``tol`` wide, or a point where |value| <= ``tol_value``.
    """
    lo = 0.0
    if abs(f_hi) <= tol_value:
        return hi, payload_hi
    stale = 0  # +1: lo moved last, −1: hi moved last; the end that did not move twice is halved
    for _ in range(_MAX_ROOT_ITERATIONS):
        if hi - lo <= tol:
            break
        tau = hi - f_hi * (hi - lo) / (f_hi - f_lo)
        if not lo < tau < hi:  # rounding at a tiny bracket
            tau = 0.5 * (lo + hi)
        value, payload = f(tau)
        if abs(value) <= tol_value:
            return tau, payload
        if value < 0.0:
            hi, f_hi, payload_hi = tau, value, payload
            f_lo, stale = (0.5 * f_lo if stale == -1 else f_lo), -1
        else:
            lo, f_lo = tau, value
            f_hi, stale = (0.5 * f_hi if stale == 1 else f_hi), 1
    return hi, payload_hi


def _hermite_minimum(g0: float, m0: float, g1: float, m1: float) -> float:
    """σ ∈ (0, 1) minimising the cubic Hermite interpolant with values g0, g1 and slopes m0 < 0 < m1 (per unit σ)."""
    def minus_slope(sigma: float) -> tuple[float, None]:
        slope = (6.0 * sigma * (sigma - 1.0) * (g0 - g1) + (3.0 * sigma * sigma - 4.0 * sigma + 1.0) * m0
                 + (3.0 * sigma * sigma - 2.0 * sigma) * m1)
        return -slope, None

    return _falling_root(minus_slope, 1.0, -m0, -m1, None, tol=1e-9, tol_value=0.0)[0]


def _contact(world: World, x0: np.ndarray, s0: np.ndarray, x1: np.ndarray, s1: np.ndarray, u: np.ndarray,
             tau_dist: np.ndarray | None, dt: float) -> tuple[float, np.ndarray, np.ndarray] | None:
    """The first instant τ ∈ [0, dt] of ball–bat contact and the robot and ball states then, or None."""
    robot = world.robot
    g0, r0, g1, r1, chord = _screen_kernel(x0, s0, x1, s1, robot.pivot_m, robot.bat_offset_m, world.reach_m)
    if chord > MAX_RELATIVE_ACCELERATION_MPS2 * dt * dt / 8.0:
        return None
    if g0 <= 0.0:
        return 0.0, x0, s0

    def gap(tau: float) -> tuple[float, tuple[np.ndarray, np.ndarray]]:
        x = plant_step(world.plant, x0, u, tau_dist, tau)
        s = flight_step(world.ball, s0, tau)
        return _gap(world, x, s)[0], (x, s)

    if g1 <= 0.0:
        hi, g_hi, states_hi = dt, g1, (x1, s1)
    elif r0 < 0.0 < r1:
        hi = _hermite_minimum(g0, r0 * dt, g1, r1 * dt) * dt
        g_hi, states_hi = gap(hi)
        if g_hi > 0.0:
            return None
    else:
        return None
    tau, (x, s) = _falling_root(gap, hi, g0, g_hi, states_hi, tol=EVENT_TOLERANCE_S, tol_value=EVENT_TOLERANCE_M)
    return tau, x, s


def _landing(ball: Ball, s_from: np.ndarray, s_to: np.ndarray, span: float) -> tuple[float, np.ndarray] | None:
    """When, within [0, span] of free flight from s_from (ending at s_to), the ball reaches the ground,
    and the ball then, at rest on it; None if it stays above."""
    h = ball.landing_height_m
    if s_to[2] > h:
        return None

    def height(tau: float) -> tuple[float, np.ndarray]:
        s = flight_step(ball, s_from, tau)
        return s[2] - h, s

    tau, s = ((0.0, s_from) if s_from[2] <= h else
              _falling_root(height, span, s_from[2] - h, s_to[2] - h, s_to, tol=EVENT_TOLERANCE_S,
                            tol_value=EVENT_TOLERANCE_M))
    return tau, np.array([s[0], s[1], h, 0.0, 0.0, 0.0])


# ------------------------------------------------------------------ the step

def world_step(world: World, state: WorldState, u: np.ndarray, tau_dist: np.ndarray | None, dt: float, *,
               t_s: float) -> WorldState:
    """Integrate robot and ball over [t_s, t_s + dt) with u and τ_dist held, with contact and landing inside.

    Args:
        world: what the world is made of.
        state: the world at t_s.
        u: commanded torque, joint side, (3,) [N m].
        tau_dist: disturbance torque added to u, (3,) [N m], or None.
        dt: step [s] (the firmware period, 1 ms).
        t_s: time of the step's start [s] (tick · dt); only stamps the events.

    Returns:
        The world at t_s + dt.
    """
    x1 = plant_step(world.plant, state.x, u, tau_dist, dt)
    phase = state.phase
    if phase is BallPhase.NONE or phase is BallPhase.LANDED:
        return WorldState(x=x1, ball_state=state.ball_state, ball_id=state.ball_id, phase=phase, impact=state.impact,
                          contact_time_s=state.contact_time_s, landed_time_s=state.landed_time_s)
    s0 = state.ball_state
    s1 = flight_step(world.ball, s0, dt)
    impact, contact_time_s = state.impact, state.contact_time_s
    landing = _landing(world.ball, s0, s1, dt)
    landing_start = 0.0
    found = _contact(world, state.x, s0, x1, s1, u, tau_dist, dt) if phase is BallPhase.FLYING else None
    if found is not None and (landing is None or found[0] <= landing[0]):
        tau, x_c, s_c = found
        hit = apply_impact(world.robot, world.plant.model, ball=world.ball, contact=world.contact, x=x_c, s=s_c)
        if hit is not None:  # None: a tangential touch, no impulse; the step stands as integrated
            x_c, s_c, impact = hit
            phase, contact_time_s, landing_start = BallPhase.HIT, t_s + tau, tau
            rest = dt - tau
            x1 = plant_step(world.plant, x_c, u, tau_dist, rest) if rest > 0.0 else x_c
            s1 = flight_step(world.ball, s_c, rest)
            landing = _landing(world.ball, s_c, s1, rest)
    if landing is not None:
        tau_landing, s1 = landing
        return WorldState(x=x1, ball_state=s1, ball_id=state.ball_id, phase=BallPhase.LANDED, impact=impact,
                          contact_time_s=contact_time_s, landed_time_s=t_s + landing_start + tau_landing)
    return WorldState(x=x1, ball_state=s1, ball_id=state.ball_id, phase=phase, impact=impact,
                      contact_time_s=contact_time_s)


def throw_ball(world: World, state: WorldState, *, ball_id: int, ball_state: np.ndarray) -> WorldState:
    """The world with a new ball in free flight from ball_state (6,) = (b, ḃ) [m, m/s]; it replaces any ball.

    The ball must be above the ground, outside the bat sphere, and have a new id (>= 1).
    """
    if isinstance(ball_id, bool) or not isinstance(ball_id, (int, np.integer)) or ball_id < 1:
        raise ValueError(f"ball_id: expected an integer >= 1, got {ball_id!r}")
    if ball_id == state.ball_id:
        raise ValueError(f"ball_id: expected a new ball id, got {ball_id}, the current ball's")
    s = check_ball_state(ball_state, "ball_state").copy()
    h = world.ball.landing_height_m
    if s[2] <= h:
        raise ValueError(f"ball_state: expected the ball centre above the ground (z > {h} m), got z = {s[2]} m")
    gap = contact_gap_m(world, state.x, s)
    if gap <= 0.0:
        raise ValueError(f"ball_state: expected the ball outside the bat sphere, it overlaps it by {-gap} m")
    return WorldState(x=state.x, ball_state=s, ball_id=int(ball_id), phase=BallPhase.FLYING)
