"""The simulated robot: the nonlinear flexible-joint model integrated over each 1 ms.

The plant is what the controller does not know exactly. On top of the nominal
model (Eq. 10) it can have belt damping D, deviating B, K, D (Monte Carlo,
Section 8.4), smooth motor-side friction (Section 8.3)

    τ_f(θ̇) = −(F_c + (F_s − F_c) exp(−(θ̇/v_s)²)) tanh(θ̇/ε)

and an additive disturbance torque on the motor equation (Section 8.2 c):

    B θ̈ + K(θ − q) + D(θ̇ − q̇) = u + τ_dist + τ_f(θ̇).

Integration: the firmware holds u constant over each step, so one plant step
integrates [t, t + dt) with u and τ_dist constant, by classical RK4 with a fixed
number of substeps. Fixed steps make the run deterministic and cheap (one 1 ms
step costs a few µs compiled); the substep count is chosen so that the
friction's stiff zone (slope F_c/ε on the motor inertia, λ ≈ 8000 1/s) stays
well inside RK4's stability region. tests/test_plant.py measures the error
against a much finer adaptive integration.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .checks import all_finite, check_state
from .dynamics import INPUT_DIM, STATE_DIM, Model, _add, _chain, _cross, _flexible_point, _inlined, _matvec, _scale
from .params import Friction, Robot

__all__ = ["Plant", "plant_step", "simulate_policy", "bat_motion", "plant_rhs", "friction_torque", "perturbed_robot",
           "DEFAULT_SUBSTEPS", "FRICTION_SUBSTEPS"]

# RK4 substeps per 1 ms step. Measured against DOP853 at rtol 1e-12 over 100 ms
# of random held torques (tests/test_plant.py): without friction 10 substeps
# leave 4e-10 rad and 8e-8 rad/s; friction's steep tanh (ε = 0.01 rad/s) needs
# 40 substeps for 2e-6 rad and 1e-4 rad/s (10 would leave 6e-5 rad, 3e-3 rad/s).
DEFAULT_SUBSTEPS = 10
FRICTION_SUBSTEPS = 40


@dataclass(frozen=True)
class Plant:
    """The robot as simulated.

    Attributes:
        model: the plant's true rigid-body and belt parameters (may deviate from the controller's).
        friction: motor-side friction, or None for a frictionless plant.
        substeps: RK4 substeps per plant step.
    """

    model: Model
    friction: Friction | None = None
    substeps: int = DEFAULT_SUBSTEPS
    _friction: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if int(self.substeps) < 1:
            raise ValueError(f"Plant.substeps: expected >= 1, got {self.substeps}")
        f = self.friction
        # Built once: the plant steps every 1 ms tick, where each numpy call counts (docs/performance.md).
        # Writable, as the kernels are compiled for; they only read it.
        friction = np.array([0.0, 0.0, 0.0, 1.0, 1.0]) if f is None else \
            np.array([1.0, f.static_nm, f.coulomb_nm, f.stribeck_velocity_radps, f.smoothing_velocity_radps])
        object.__setattr__(self, "_friction", friction)

    @classmethod
    def from_robot(cls, robot: Robot, *, friction: Friction | None = None, substeps: int | None = None) -> Plant:
        """The plant for a robot; substeps default to what the friction's stiffness needs."""
        if substeps is None:
            substeps = DEFAULT_SUBSTEPS if friction is None else FRICTION_SUBSTEPS
        return cls(model=Model.from_robot(robot), friction=friction, substeps=substeps)

    def _friction_array(self) -> np.ndarray:
        """(enabled, F_s, F_c, v_s, ε) for the kernel, (5,)."""
        return self._friction


def perturbed_robot(robot: Robot, *, B_scale: np.ndarray, K_scale: np.ndarray, D: np.ndarray) -> Robot:
    """The robot with B and K scaled per axis and damping D set (Monte Carlo plants, Section 8.4)."""
    return dataclasses.replace(
        robot,
        motor_inertia_kgm2=robot.motor_inertia_kgm2 * np.asarray(B_scale, dtype=float),
        stiffness_nm_per_rad=robot.stiffness_nm_per_rad * np.asarray(K_scale, dtype=float),
        damping_nms_per_rad=np.asarray(D, dtype=float),
    )


