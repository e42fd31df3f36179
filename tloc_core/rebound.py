"""Intercept and inverse rebound (reference-ball.md): from a ball estimate and a target to a goal (T, p, v).

Notation: pivot c, workspace radius R (``robot.arm_length_m``), contact
distance ρ = r_b + r_bat, the predicted flight b(t), ḃ(t) from the estimate s
at t₀ (``ball.flight_path``), restitution e, ball mass m_b.

Outgoing flight (the rule): v_out is the LOWEST-SPEED launch velocity from the
contact point b(T) whose drag flight passes through the target X:

    minimise ‖v₀‖²  over (v₀, τ)  subject to  b(τ; b(T), v₀) = X.

For a fixed flight time τ the constraint fixes v₀(τ) (``shoot``: Newton on v₀
with the Jacobian Φ_bv = ∂b(τ)/∂v₀ of ``ball.flight_transition``); then
dv₀/dτ = −Φ_bv⁻¹ ḃ(τ), so the optimal τ is the root of

    φ(τ) = v₀(τ)ᵀ Φ_bv⁻¹ ḃ(τ) = −½ d‖v₀‖²/dτ

(without drag: v₀ ⊥ ḃ(τ), the classical minimum-speed arc; its
τ* = √(2‖X − b₀‖/g) starts the search), found by the secant method, each
new τ starting its Newton from v₀ carried along by dv₀/dτ. Tolerances: the
flight passes within ``target_tolerance_m`` (1 µm) of X; the next secant step
is below ``arc_time_tolerance_s``, where ‖v₀‖ is flat, so the speed is
minimal to second order in that error.

Inverse rebound. The impulse only changes the normal component, so

    n = (v_out − ḃ(T)) / ‖v_out − ḃ(T)‖,        p = b(T) − ρ n,

and p must lie on the workspace sphere: T is the FIRST t with
‖b(t) − ρ n − c‖ = R along the predicted flight (bracketed on a grid of
``sample_s``, refined to ``time_tolerance_s`` on the cubic Hermite
interpolant of the samples' positions and velocities). The
flight is searched from the estimate's time t₀ — or, when the ball is already
inside the reach shell ‖b − c‖ < R + ρ (a late frame), from where it entered
it, flown backwards, so that every frame solves for the same hit; a T before
t₀ is then "too late". v_out depends on b(T), T on n and n on v_out: with n(T) the normal
from the arc at b(T) and T(n) the first crossing for a fixed n, the intercept
is the fixed point T = T(n(T)). It is solved by the secant method on
g(T) = T(n(T)) − T (the plain step T ← T(n(T)) first, and wherever the secant
leaves the predicted path), from T(n₀) with n₀ the radial normal where the
ball enters the reach shell ‖b − c‖ = R + ρ, or a previous intercept's n. The
plain step alone contracts by ~ρ ‖dn/dT‖ / (ḃ·r̂), a few per cent per turn, but
more where the ball meets the sphere at a glancing angle; the secant does not
depend on it. It stops when |g| < ``fixed_point_tolerance_s`` (1e-7 s: the
ball moves less than 2 µm in it); the result is T = T(n) of the last n, so p
lies on the sphere to ``time_tolerance_s``, and n is the arc's normal at a
b(T) within 2 µm of b(T(n)).

The bat's normal speed follows from the impact law (impulse j = m_b ‖v_out − ḃ‖):

    v_bat · n = ḃ(T) · n + ‖v_out − ḃ(T)‖ (1 + m_b / m_eff) / (1 + e),

and v_bat must be tangent to the sphere at p (r̂ = (p − c)/R). The smallest
such v_bat lies along t = n − (n·r̂) r̂, the projection of n on the tangent
plane:  v_bat = (v_bat · n) t / ‖t‖²,  ‖v_bat‖ = |v_bat · n| / ‖t‖.

m_eff = m_eff(q(T), n) (``impact.effective_mass_kg``). q(T) is the
optimiser's forecast at T when given (the configuration the robot will have
at the hit; ``forecast_configuration`` reads it from a GainSchedule), else the least-motion inverse kinematics of p from the current
configuration (``initial_guess.desired_joint_state``, Eq. 43-44). m_eff is
smooth in q away from the rod direction, so as Algorithm 1 refines its
forecast the estimate converges with it; a relative error δ in m_eff moves
the normal speed by ‖v_out − ḃ‖ (m_b/m_eff) δ / (1 + e). How much the
configuration matters: on eight generated throws (m_eff over 200 of them: 1–17 kg, median 1.5 kg),
the other inverse kinematics of the same p with the hip within ±20° of the
least-motion one change m_eff by at most 5 % and the bat's normal speed by at
most 0.1 m/s (mostly below 0.02 m/s).

Playable iff the fixed point converges to an intercept after t₀ and before
the ball lands, n is at least ``min_radial_angle_rad`` from the radial
direction (a head-on hit needs an infinite tangential speed), and
‖v_bat‖ ≤ ``players.max_bat_speed_mps``.
Pure numerics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .ball import Ball, BallWorld, _rk4_variational, check_ball_state, flight_path, flight_step
from .dynamics import Model
from .impact import effective_mass_kg
from .initial_guess import desired_joint_state
from .params import Robot
from .schedule import GainSchedule

__all__ = ["ReboundSettings", "Arc", "Intercept", "shoot", "lowest_speed_arc", "first_reach_time",
           "bat_velocity", "inverse_rebound", "forecast_configuration"]


@dataclass(frozen=True)
class ReboundSettings:
    """Search ranges and tolerances of the intercept and the outgoing flight.

    Attributes:
        horizon_s: how far ahead of the estimate the flight is searched for the intercept [s].
        sample_s: grid on which the first crossing of the sphere is bracketed [s].
        time_tolerance_s: the intercept time T is refined to this [s].
        fixed_point_tolerance_s: the fixed point stops when T(n(T)) is this close to T [s].
        max_iterations: fixed-point turns before giving up (unplayable: did not converge).
        target_tolerance_m: the outgoing flight passes this close to the target [m].
        arc_time_tolerance_s: the secant on the outgoing flight time stops at this step [s].
        arc_step_s: longest RK4 step of the outgoing flight [s].
        min_radial_angle_rad: n closer than this to the radial direction is a head-on, unplayable hit [rad].
    """

    horizon_s: float = 2.0
    sample_s: float = 0.005
    time_tolerance_s: float = 1e-9
    fixed_point_tolerance_s: float = 1e-7
    max_iterations: int = 40
    target_tolerance_m: float = 1e-6
    arc_time_tolerance_s: float = 1e-7
    arc_step_s: float = 0.02
    min_radial_angle_rad: float = math.radians(5.0)

    def __post_init__(self) -> None:
        for name in ("horizon_s", "sample_s", "time_tolerance_s", "fixed_point_tolerance_s", "target_tolerance_m",
                     "arc_time_tolerance_s", "arc_step_s", "min_radial_angle_rad"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ReboundSettings.{name}: expected a positive finite number, "
                                 f"got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        if int(self.max_iterations) < 1:
            raise ValueError(f"ReboundSettings.max_iterations: expected >= 1, got {self.max_iterations!r}")


@dataclass(frozen=True)
class Arc:
    """An outgoing flight: launch velocity (3,) [m/s] and the time it takes to the target [s]."""

    velocity_mps: np.ndarray
    flight_time_s: float


def _vec3(value: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name}: expected 3 finite numbers, got {np.asarray(value).tolist()}")
    return a


def _arc_substeps(tau: float, settings: ReboundSettings) -> int:
    return max(1, math.ceil(abs(tau) / settings.arc_step_s))


@njit(cache=True)
def _shoot_kernel(b0, target, tau, v_guess, g, k, substeps, tolerance, max_iterations):
    """Newton on v₀ for b(τ; b0, v₀) = target: (converged, v₀ (3,), state at τ (6,), Φ (6, 6))."""
    s0 = np.empty(6)
    s0[:3] = b0
    v = v_guess.copy()
    for _ in range(max_iterations):
        s0[3:] = v
        s, Phi = _rk4_variational(s0, g, k, tau, substeps)
        miss = s[:3] - target
        if math.sqrt(np.dot(miss, miss)) < tolerance:
            return True, v, s, Phi
        v = v - np.linalg.solve(np.ascontiguousarray(Phi[:3, 3:]), miss)
        if not np.isfinite(v).all():
            break
    return False, v, s, Phi


def _shot(ball: Ball, b0: np.ndarray, target_m: np.ndarray, flight_time_s: float, v_guess: np.ndarray,
          settings: ReboundSettings, max_iterations: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    ok, v, s, Phi = _shoot_kernel(b0, target_m, flight_time_s, v_guess, ball.gravity_mps2, ball.drag_per_mass_1pm,
                                  _arc_substeps(flight_time_s, settings), settings.target_tolerance_m, max_iterations)
    return (v, s, Phi) if ok else None


def shoot(ball: Ball, b0: np.ndarray, target_m: np.ndarray, flight_time_s: float, v_guess: np.ndarray, *,
          settings: ReboundSettings = ReboundSettings(), max_iterations: int = 12
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The launch velocity v₀ (3,) [m/s] from b0 (3,) [m] whose flight is at target_m (3,) after flight_time_s [s].

    Newton on v₀ from v_guess (3,) with the Jacobian Φ_bv (compiled, on ``ball.flight_transition``'s
    kernel); stops when the miss is below ``settings.target_tolerance_m``. Returns (v₀ (3,), the state
    at the target (6,), Φ (6, 6)), or None when it does not converge (a target out of reach in that time).
    """
    tau = float(flight_time_s)
    if not (math.isfinite(tau) and tau > 0.0):
        raise ValueError(f"flight_time_s: expected a positive finite time, got {flight_time_s!r}")
    return _shot(ball, _vec3(b0, "b0"), _vec3(target_m, "target_m"), tau, _vec3(v_guess, "v_guess"), settings,
                 int(max_iterations))


