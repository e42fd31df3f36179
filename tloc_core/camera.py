"""The stereo camera's measurement model (reference-ball.md): one measurement of the ball centre per frame.

With the camera at c looking along +x, the ball centre b at distance d = ‖b − c‖
and the line of sight u = (b − c)/d, a frame measures

    z = b + ε,   ε ~ N(0, R(b)),   R(b) = σ_a² (I − u uᵀ) + σ_l(d)² u uᵀ,   σ_l(d) = σ_l,1m · (d / 1 m)²

(independent Gaussian noise σ_a across the line of sight, a stereo depth error
growing with d² along it). A frame misses the ball with probability
``miss_probability`` (detector failure), and sees nothing behind the camera
(x_b < x_c). ``Camera.perfect()`` has no noise and no misses; the field of view
stays.

``measurement_covariance`` is R(b), shared by the sampler and the tracker's
Kalman update. ``camera_frame`` draws one frame; it always takes the same four
numbers from the generator (one uniform for the miss, three normals for ε), so
a seeded sequence of frames does not shift when a frame is missed.
Pure numerics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .ball import Camera

__all__ = ["CameraFrame", "measurement_covariance", "in_view", "camera_frame"]


@dataclass(frozen=True)
class CameraFrame:
    """One camera frame.

    Attributes:
        time_s: the frame's time, when the centre was measured [s].
        ball_id: the ball in flight (ids increase with every throw), >= 0.
        position_m: the measured ball centre z, (3,) [m]; None when the frame missed the ball.
    """

    time_s: float
    ball_id: int
    position_m: np.ndarray | None

    def __post_init__(self) -> None:
        if not math.isfinite(float(self.time_s)):
            raise ValueError(f"CameraFrame.time_s: expected a finite time, got {self.time_s!r}")
        object.__setattr__(self, "time_s", float(self.time_s))
        if not isinstance(self.ball_id, (int, np.integer)) or self.ball_id < 0:
            raise ValueError(f"CameraFrame.ball_id: expected an integer >= 0, got {self.ball_id!r}")
        object.__setattr__(self, "ball_id", int(self.ball_id))
        if self.position_m is not None:
            z = np.array(self.position_m, dtype=float)
            if z.shape != (3,) or not np.isfinite(z).all():
                raise ValueError(f"CameraFrame.position_m: expected 3 finite numbers or None, got {self.position_m!r}")
            z.setflags(write=False)
            object.__setattr__(self, "position_m", z)

    @property
    def seen(self) -> bool:
        """Whether the frame measured the ball."""
        return self.position_m is not None


def _line_of_sight(camera: Camera, b: np.ndarray) -> tuple[np.ndarray, float]:
    """(u (3,), d [m]): the unit line of sight to b and the distance; at the camera itself u is its +x axis."""
    r = np.asarray(b, dtype=float) - camera.position_m
    d = float(np.linalg.norm(r))
    return (r / d if d > 0.0 else np.array([1.0, 0.0, 0.0])), d


def measurement_covariance(camera: Camera, b: np.ndarray) -> np.ndarray:
    """R(b) [m²], (3, 3): σ_a² across the line of sight from the camera to b (3,) [m], σ_l(d)² along it."""
    b = np.asarray(b, dtype=float)
    if b.shape != (3,) or not np.isfinite(b).all():
        raise ValueError(f"b: expected 3 finite numbers, got {b.tolist()}")
    u, d = _line_of_sight(camera, b)
    sigma_along = camera.sigma_along_at_1m_m * d**2
    uu = np.outer(u, u)
    return camera.sigma_across_m**2 * (np.eye(3) - uu) + sigma_along**2 * uu


def in_view(camera: Camera, b: np.ndarray) -> bool:
    """Whether a ball centre b (3,) [m] is in front of the camera (x_b >= x_c)."""
    return bool(b[0] >= camera.position_m[0])


def camera_frame(camera: Camera, b: np.ndarray, *, time_s: float, ball_id: int,
                 rng: np.random.Generator) -> CameraFrame:
    """One frame of the true ball centre b (3,) [m] at ``time_s`` [s]: z = b + ε, a miss, or nothing behind the camera.

    ε = σ_a (ξ − (u·ξ) u) + σ_l(d) (u·ξ) u with ξ ~ N(0, I₃): its covariance is R(b).
    """
    b = np.asarray(b, dtype=float)
    if b.shape != (3,) or not np.isfinite(b).all():
        raise ValueError(f"b: expected 3 finite numbers, got {b.tolist()}")
    missed = rng.random() < camera.miss_probability
    xi = rng.standard_normal(3)
    if missed or not in_view(camera, b):
        return CameraFrame(time_s, ball_id, None)
    u, d = _line_of_sight(camera, b)
    along = float(u @ xi)
    noise = camera.sigma_across_m * (xi - along * u) + camera.sigma_along_at_1m_m * d**2 * along * u
    return CameraFrame(time_s, ball_id, b + noise)