@njit(cache=True)
def _friction(thd, fr):
    """τ_f per axis as a tuple (zero when fr[0] == 0)."""
    if fr[0] == 0.0:
        return (0.0, 0.0, 0.0)
    out = [0.0, 0.0, 0.0]
    for i in range(3):
        level = fr[2] + (fr[1] - fr[2]) * np.exp(-((thd[i] / fr[3]) ** 2))
        out[i] = -level * np.tanh(thd[i] / fr[4])
    return (out[0], out[1], out[2])


@_inlined  # into each RK4 stage, as dynamics inlines its point functions
def _rhs_into(x, u, tau_dist, fr, inertia, mass_com, g, B, K, D, out):
    """ẋ of the plant at one point, written into out (12,): no allocation in the integrator loop."""
    f = _friction((x[9], x[10], x[11]), fr)
    tau = (tau_dist[0] + f[0], tau_dist[1] + f[1], tau_dist[2] + f[2])
    qd, qdd, thd, thdd, _ = _flexible_point(x, u, tau, inertia, mass_com, g, B, K, D)
    for i in range(3):
        out[i] = qd[i]
        out[3 + i] = qdd[i]
        out[6 + i] = thd[i]
        out[9 + i] = thdd[i]


@njit(cache=True)
def _rk4_into(x, u, tau_dist, dt, substeps, fr, inertia, mass_com, g, B, K, D, work):
    """Classical RK4 over [0, dt) in place on x (12,); work is (5, 12) scratch."""
    k1, k2, k3, k4, xt = work[0], work[1], work[2], work[3], work[4]
    h = dt / substeps
    for _ in range(substeps):
        _rhs_into(x, u, tau_dist, fr, inertia, mass_com, g, B, K, D, k1)
        for i in range(12):
            xt[i] = x[i] + 0.5 * h * k1[i]
        _rhs_into(xt, u, tau_dist, fr, inertia, mass_com, g, B, K, D, k2)
        for i in range(12):
            xt[i] = x[i] + 0.5 * h * k2[i]
        _rhs_into(xt, u, tau_dist, fr, inertia, mass_com, g, B, K, D, k3)
        for i in range(12):
            xt[i] = x[i] + h * k3[i]
        _rhs_into(xt, u, tau_dist, fr, inertia, mass_com, g, B, K, D, k4)
        for i in range(12):
            x[i] += (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True)
def _rk4_kernel(x0, u, tau_dist, dt, substeps, fr, inertia, mass_com, g, B, K, D):
    x = x0.copy()
    _rk4_into(x, u, tau_dist, dt, substeps, fr, inertia, mass_com, g, B, K, D, np.empty((5, 12)))
    return x


def _vector(value: object, size: int, name: str) -> np.ndarray:
    """A writable float64 copy of ``value`` with shape (size,), or a ValueError saying what came.

    Writable copies: decoded messages hold read-only arrays, and numba compiles a second specialisation
    of every kernel for those at their first call (12 ms inside an optimiser update, in the middle of a run).
    """
    a = np.array(value, dtype=np.float64)
    if a.shape != (size,):
        raise ValueError(f"{name}: expected shape ({size},), got {a.shape}")
    return a


_NO_TORQUE = np.zeros(3)  # τ_dist = None: read, never written, by the kernels


def _check_step_inputs(x: np.ndarray, u: np.ndarray, tau_dist: np.ndarray | None, dt: float):
    """Validated (x (12,), u (3,), τ_dist (3,)) as writable float64 copies (τ_dist None: the shared zero array,
    which callers only read), or a ValueError saying what came.

    This runs every 1 ms tick in the plant node, where a numpy call costs
    about ten times its warm ~1 µs: no disturbance is a shared zero array
    (the kernels only read it), and all_finite clears small arrays without one.
    """
    inputs = (_vector(x, STATE_DIM, "x"), _vector(u, INPUT_DIM, "u"),
              _NO_TORQUE if tau_dist is None else _vector(tau_dist, 3, "tau_dist"))
    for value, name in zip(inputs, ("x", "u", "tau_dist"), strict=True):
        if not all_finite(value):
            raise ValueError(f"{name}: expected finite values, got {value.tolist()}")
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt: expected a positive finite step [s], got {dt!r}")
    return inputs