def lowest_speed_arc(ball: Ball, b0: np.ndarray, target_m: np.ndarray, *,
                     settings: ReboundSettings = ReboundSettings(), guess: Arc | None = None,
                     max_iterations: int = 30) -> Arc | None:
    """The lowest-speed drag flight from b0 (3,) [m] through target_m (3,) [m] (module docstring), or None.

    ``guess`` (e.g. the previous frame's arc) starts the secant on the flight time; otherwise the
    drag-free optimum does.
    """
    b0, target_m = _vec3(b0, "b0"), _vec3(target_m, "target_m")
    delta = target_m - b0
    g = ball.gravity_mps2
    if guess is None:
        tau = math.sqrt(2.0 * float(np.linalg.norm(delta)) / float(np.linalg.norm(g)))
        v = delta / tau - 0.5 * g * tau
    else:
        tau, v = guess.flight_time_s, guess.velocity_mps

    def phi(tau: float, v: np.ndarray) -> tuple[float, np.ndarray, np.ndarray] | None:
        shot = _shot(ball, b0, target_m, tau, v, settings)
        if shot is None:
            return None
        v0, s, Phi = shot
        dv_dtau = -np.linalg.solve(Phi[:3, 3:], s[3:])
        return float(-(v0 @ dv_dtau)), v0, dv_dtau

    first = phi(tau, v)
    if first is None:
        return None
    f, v, dv = first
    step = 1e-3 * tau
    for _ in range(max_iterations):
        tau_next = tau + step
        if not tau_next > 0.0:
            return None
        nxt = phi(tau_next, v + dv * step)  # v₀ predicted to first order along the family
        if nxt is None or nxt[0] == f:
            return None
        f_next, v_next, dv_next = nxt
        step, tau, f, v, dv = -f_next * step / (f_next - f), tau_next, f_next, v_next, dv_next
        # The next secant step is below the tolerance: τ is that close to the optimum, where ‖v₀‖ is flat.
        if abs(step) < settings.arc_time_tolerance_s:
            return Arc(v, tau)
    return None


