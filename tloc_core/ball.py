"""The ball game's world: the ball, the bat contact, the camera and the players, and the ball's flight.

Flight (no spin, so no Magnus force). With the ball state s = (b, ḃ) ∈ R⁶,
b the centre [m] and ḃ its velocity [m/s],

    ṡ = f_flight(s) = (ḃ,  g − k ‖ḃ‖ ḃ),      k = ½ ρ C_d A / m_b,  A = π r_b²

(quadratic air drag F = −½ ρ C_d A ‖v‖ v). Its Jacobian, used by the tracker's
filter, is

    ∂f/∂s = [[0, I], [0, −k (‖ḃ‖ I + ḃ ḃᵀ / ‖ḃ‖)]].

``flight_transition`` integrates the variational equation alongside the
flight, Φ̇ = (∂f/∂s) Φ with Φ(0) = I, by the same RK4 (its stages evaluate
the Jacobian at the flight's stage states), so Φ = ∂s(dt)/∂s(0) is the exact
derivative of the RK4 flight map (to fourth order in the step) — the tracker's
covariance propagation and the rebound's shooting use it.

The flight ends on the ground, when the centre is at z = ground + r_b.
``flight_step`` integrates one step with fixed-step RK4 (compiled, so the 1 kHz
world step and the tracker's predictions can afford it).

The values are the reference ones (``tloc_core/data/ball.toml``); frozen
dataclasses with read-only arrays, loaded like ``tloc_core.params``.
Pure numerics: no I/O beyond reading the packaged parameter file.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from .params import _positive, _vector, read_toml

__all__ = [
    "Ball",
    "Contact",
    "Camera",
    "Players",
    "BallWorld",
    "load_ball_world",
    "default_ball_world",
    "flight_rhs",
    "flight_jacobian",
    "flight_step",
    "flight_path",
    "flight_transition",
    "check_ball_state",
]


@dataclass(frozen=True)
class Ball:
    """The thrown ball.

    Attributes:
        radius_m: r_b [m].
        mass_kg: m_b [kg].
        gravity_mps2: gravity vector, (3,) [m/s²].
        air_density_kgpm3: ρ [kg/m³].
        drag_coefficient: C_d [-].
        ground_height_m: height of the ground plane [m].
    """

    radius_m: float
    mass_kg: float
    gravity_mps2: np.ndarray
    air_density_kgpm3: float
    drag_coefficient: float
    ground_height_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("radius_m", "mass_kg", "air_density_kgpm3", "drag_coefficient"):
            object.__setattr__(self, name, _positive(getattr(self, name), f"ball.{name}"))
        object.__setattr__(self, "gravity_mps2", _vector(self.gravity_mps2, 3, "ball.gravity_mps2"))
        object.__setattr__(self, "ground_height_m", float(self.ground_height_m))

    @property
    def drag_per_mass_1pm(self) -> float:
        """k = ½ ρ C_d π r_b² / m_b [1/m]: the drag deceleration is k ‖v‖ v."""
        return 0.5 * self.air_density_kgpm3 * self.drag_coefficient * math.pi * self.radius_m**2 / self.mass_kg

    @property
    def landing_height_m(self) -> float:
        """Height of the ball's centre when it touches the ground [m]."""
        return self.ground_height_m + self.radius_m


@dataclass(frozen=True)
class Contact:
    """Ball–bat contact.

    Attributes:
        bat_radius_m: r_bat, the bat sphere centred at the bat point p(q) [m].
        restitution: e, coefficient of restitution of the normal relative velocity [-].
    """

    bat_radius_m: float
    restitution: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "bat_radius_m", _positive(self.bat_radius_m, "contact.bat_radius_m"))
        e = float(self.restitution)
        if not 0.0 <= e <= 1.0:
            raise ValueError(f"contact.restitution: expected a number in [0, 1], got {self.restitution!r}")
        object.__setattr__(self, "restitution", e)


