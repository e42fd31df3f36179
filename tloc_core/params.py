"""Parameters of the robot, the default cost weights, the loop timing and the friction model.

Everything is loaded from a TOML file (``tloc_core/data/doggy.toml`` by default)
into frozen dataclasses. Units are SI and stated per field; joint-side
quantities everywhere (motor inertia and torque already multiplied by the gear
ratio, Eq. 6-7).

Arrays inside the frozen dataclasses are read-only copies so that a parameter
object can be shared between the controller and the plant without one of them
changing the other's robot by accident. What a run asks of the robot (goals,
the paper's experiments) is a scenario: ``tloc_core.scenario``, ``scenarios/``.
"""

from __future__ import annotations

import dataclasses
import functools
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "Body",
    "Robot",
    "Weights",
    "Friction",
    "Timing",
    "Parameters",
    "load_parameters",
    "default_parameters",
]


def _vector(value: Any, size: int, name: str) -> np.ndarray:
    """A read-only float vector of ``size`` entries, or a ValueError saying what came."""
    array = np.array(value, dtype=float).reshape(-1) if np.ndim(value) else np.full(size, float(value))
    if array.shape != (size,):
        raise ValueError(f"{name}: expected {size} numbers, got {np.shape(value)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: expected finite numbers, got {array.tolist()}")
    array.setflags(write=False)
    return array


def _positive(value: float, name: str) -> float:
    value = float(value)
    if not (np.isfinite(value) and value > 0.0):
        raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
    return value


@dataclass(frozen=True)
class Body:
    """One rigid body; its frame has its origin at the pivot.

    Attributes:
        name: label.
        mass_kg: mass [kg].
        com_m: centre of mass in the body's own frame, shape (3,) [m].
        inertia_com_kgm2: diagonal of the inertia tensor about the COM, shape (3,) [kg m^2].
    """

    name: str
    mass_kg: float
    com_m: np.ndarray
    inertia_com_kgm2: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "mass_kg", _positive(self.mass_kg, f"{self.name}.mass_kg"))
        object.__setattr__(self, "com_m", _vector(self.com_m, 3, f"{self.name}.com_m"))
        object.__setattr__(
            self, "inertia_com_kgm2", _vector(self.inertia_com_kgm2, 3, f"{self.name}.inertia_com_kgm2")
        )

    def inertia_about_pivot(self) -> np.ndarray:
        """Inertia tensor about the frame origin (the pivot), in the body frame, (3, 3) [kg m^2].

        Parallel-axis theorem: I_o = I_c + m (|c|^2 I - c c^T).
        """
        c = self.com_m
        return np.diag(self.inertia_com_kgm2) + self.mass_kg * (c @ c * np.eye(3) - np.outer(c, c))