@njit(cache=True)
def _hermite(p0, v0, p1, v1, h, u):
    """The cubic through (p0, h·v0) at u = 0 and (p1, h·v1) at u = 1, and its u-derivative, at u."""
    u2, u3 = u * u, u * u * u
    x = (2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * h * v0 + (3 * u2 - 2 * u3) * p1 + (u3 - u2) * h * v1
    dx = (6 * u2 - 6 * u) * p0 + (3 * u2 - 4 * u + 1) * h * v0 + (6 * u - 6 * u2) * p1 + (3 * u2 - 2 * u) * h * v1
    return x, dx


@njit(cache=True)
def _first_crossing(path, shift, radius, h, tolerance):
    """(i, dt): the first sample i inside ‖b − shift‖ <= radius and the crossing at sample i − 1 plus dt [s];
    i = 0: inside from the start; i = −1: never inside."""
    for i in range(path.shape[0]):
        p1 = path[i, :3] - shift
        d1 = math.sqrt(np.dot(p1, p1))
        if d1 > radius:
            continue
        if i == 0:
            return 0, 0.0
        p0, v0, v1 = path[i - 1, :3] - shift, path[i - 1, 3:], path[i, 3:]
        gap0 = math.sqrt(np.dot(p0, p0)) - radius
        lo, hi = 0.0, 1.0
        u = gap0 / (gap0 - (d1 - radius))
        for _ in range(60):
            x, dx = _hermite(p0, v0, p1, v1, h, u)
            distance = math.sqrt(np.dot(x, x))
            value = distance - radius
            if value > 0.0:
                lo = u
            else:
                hi = u
            slope = np.dot(x, dx) / distance
            u_next = u - value / slope if slope < 0.0 else -1.0
            if not lo < u_next < hi:
                u_next = 0.5 * (lo + hi)
            if abs(u_next - u) * h < tolerance:
                return i, u_next * h
            u = u_next
        return i, u * h
    return -1, 0.0


def first_reach_time(path: np.ndarray, t0_s: float, *, offset_m: np.ndarray, centre_m: np.ndarray, radius_m: float,
                     settings: ReboundSettings = ReboundSettings()) -> float | None:
    """The first t >= t0_s [s] with ‖b(t) − offset − centre‖ = radius, coming from outside; None if the path
    never does, NaN if it starts inside.

    ``path`` (K, 6) is the flight sampled every ``settings.sample_s`` from t0_s. The crossing is
    bracketed on the samples and refined to ``settings.time_tolerance_s`` by Newton (bisection when a
    step leaves the bracket) on the cubic Hermite interpolant of the bracket's positions and
    velocities, whose error h⁴/384 · ‖d⁴b/dt⁴‖ is ~1e-11 m at h = 5 ms.
    """
    shift = np.asarray(offset_m, dtype=float) + np.asarray(centre_m, dtype=float)
    h = settings.sample_s
    i, dt = _first_crossing(np.ascontiguousarray(path), shift, float(radius_m), h, settings.time_tolerance_s)
    if i == 0:
        return math.nan
    return None if i < 0 else t0_s + (i - 1) * h + dt


def bat_velocity(*, n: np.ndarray, radial: np.ndarray, normal_speed_mps: float) -> np.ndarray:
    """The smallest v (3,) [m/s] tangent to the sphere (v·radial = 0) with v·n = normal_speed_mps.

    It lies along t = n − (n·radial) radial, n's projection on the tangent plane: v = (v·n) t / ‖t‖².
    """
    t = n - (n @ radial) * radial
    return normal_speed_mps * t / (t @ t)


@dataclass(frozen=True)
class Intercept:
    """The goal proposal of one frame: where, when and how fast the bat must be to return the ball.

    Unknown quantities are NaN (e.g. everything when the flight never comes within reach).

    Attributes:
        T_s: the hit's absolute time [s].
        p_m: bat centre at T, on the workspace sphere, (3,) [m].
        v_mps: bat velocity at T, tangent to the sphere, (3,) [m/s].
        n: contact normal from the bat to the ball, (3,) unit.
        ball_m: ball centre b(T), (3,) [m].
        ball_velocity_in_mps: ḃ(T) before the hit, (3,) [m/s].
        ball_velocity_out_mps: v_out, the lowest-speed flight to the target, (3,) [m/s].
        flight_time_s: how long v_out takes to the target [s].
        effective_mass_kg: m_eff(q, n) [kg].
        q_rad: the configuration m_eff was taken at, (3,) [rad].
        playable: whether the robot should go for it.
        reason: why not, when not playable (empty otherwise).
        iterations: fixed-point turns taken.
    """

    T_s: float
    p_m: np.ndarray
    v_mps: np.ndarray
    n: np.ndarray
    ball_m: np.ndarray
    ball_velocity_in_mps: np.ndarray
    ball_velocity_out_mps: np.ndarray
    flight_time_s: float
    effective_mass_kg: float
    q_rad: np.ndarray
    playable: bool
    reason: str
    iterations: int

    def __post_init__(self) -> None:
        for name in ("p_m", "v_mps", "n", "ball_m", "ball_velocity_in_mps", "ball_velocity_out_mps", "q_rad"):
            value = np.array(getattr(self, name), dtype=float)
            if value.shape != (3,):
                raise ValueError(f"Intercept.{name}: expected shape (3,), got {value.shape}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        for name in ("T_s", "flight_time_s", "effective_mass_kg"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def bat_speed_mps(self) -> float:
        """‖v‖ [m/s]."""
        return float(np.linalg.norm(self.v_mps))


_NAN3 = np.full(3, np.nan)
_NAN3.setflags(write=False)


def _unplayable(reason: str, iterations: int, **known) -> Intercept:
    fields = dict(T_s=math.nan, p_m=_NAN3, v_mps=_NAN3, n=_NAN3, ball_m=_NAN3, ball_velocity_in_mps=_NAN3,
                  ball_velocity_out_mps=_NAN3, flight_time_s=math.nan, effective_mass_kg=math.nan, q_rad=_NAN3)
    return Intercept(**{**fields, **known}, playable=False, reason=reason, iterations=iterations)


def _state_at(ball: Ball, path: np.ndarray, t0_s: float, t_s: float, h: float) -> np.ndarray:
    """The flight's state (6,) at t_s from the sampled path (K, 6) that starts at t0_s with step h."""
    i = min(int((t_s - t0_s) / h), len(path) - 1)
    return flight_step(ball, path[i], t_s - t0_s - i * h)


def _incoming(ball: Ball, state: np.ndarray, time_s: float, centre: np.ndarray, shell_m: float,
              settings: ReboundSettings) -> tuple[float, np.ndarray]:
    """(t0 [s], path (K, 6)): the predicted flight sampled every sample_s until the ground or the horizon.

    It starts at the estimate, or, for a ball already inside the reach shell ‖b − c‖ < shell_m, at the
    last sample before it entered (flown backwards), so that a late frame solves for the same hit as
    an earlier one; the caller then rejects a T before the estimate's time.
    """
    h, steps = settings.sample_s, math.ceil(settings.horizon_s / settings.sample_s)
    path = flight_path(ball, state, h, steps)
    landed = np.flatnonzero(path[:, 2] < ball.landing_height_m)
    path = path[: landed[0] + 1] if landed.size else path
    if np.linalg.norm(state[:3] - centre) > shell_m:
        return time_s, path
    back = flight_path(ball, state, -h, steps)
    outside = np.flatnonzero(np.linalg.norm(back[:, :3] - centre, axis=1) > shell_m)
    if outside.size == 0:
        return time_s, path
    m = int(outside[0])
    return time_s - m * h, np.concatenate([back[m:0:-1], path])


def inverse_rebound(state: np.ndarray, time_s: float, target_m: np.ndarray, *, world: BallWorld, robot: Robot,
                    model: Model, q_at_T: np.ndarray | None = None, q_now: np.ndarray | None = None,
                    previous: Intercept | None = None,
                    settings: ReboundSettings = ReboundSettings()) -> Intercept:
    """The intercept and the bat velocity that return a ball with state (6,) at time_s [s] to target_m (3,) [m].

    Args:
        state: ball estimate s = (b, ḃ) at time_s, (6,) [m, m/s].
        time_s: its time [s]; the intercept T is after it.
        target_m: where the ball shall go, (3,) [m].
        world, robot, model: the ball game's values, the robot (pivot, arm length) and its dynamics model.
        q_at_T: the optimiser's forecast configuration at T, (3,) [rad]; None: the least-motion
            inverse kinematics of p from q_now.
        q_now: the current configuration (3,) [rad] for that inverse kinematics; None: upright (0).
        previous: the previous frame's intercept, to start the fixed point from its n and arc (if it has them).
        settings: search ranges and tolerances.

    Returns:
        An Intercept; ``playable`` False with a reason when there is no acceptable hit.
    """
    state = check_ball_state(state, "state")
    target_m = _vec3(target_m, "target_m")
    time_s = float(time_s)
    ball, rho = world.ball, world.ball.radius_m + world.contact.bat_radius_m
    centre, radius, h = robot.pivot_m, robot.arm_length_m, settings.sample_s
    t0, path = _incoming(ball, state, time_s, centre, radius + rho, settings)

    def reach(offset: np.ndarray, r: float) -> float | None:
        return first_reach_time(path, t0, offset_m=offset, centre_m=centre, radius_m=r, settings=settings)

    def fixed_point(n: np.ndarray, arc: Arc | None) -> Intercept:
        T, T_last, g_last = reach(rho * n, radius), math.nan, math.nan
        for iteration in range(1, settings.max_iterations + 1):
            if T is None or math.isnan(T):
                why = "never meets" if T is None else "starts inside"
                return _unplayable(f"the flight shifted by the contact normal {why} the workspace sphere", iteration)
            s_T = _state_at(ball, path, t0, T, h)
            arc = lowest_speed_arc(ball, s_T[:3], target_m, settings=settings, guess=arc)
            if arc is None:
                return _unplayable("no outgoing flight to the target was found", iteration, T_s=T, ball_m=s_T[:3])
            delta = arc.velocity_mps - s_T[3:]
            n = delta / np.linalg.norm(delta)
            T_next = reach(rho * n, radius)
            if T_next is None or math.isnan(T_next):
                T = T_next
                continue
            g = T_next - T
            if abs(g) < settings.fixed_point_tolerance_s:
                if T_next <= time_s:
                    return _unplayable(f"too late: the hit was due at {T_next:.3f} s, before the estimate's "
                                       f"{time_s:.3f} s", iteration)
                return _bat(world, robot, model, T_next, _state_at(ball, path, t0, T_next, h), n, arc, q_at_T,
                            q_now, iteration, settings)
            # Secant on g(T) = T(n(T)) − T; the plain step T ← T_next where it has no slope or leaves the path.
            secant = T - g * (T - T_last) / (g - g_last) if math.isfinite(g_last) and g != g_last else math.nan
            T_last, g_last = T, g
            T = secant if t0 < secant < t0 + (len(path) - 1) * h else T_next
        return _unplayable(f"the intercept did not converge in {settings.max_iterations} turns",
                           settings.max_iterations)

    if previous is not None and math.isfinite(previous.flight_time_s):
        warm = fixed_point(previous.n, Arc(previous.ball_velocity_out_mps, previous.flight_time_s))
        if math.isfinite(warm.T_s) and math.isfinite(warm.flight_time_s):
            return warm  # converged (playable or not); a failed warm start falls back to the cold one
    T_entry = reach(np.zeros(3), radius + rho)
    if T_entry is None or math.isnan(T_entry):
        return _unplayable("the ball's predicted flight does not come within reach of the bat"
                           if T_entry is None else "the ball stays inside the robot's reach shell", 0)
    # The cold start: the radial normal where the ball enters the reach shell.
    b_entry = _state_at(ball, path, t0, T_entry, h)[:3]
    return fixed_point((b_entry - centre) / np.linalg.norm(b_entry - centre), None)


def _bat(world: BallWorld, robot: Robot, model: Model, T: float, s_T: np.ndarray, n: np.ndarray, arc: Arc,
         q_at_T: np.ndarray | None, q_now: np.ndarray | None, iterations: int, settings: ReboundSettings
         ) -> Intercept:
    """The bat's position, normal speed and tangential velocity at the converged intercept, and its playability."""
    ball, v_in = world.ball, s_T[3:]
    p = s_T[:3] - (ball.radius_m + world.contact.bat_radius_m) * n
    radial = (p - robot.pivot_m) / np.linalg.norm(p - robot.pivot_m)
    if q_at_T is None:
        q_ref = np.zeros(3) if q_now is None else _vec3(q_now, "q_now")
        q_at_T, _ = desired_joint_state(robot, p, np.zeros(3), q_ref)
    q_at_T = _vec3(q_at_T, "q_at_T")
    m_eff = effective_mass_kg(robot, model, q_at_T, n)
    known = dict(T_s=T, p_m=p, n=n, ball_m=s_T[:3], ball_velocity_in_mps=v_in, ball_velocity_out_mps=arc.velocity_mps,
                 flight_time_s=arc.flight_time_s, effective_mass_kg=m_eff, q_rad=q_at_T)
    angle = math.acos(min(1.0, abs(float(n @ radial))))
    if angle < settings.min_radial_angle_rad:
        return _unplayable(f"head-on: the normal is {math.degrees(angle):.1f}° from the radial direction "
                           f"(< {math.degrees(settings.min_radial_angle_rad):.1f}°)", iterations, **known)
    normal_speed = float(v_in @ n + np.linalg.norm(arc.velocity_mps - v_in) * (1.0 + ball.mass_kg / m_eff)
                         / (1.0 + world.contact.restitution))
    v_bat = bat_velocity(n=n, radial=radial, normal_speed_mps=normal_speed)
    speed, limit = float(np.linalg.norm(v_bat)), world.players.max_bat_speed_mps
    reason = "" if speed <= limit else f"needs a bat speed of {speed:.2f} m/s > {limit} m/s"
    return Intercept(**known, v_mps=v_bat, playable=not reason, reason=reason, iterations=iterations)


def forecast_configuration(schedule: GainSchedule, T_s: float, *, tick_s: float) -> np.ndarray | None:
    """q (3,) [rad] of the schedule's forecast x* at the firmware tick nearest T_s [s] (ticks of tick_s [s]).

    Beyond the forecast's end (a refinement moved T later) it is the last forecast state, the plan's
    configuration at its own goal time; None when T_s is before the forecast starts.
    """
    index = round(float(T_s) / tick_s) - schedule.first_tick
    if index < 0:
        return None
    return schedule.forecast[min(index, schedule.N), :3].copy()