@dataclass(frozen=True)
class Camera:
    """The stereo camera: one measurement of the ball centre per frame.

    Attributes:
        position_m: camera centre, (3,) [m]; it looks along +x.
        frame_period_s: time between frames [s] (on the optimiser's update grid).
        sigma_across_m: noise across the line of sight [m].
        sigma_along_at_1m_m: noise along the line of sight at 1 m [m]; it grows with (d / 1 m)².
        miss_probability: probability that a frame does not detect the ball [-].
    """

    position_m: np.ndarray
    frame_period_s: float
    sigma_across_m: float
    sigma_along_at_1m_m: float
    miss_probability: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", _vector(self.position_m, 3, "camera.position_m"))
        object.__setattr__(self, "frame_period_s", _positive(self.frame_period_s, "camera.frame_period_s"))
        for name in ("sigma_across_m", "sigma_along_at_1m_m", "miss_probability"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"camera.{name}: expected a finite number >= 0, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        if self.miss_probability >= 1.0:
            raise ValueError(f"camera.miss_probability: expected < 1, got {self.miss_probability!r}")

    def perfect(self) -> Camera:
        """The same camera without noise and misses (a setting for tests)."""
        return Camera(self.position_m, self.frame_period_s, 0.0, 0.0, 0.0)


def _interval(value: Any, name: str) -> tuple[float, float]:
    lo, hi = (float(v) for v in _vector(value, 2, name))
    if not lo <= hi:
        raise ValueError(f"{name}: expected [low, high] with low <= high, got {[lo, hi]}")
    return lo, hi


@dataclass(frozen=True)
class Players:
    """Where throws come from and where the ball is played back to (intervals are [low, high]).

    Attributes:
        thrower_x_m, thrower_y_m: the thrower's standing area [m].
        release_height_m: release height [m].
        reach_time_s: how long after release the unhit path passes within reach of the bat [s].
        max_bat_speed_mps: a throw is playable if the inverse rebound needs at most this bat speed [m/s].
        target_height_m: height of the catching point [m].
        target_distance_m: distance of the catching point from the pivot [m].
    """

    thrower_x_m: tuple[float, float]
    thrower_y_m: tuple[float, float]
    release_height_m: tuple[float, float]
    reach_time_s: tuple[float, float]
    max_bat_speed_mps: float
    target_height_m: tuple[float, float]
    target_distance_m: tuple[float, float]

    def __post_init__(self) -> None:
        for name in ("thrower_x_m", "thrower_y_m", "release_height_m", "reach_time_s", "target_height_m",
                     "target_distance_m"):
            object.__setattr__(self, name, _interval(getattr(self, name), f"players.{name}"))
        object.__setattr__(self, "max_bat_speed_mps", _positive(self.max_bat_speed_mps, "players.max_bat_speed_mps"))


@dataclass(frozen=True)
class BallWorld:
    """Everything of the ball game that is not the robot."""

    ball: Ball
    contact: Contact
    camera: Camera
    players: Players


def _section(data: dict[str, Any], name: str, cls: type) -> Any:
    table = data.get(name)
    if not isinstance(table, dict):
        raise ValueError(f"[{name}]: expected a table")
    try:
        return cls(**table)
    except TypeError as exc:  # unknown or missing keys
        raise ValueError(f"[{name}]: {exc}") from None


def ball_world_from_dict(data: dict[str, Any]) -> BallWorld:
    """Build a BallWorld from the TOML's table layout (see tloc_core/data/ball.toml)."""
    return BallWorld(
        ball=_section(data, "ball", Ball),
        contact=_section(data, "contact", Contact),
        camera=_section(data, "camera", Camera),
        players=_section(data, "players", Players),
    )


def load_ball_world(path: str | Path | None = None) -> BallWorld:
    """Load a ball-world file; ``None`` loads the packaged reference values."""
    return ball_world_from_dict(read_toml(path, "ball.toml"))


@functools.cache
def default_ball_world() -> BallWorld:
    """The packaged reference world (parsed once; the objects are immutable)."""
    return load_ball_world()


# ------------------------------------------------------------------ flight

def check_ball_state(s: np.ndarray, name: str = "s") -> np.ndarray:
    """s as a float array of shape (6,) = (b, ḃ), all finite, or a ValueError."""
    s = np.asarray(s, dtype=float)
    if s.shape != (6,):
        raise ValueError(f"{name}: expected shape (6,) = (position, velocity), got {s.shape}")
    if not np.isfinite(s).all():
        raise ValueError(f"{name}: expected finite values, got {s.tolist()}")
    return s


def flight_rhs(ball: Ball, s: np.ndarray) -> np.ndarray:
    """ṡ = (ḃ, g − k ‖ḃ‖ ḃ) for states s of shape (..., 6); returns (..., 6)."""
    s = np.asarray(s, dtype=float)
    v = s[..., 3:]
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.concatenate([v, ball.gravity_mps2 - ball.drag_per_mass_1pm * speed * v], axis=-1)


def flight_jacobian(ball: Ball, s: np.ndarray) -> np.ndarray:
    """∂f_flight/∂s for states s of shape (..., 6); returns (..., 6, 6)."""
    s = np.asarray(s, dtype=float)
    v = s[..., 3:]
    speed = np.linalg.norm(v, axis=-1)[..., None, None]
    outer = v[..., :, None] * v[..., None, :]
    # At rest the drag term is flat (its derivative k(‖v‖I + vvᵀ/‖v‖) → 0).
    ratio = np.divide(outer, speed, out=np.zeros_like(outer), where=speed > 0.0)
    J = np.zeros(s.shape[:-1] + (6, 6))
    J[..., :3, 3:] = np.eye(3)
    J[..., 3:, 3:] = -ball.drag_per_mass_1pm * (speed * np.eye(3) + ratio)
    return J


@njit(cache=True)
def _rhs(s, g, k, out):
    vx, vy, vz = s[3], s[4], s[5]
    c = k * math.sqrt(vx * vx + vy * vy + vz * vz)
    out[0], out[1], out[2] = vx, vy, vz
    out[3] = g[0] - c * vx
    out[4] = g[1] - c * vy
    out[5] = g[2] - c * vz


@njit(cache=True)
def _rk4(s0, g, k, dt, substeps):
    s = s0.copy()
    h = dt / substeps
    k1, k2, k3, k4, tmp = np.empty(6), np.empty(6), np.empty(6), np.empty(6), np.empty(6)
    for _ in range(substeps):
        _rhs(s, g, k, k1)
        for i in range(6):
            tmp[i] = s[i] + 0.5 * h * k1[i]
        _rhs(tmp, g, k, k2)
        for i in range(6):
            tmp[i] = s[i] + 0.5 * h * k2[i]
        _rhs(tmp, g, k, k3)
        for i in range(6):
            tmp[i] = s[i] + h * k3[i]
        _rhs(tmp, g, k, k4)
        for i in range(6):
            s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    return s


@njit(cache=True)
def _variational_rhs(s, Phi, g, k, ds, dPhi):
    """ṡ into ds and Φ̇ = (∂f/∂s) Φ into dPhi: the upper rows of Φ̇ are Φ's lower rows, the lower
    rows D Φ_lower with the drag block D = −k (‖v‖ I + v vᵀ / ‖v‖) (zero at rest)."""
    _rhs(s, g, k, ds)
    v = s[3:]
    speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    for j in range(6):
        for i in range(3):
            dPhi[i, j] = Phi[3 + i, j]
        if speed > 0.0:
            vPhi = (v[0] * Phi[3, j] + v[1] * Phi[4, j] + v[2] * Phi[5, j]) / speed
            for i in range(3):
                dPhi[3 + i, j] = -k * (speed * Phi[3 + i, j] + v[i] * vPhi)
        else:
            for i in range(3):
                dPhi[3 + i, j] = 0.0


@njit(cache=True)
def _rk4_variational(s0, g, k, dt, substeps):
    s, Phi = s0.copy(), np.eye(6)
    h = dt / substeps
    ks, kP = np.empty((4, 6)), np.empty((4, 6, 6))
    s_stage, Phi_stage = np.empty(6), np.empty((6, 6))
    for _ in range(substeps):
        _variational_rhs(s, Phi, g, k, ks[0], kP[0])
        for stage in range(1, 4):
            a = h if stage == 3 else 0.5 * h
            for i in range(6):
                s_stage[i] = s[i] + a * ks[stage - 1, i]
                for j in range(6):
                    Phi_stage[i, j] = Phi[i, j] + a * kP[stage - 1, i, j]
            _variational_rhs(s_stage, Phi_stage, g, k, ks[stage], kP[stage])
        for i in range(6):
            s[i] += h / 6.0 * (ks[0, i] + 2.0 * ks[1, i] + 2.0 * ks[2, i] + ks[3, i])
            for j in range(6):
                Phi[i, j] += h / 6.0 * (kP[0, i, j] + 2.0 * kP[1, i, j] + 2.0 * kP[2, i, j] + kP[3, i, j])
    return s, Phi


@njit(cache=True)
def _path(s0, g, k, dt, steps, substeps):
    out = np.empty((steps + 1, 6))
    out[0] = s0
    for n in range(steps):
        out[n + 1] = _rk4(out[n], g, k, dt, substeps)
    return out


def flight_step(ball: Ball, s: np.ndarray, dt: float, *, substeps: int = 1) -> np.ndarray:
    """The ball state after dt [s] of free flight from s (6,), by RK4 with ``substeps`` steps; returns (6,).

    The ground is not checked here: callers stop at ``ball.landing_height_m``.
    """
    s = check_ball_state(s)
    return _rk4(s, ball.gravity_mps2, ball.drag_per_mass_1pm, float(dt), int(substeps))


def flight_path(ball: Ball, s0: np.ndarray, dt: float, steps: int, *, substeps: int = 1) -> np.ndarray:
    """States at t = 0, dt, …, steps·dt of free flight from s0 (6,); returns (steps + 1, 6).

    The ground is not checked here (see ``flight_step``).
    """
    s0 = check_ball_state(s0, "s0")
    if int(steps) < 0:
        raise ValueError(f"steps: expected >= 0, got {steps}")
    return _path(s0, np.ascontiguousarray(ball.gravity_mps2), ball.drag_per_mass_1pm, float(dt), int(steps),
                 int(substeps))


def flight_transition(ball: Ball, s0: np.ndarray, dt: float, *, substeps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The state after dt [s] of free flight from s0 (6,) (dt may be negative) and its transition matrix
    Φ = ∂s(dt)/∂s0 (6, 6), both by RK4 with ``substeps`` steps (the state as ``flight_step``'s, to
    rounding). Ground not checked (see ``flight_step``).
    """
    s0 = check_ball_state(s0, "s0")
    if int(substeps) < 1:
        raise ValueError(f"substeps: expected >= 1, got {substeps}")
    return _rk4_variational(s0, ball.gravity_mps2, ball.drag_per_mass_1pm, float(dt), int(substeps))