@dataclass(frozen=True)
class Robot:
    """Doggy: three revolute joints whose axes meet in the pivot, belts as springs.

    Attributes:
        gravity_mps2: g, acting along -z of the world [m/s^2].
        pivot_m: T_1^0, the pivot in world coordinates, (3,) [m].
        bat_offset_m: T_EOF^3, the bat centre in frame 3, (3,) [m].
        bat_radius_m: radius of the bat, a sphere about the bat centre [m]; the hits happen on it.
        gear_ratio: n_G [-].
        motor_rotor_inertia_kgm2: rotor inertia on the motor side [kg m^2].
        motor_inertia_kgm2: B = n_G^2 B_motor, joint side, diagonal (3,) [kg m^2].
        stiffness_nm_per_rad: K, diagonal (3,) [N m/rad].
        damping_nms_per_rad: D, diagonal (3,) [N m s/rad].
        max_disturbance_nm: largest external torque per axis a run accepts [N m] (not a property of the
            hardware: a bound that keeps the simulation meaningful).
        bodies: hip, yoke, bat.
    """

    gravity_mps2: float
    pivot_m: np.ndarray
    bat_offset_m: np.ndarray
    bat_radius_m: float
    gear_ratio: float
    motor_rotor_inertia_kgm2: float
    motor_inertia_kgm2: np.ndarray
    stiffness_nm_per_rad: np.ndarray
    damping_nms_per_rad: np.ndarray
    max_disturbance_nm: float
    bodies: tuple[Body, Body, Body]

    def __post_init__(self) -> None:
        object.__setattr__(self, "gravity_mps2", _positive(self.gravity_mps2, "robot.gravity_mps2"))
        object.__setattr__(self, "bat_radius_m", _positive(self.bat_radius_m, "robot.bat_radius_m"))
        object.__setattr__(self, "max_disturbance_nm", _positive(self.max_disturbance_nm, "robot.max_disturbance_nm"))
        for name in ("pivot_m", "bat_offset_m", "motor_inertia_kgm2", "stiffness_nm_per_rad", "damping_nms_per_rad"):
            object.__setattr__(self, name, _vector(getattr(self, name), 3, f"robot.{name}"))
        for name in ("motor_inertia_kgm2", "stiffness_nm_per_rad"):
            if np.any(getattr(self, name) <= 0.0):
                raise ValueError(f"robot.{name}: expected positive entries, got {getattr(self, name).tolist()}")
        if np.any(self.damping_nms_per_rad < 0.0):
            raise ValueError(f"robot.damping_nms_per_rad: expected >= 0, got {self.damping_nms_per_rad.tolist()}")
        if len(self.bodies) != 3:
            raise ValueError(f"robot.bodies: expected 3 bodies (hip, yoke, bat), got {len(self.bodies)}")
        object.__setattr__(self, "bodies", tuple(self.bodies))

    @property
    def arm_length_m(self) -> float:
        """Radius of the sphere the bat centre moves on [m]."""
        return float(np.linalg.norm(self.bat_offset_m))

    def replace(self, **changes: Any) -> Robot:
        """A copy with some fields changed (e.g. a perturbed plant)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Weights:
    """Cost weights of Eq. 12-17 (paper Tables 1-2).

    Attributes:
        q_p: final position weight [m^-2].
        q_v: final velocity weight [s^2 m^-2].
        q_vib: vibration weight on (q̇ - θ̇)^2 [s^2].
        r_tau: torque weight [(N m)^-2].
    """

    q_p: float = 5e6
    q_v: float = 5e6
    q_vib: float = 1.0
    r_tau: float = 0.01

    def __post_init__(self) -> None:
        for name in ("q_p", "q_v", "q_vib", "r_tau"):
            object.__setattr__(self, name, _positive(getattr(self, name), f"weights.{name}"))


@dataclass(frozen=True)
class Friction:
    """Smooth motor-side friction (plant only, never in the controller's model).

    tau_f(θ̇) = -(F_c + (F_s - F_c) exp(-(θ̇/v_s)^2)) tanh(θ̇/ε)

    Attributes:
        static_nm: F_s [N m].
        coulomb_nm: F_c [N m].
        stribeck_velocity_radps: v_s [rad/s].
        smoothing_velocity_radps: ε [rad/s].
    """

    static_nm: float = 5.0
    coulomb_nm: float = 4.0
    stribeck_velocity_radps: float = 0.1
    smoothing_velocity_radps: float = 0.01

    def __post_init__(self) -> None:
        for name in ("static_nm", "coulomb_nm", "stribeck_velocity_radps", "smoothing_velocity_radps"):
            object.__setattr__(self, name, _positive(getattr(self, name), f"friction.{name}"))


@dataclass(frozen=True)
class Timing:
    """Loop periods.

    Attributes:
        firmware_period_s: T_s, the DP step and the firmware's sample-and-hold period [s].
        optimiser_period_s: T_up, one Algorithm 1 iteration per update [s].
    """

    firmware_period_s: float = 0.001
    optimiser_period_s: float = 0.050

    def __post_init__(self) -> None:
        _positive(self.firmware_period_s, "timing.firmware_period_s")
        _positive(self.optimiser_period_s, "timing.optimiser_period_s")
        ratio = self.optimiser_period_s / self.firmware_period_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                "timing: expected the optimiser period to be a whole number of firmware periods, "
                f"got {self.optimiser_period_s} s / {self.firmware_period_s} s = {ratio}"
            )

    @property
    def firmware_period_ns(self) -> int:
        return round(self.firmware_period_s * 1e9)

    @property
    def ticks_per_update(self) -> int:
        """Firmware ticks between two optimiser updates (50)."""
        return round(self.optimiser_period_s / self.firmware_period_s)


@dataclass(frozen=True)
class Parameters:
    """The robot file: the nominal robot, loop timing, default weights, friction."""

    robot: Robot
    timing: Timing
    weights: Weights
    friction: Friction


_SECTIONS = ("robot", "timing", "weights", "friction")


def parameters_from_dict(data: dict[str, Any]) -> Parameters:
    """Build Parameters from the TOML's table layout (see tloc_core/data/doggy.toml)."""
    if unknown := sorted(set(data) - set(_SECTIONS)):
        raise ValueError(f"{unknown[0]}: unknown section; expected some of {list(_SECTIONS)} (goals and experiments "
                         "are scenarios: scenarios/*.toml)")
    robot_table = dict(data["robot"])
    bodies = tuple(Body(**b) for b in robot_table.pop("bodies"))
    robot = Robot(bodies=bodies, **robot_table)  # type: ignore[arg-type]
    weights = Weights(**data.get("weights", {}))
    return Parameters(
        robot=robot,
        timing=Timing(**data.get("timing", {})),
        weights=weights,
        friction=Friction(**data.get("friction", {})),
    )


def read_toml(path: str | Path | None, packaged: str) -> dict[str, Any]:
    """The tables of a TOML file; ``None`` reads the packaged ``tloc_core/data/<packaged>``."""
    if path is None:
        text = resources.files("tloc_core").joinpath(f"data/{packaged}").read_text(encoding="utf-8")
    else:
        text = Path(path).read_text(encoding="utf-8")
    return tomllib.loads(text)


def load_parameters(path: str | Path | None = None) -> Parameters:
    """Load a parameter file; ``None`` loads the packaged reference robot."""
    return parameters_from_dict(read_toml(path, "doggy.toml"))


@functools.cache
def default_parameters() -> Parameters:
    """The packaged reference robot (parsed once; the objects are immutable)."""
    return load_parameters()
