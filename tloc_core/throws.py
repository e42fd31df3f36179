"""Throws: what a thrower releases, its checks, and a seeded generator of PLAYABLE throws (reference-ball.md).

A throw releases the ball at ``release_m`` with ``velocity_mps`` at
``release_time_s``; the target (where the ball shall be played back to) is the
thrower's release point by default. The reach shell is the set of ball
centres that a bat on the workspace sphere can touch, ‖b − c‖ ≤ R + ρ
(pivot c, R = arm length, ρ = r_b + r_bat); the reach time of a throw is the
first time after the release that its unhit flight enters it.

The generator draws, with a numpy Generator,

    release   x ∈ thrower_x_m, y ∈ thrower_y_m, z ∈ release_height_m      (uniform)
    aim       A = c + R u,  u uniform on the upper hemisphere (cos θ ~ U[0, 1])
    time      τ_A ~ U[reach_time_s low, reach_time_s high + 0.1 s]

and solves the release velocity whose drag flight is at A after τ_A
(``rebound.shoot``). The flight reaches the shell about ρ/‖ḃ‖ ≈ 0.05–0.1 s
before A, hence the wider τ_A. It accepts the throw when its reach time lies
in ``players.reach_time_s`` and the inverse rebound from the release
(configuration at the hit from the upright rest, as a robot waiting for the
ball) is playable; otherwise it draws again (rejection sampling).

Which throws are playable (probed with the inverse rebound, target the
thrower): lobs that come down onto the upper half of the sphere — the bat
meets them over the top, swinging forward or back, or at the front, swinging
up (over 200 generated throws n is 14–86° off the radial direction, median
55°, and the bat speed 2.6–5.6 m/s, median 3.8 m/s). A fast flat throw at the
front is not playable in a band of heights where n is radial (head-on: the
bat would have to move tangentially at |v·n| / sin ∠(n, r̂)) or nearly so
(bat speed above 6 m/s); below that band it is, since a 12 m/s ball bounces
back off a nearly resting bat (e = 0.6). Paths that only graze the sphere,
or pass it on a side the bat cannot get behind, have no intercept. Of 1000
draws (seed 2), 54 % were accepted; 24 % had a reach time outside the range,
19.5 % no intercept, 2.4 % too high a bat speed, 0.4 % a head-on normal.
Aims within 30° of the top were all playable, lower ones 62–70 %.
Pure numerics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .ball import BallWorld, flight_path
from .dynamics import Model
from .params import Robot
from .rebound import Intercept, ReboundSettings, first_reach_time, inverse_rebound, shoot

__all__ = ["Throw", "ThrowDraw", "check_throw", "reach_time_s", "random_throw"]

_AIM_TIME_EXTRA_S = 0.1


def _vector3(value: np.ndarray, name: str) -> np.ndarray:
    a = np.array(value, dtype=float)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name}: expected 3 finite numbers, got {np.asarray(value).tolist()}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Throw:
    """One throw.

    Attributes:
        ball_id: the ball's id (ids increase with every throw), >= 0.
        release_time_s: when the ball leaves the hand [s], >= 0.
        release_m: the ball's centre at the release, (3,) [m].
        velocity_mps: its velocity at the release, (3,) [m/s].
        target_m: where the ball shall be played back to, (3,) [m]; by default the release point.
    """

    ball_id: int
    release_time_s: float
    release_m: np.ndarray
    velocity_mps: np.ndarray
    target_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.ball_id, (int, np.integer)) or self.ball_id < 0:
            raise ValueError(f"Throw.ball_id: expected an integer >= 0, got {self.ball_id!r}")
        object.__setattr__(self, "ball_id", int(self.ball_id))
        t = float(self.release_time_s)
        if not (math.isfinite(t) and t >= 0.0):
            raise ValueError(f"Throw.release_time_s: expected a finite time >= 0, got {self.release_time_s!r}")
        object.__setattr__(self, "release_time_s", t)
        for name in ("release_m", "velocity_mps"):
            object.__setattr__(self, name, _vector3(getattr(self, name), f"Throw.{name}"))
        target = self.release_m if self.target_m is None else self.target_m
        object.__setattr__(self, "target_m", _vector3(target, "Throw.target_m"))

    @property
    def state(self) -> np.ndarray:
        """The ball state at the release, (b, ḃ) (6,) [m, m/s]."""
        return np.concatenate([self.release_m, self.velocity_mps])


@dataclass(frozen=True)
class ThrowDraw:
    """A generated throw with the intercept planned from its release, and the draws it took."""

    throw: Throw
    intercept: Intercept
    attempts: int


def _reach_radius_m(world: BallWorld, robot: Robot) -> float:
    return robot.arm_length_m + world.ball.radius_m + world.contact.bat_radius_m


def check_throw(throw: Throw, *, world: BallWorld, robot: Robot) -> Throw:
    """The throw itself if it is physically possible, else a ValueError naming the field.

    The release and the target must be above the ground (centre at least r_b above it) and
    outside the robot's reach shell ‖b − c‖ ≤ R + ρ.
    """
    floor, reach = world.ball.landing_height_m, _reach_radius_m(world, robot)
    for name in ("release_m", "target_m"):
        point = getattr(throw, name)
        if point[2] < floor:
            raise ValueError(f"Throw.{name}: the ball's centre at z = {point[2]} m is below the ground "
                             f"(expected z >= {floor} m, the ball's radius above it)")
        distance = float(np.linalg.norm(point - robot.pivot_m))
        if distance <= reach:
            raise ValueError(f"Throw.{name}: {point.tolist()} is inside the robot's reach ({distance:.3f} m from "
                             f"the pivot; expected more than {reach:.3f} m)")
    return throw


def reach_time_s(throw: Throw, *, world: BallWorld, robot: Robot,
                 settings: ReboundSettings = ReboundSettings()) -> float | None:
    """How long after the release the unhit flight first enters the reach shell [s]; None if it never does."""
    h = settings.sample_s
    path = flight_path(world.ball, throw.state, h, math.ceil(settings.horizon_s / h))
    landed = np.flatnonzero(path[:, 2] < world.ball.landing_height_m)
    path = path[: landed[0] + 1] if landed.size else path
    t = first_reach_time(path, 0.0, offset_m=np.zeros(3), centre_m=robot.pivot_m,
                         radius_m=_reach_radius_m(world, robot), settings=settings)
    return None if t is None or math.isnan(t) else t


def random_throw(rng: np.random.Generator, *, ball_id: int, release_time_s: float, world: BallWorld, robot: Robot,
                 model: Model, target_m: np.ndarray | None = None, settings: ReboundSettings = ReboundSettings(),
                 max_attempts: int = 1000) -> ThrowDraw:
    """A random playable throw (module docstring); target_m None plays the ball back to the thrower.

    Raises ValueError if ``max_attempts`` draws give no playable throw (a target nobody can reach).
    """
    players, g = world.players, world.ball.gravity_mps2
    for attempt in range(1, max_attempts + 1):
        release = np.array([rng.uniform(*players.thrower_x_m), rng.uniform(*players.thrower_y_m),
                            rng.uniform(*players.release_height_m)])
        cos_theta, azimuth = rng.uniform(0.0, 1.0), rng.uniform(0.0, 2.0 * math.pi)
        sin_theta = math.sqrt(1.0 - cos_theta**2)
        aim = robot.pivot_m + robot.arm_length_m * np.array(
            [sin_theta * math.cos(azimuth), sin_theta * math.sin(azimuth), cos_theta])
        tau = rng.uniform(players.reach_time_s[0], players.reach_time_s[1] + _AIM_TIME_EXTRA_S)
        shot = shoot(world.ball, release, aim, tau, (aim - release) / tau - 0.5 * g * tau, settings=settings)
        if shot is None:
            continue
        throw = check_throw(Throw(ball_id, release_time_s, release, shot[0], target_m), world=world, robot=robot)
        reach = reach_time_s(throw, world=world, robot=robot, settings=settings)
        if reach is None or not players.reach_time_s[0] <= reach <= players.reach_time_s[1]:
            continue
        intercept = inverse_rebound(throw.state, release_time_s, throw.target_m, world=world, robot=robot,
                                    model=model, settings=settings)
        if intercept.playable:
            return ThrowDraw(throw, intercept, attempt)
    raise ValueError(f"random_throw: no playable throw in {max_attempts} draws (target_m = {target_m})")