def plant_step(plant: Plant, x: np.ndarray, u: np.ndarray, tau_dist: np.ndarray | None, dt: float) -> np.ndarray:
    """Integrate the plant over [t, t + dt) with u and τ_dist held constant.

    Args:
        plant: the simulated robot.
        x: state at t, (12,).
        u: commanded torque, joint side, (3,) [N m].
        tau_dist: disturbance torque added to u, (3,) [N m], or None.
        dt: step [s] (the firmware period, 1 ms).

    Returns:
        state at t + dt, (12,).
    """
    x, u, tau = _check_step_inputs(x, u, tau_dist, dt)
    m = plant.model
    return _rk4_kernel(
        x, u, tau, float(dt), int(plant.substeps), plant._friction_array(),
        m.inertia, m.mass_com, m.gravity, m.B, m.K, m.D,
    )


def plant_rhs(plant: Plant, x: np.ndarray, u: np.ndarray, tau_dist: np.ndarray | None = None) -> np.ndarray:
    """ẋ of the plant (with its friction and the disturbance), (12,); for tests and reference integrators."""
    x, u, tau = _check_step_inputs(x, u, tau_dist, 1.0)
    m = plant.model
    out = np.empty(12)
    _rhs_into(x, u, tau, plant._friction_array(), m.inertia, m.mass_com, m.gravity, m.B, m.K, m.D, out)
    return out


def friction_torque(friction: Friction, thd: np.ndarray) -> np.ndarray:
    """τ_f(θ̇) for each axis, (..., 3) [N m]."""
    thd = np.asarray(thd, dtype=float)
    level = friction.coulomb_nm + (friction.static_nm - friction.coulomb_nm) * np.exp(
        -((thd / friction.stribeck_velocity_radps) ** 2)
    )
    return -level * np.tanh(thd / friction.smoothing_velocity_radps)


@njit(cache=True)
def _policy_rollout_kernel(x0, gains, tau_dist, dt, substeps, fr, inertia, mass_com, g, B, K, D, xs, us):
    work = np.empty((5, 12))
    x = x0.copy()
    u = np.empty(3)
    xs[0, :] = x
    for n in range(gains.shape[0]):
        for i in range(3):  # u = K̄_n (x, 1)
            acc = gains[n, i, 12]
            for j in range(12):
                acc += gains[n, i, j] * x[j]
            u[i] = acc
        us[n, :] = u
        _rk4_into(x, u, tau_dist, dt, substeps, fr, inertia, mass_com, g, B, K, D, work)
        xs[n + 1, :] = x


def simulate_policy(
    plant: Plant, x0: np.ndarray, gains: np.ndarray, tau_dist: np.ndarray | None, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop rollout of a gain schedule: u_n = K̄_n (x_n, 1) held over each step.

    Args:
        plant: the model to integrate.
        x0: start state, (12,).
        gains: K̄_n, (N, 3, 13).
        tau_dist: constant extra motor torque over the whole rollout, (3,) [N m], or None.
        dt: step [s].

    Returns:
        (x (N + 1, 12), u (N, 3)).
    """
    x0, _, tau = _check_step_inputs(x0, np.zeros(3), tau_dist, dt)
    gains = np.ascontiguousarray(gains, dtype=float)
    if gains.ndim != 3 or gains.shape[1:] != (3, 13):
        raise ValueError(f"gains: expected shape (N, 3, 13), got {gains.shape}")
    N = gains.shape[0]
    xs, us = np.empty((N + 1, 12)), np.empty((N, 3))
    m = plant.model
    _policy_rollout_kernel(
        x0, gains, tau, float(dt), int(plant.substeps), plant._friction_array(),
        m.inertia, m.mass_com, m.gravity, m.B, m.K, m.D, xs, us,
    )
    return xs, us


@njit(cache=True)
def _bat_kernel(x, pivot, offset, out):
    R1, R2, R3, a1, a2, a3 = _chain(x[0], x[1], x[2])
    r = _matvec(R3, (offset[0], offset[1], offset[2]))
    w = _add(_add(_scale(a1, x[3]), _scale(a2, x[4])), _scale(a3, x[5]))
    v = _cross(w, r)
    for i in range(3):
        out[i] = pivot[i] + r[i]
        out[3 + i] = v[i]


def bat_motion(robot: Robot, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bat position (3,) [m] and velocity (3,) [m/s] at one state: f_kin and f_vel (Eq. 1, 14), compiled.

    The plant reports them on every 1 ms State; the numpy versions in
    tloc_core.kinematics cost ~60 µs per call, this one ~2 µs.
    """
    x = check_state(x)
    out = np.empty(6)
    _bat_kernel(x, robot.pivot_m, robot.bat_offset_m, out)
    return out[:3], out[3:]
