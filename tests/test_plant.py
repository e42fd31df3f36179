"""The plant's fixed-step integration against a much finer adaptive one, and its extras."""

import pickle

import numpy as np
import pytest
from conftest import random_state
from scipy.integrate import solve_ivp

from tloc_core.dynamics import f_dyn
from tloc_core.kinematics import f_kin as _f_kin
from tloc_core.kinematics import f_vel as _f_vel
from tloc_core.plant import (
    DEFAULT_SUBSTEPS,
    FRICTION_SUBSTEPS,
    Plant,
    bat_motion,
    friction_torque,
    perturbed_robot,
    plant_rhs,
    plant_step,
    simulate_policy,
)


def _reference(plant, x0, us, taus, dt):
    """DOP853 at rtol 1e-12, restarted at every tick because u jumps there."""
    x = x0.copy()
    for u, tau in zip(us, taus, strict=True):
        x = solve_ivp(lambda t, s, u=u, tau=tau: plant_rhs(plant, s, u, tau), (0, dt), x, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
    return x


@pytest.mark.parametrize("with_friction", [False, True])
def test_integration_error_against_fine_reference(robot, params, rng, with_friction):
    """The default RK4 substeps over 100 ms of random held torques; the measured error is in docs/model-and-verification.md."""
    plant = Plant.from_robot(robot, friction=params.friction if with_friction else None)
    dt, ticks = 1e-3, 100
    us = rng.uniform(-40, 40, (ticks, 3))
    taus = np.where(np.arange(ticks)[:, None] >= 40, np.array([10.0, 0.0, 2.0]), 0.0)
    x0 = random_state(rng)
    x = x0.copy()
    for u, tau in zip(us, taus, strict=True):
        x = plant_step(plant, x, u, tau, dt)
    ref = _reference(plant, x0, us, taus, dt)
    err = np.abs(x - ref)
    angle_bound, speed_bound = (1e-5, 1e-3) if with_friction else (1e-8, 1e-6)  # rad, rad/s
    assert err[[0, 1, 2, 6, 7, 8]].max() < angle_bound
    assert err[[3, 4, 5, 9, 10, 11]].max() < speed_bound


def test_nominal_rhs_is_the_model(robot, rng):
    plant = Plant.from_robot(robot)
    x, u = random_state(rng), rng.normal(size=3)
    np.testing.assert_array_equal(plant_rhs(plant, x, u), f_dyn(plant.model, x, u))
    # The disturbance adds to u on the motor equation.
    np.testing.assert_allclose(plant_rhs(plant, x, u, np.array([1.0, 2, 3])), f_dyn(plant.model, x, u + [1, 2, 3]))


def test_friction_formula(params):
    f = params.friction
    assert friction_torque(f, np.array([0.0]))[0] == 0.0
    assert friction_torque(f, np.array([1e-3]))[0] == pytest.approx(-5.0 * np.tanh(0.1), rel=1e-4)  # static level
    assert friction_torque(f, np.array([-10.0]))[0] == pytest.approx(4.0)  # Coulomb, opposing motion
    plant = Plant.from_robot(params.robot, friction=f)
    x = np.zeros(12)
    x[9:] = [0.05, -1.0, 3.0]
    expected = f_dyn(plant.model, x, np.zeros(3), friction_torque(f, x[9:]))
    np.testing.assert_allclose(plant_rhs(plant, x, np.zeros(3)), expected)


def test_perturbed_robot(robot):
    p = perturbed_robot(robot, B_scale=[1.1, 1, 0.9], K_scale=[0.9, 1, 1.1], D=[1, 2, 3])
    np.testing.assert_allclose(p.motor_inertia_kgm2, [0.055, 0.05, 0.045])
    np.testing.assert_allclose(p.stiffness_nm_per_rad, [1350, 1500, 1650])
    np.testing.assert_allclose(p.damping_nms_per_rad, [1, 2, 3])
    np.testing.assert_array_equal(robot.damping_nms_per_rad, 0.0)  # the original is untouched


def test_simulate_policy_equals_stepping(robot, rng):
    plant = Plant.from_robot(robot)
    gains = rng.normal(scale=0.5, size=(20, 3, 13))
    x0 = random_state(rng)
    xs, us = simulate_policy(plant, x0, gains, None, 1e-3)
    x = x0.copy()
    for n in range(20):
        u = gains[n, :, :12] @ x + gains[n, :, 12]
        np.testing.assert_allclose(us[n], u, rtol=1e-13, atol=1e-13)
        x = plant_step(plant, x, u, None, 1e-3)
        np.testing.assert_allclose(xs[n + 1], x, rtol=1e-13, atol=1e-13)


def test_default_substeps_follow_friction(robot, params):
    assert Plant.from_robot(robot).substeps == DEFAULT_SUBSTEPS
    assert Plant.from_robot(robot, friction=params.friction).substeps == FRICTION_SUBSTEPS
    assert Plant.from_robot(robot, friction=params.friction, substeps=3).substeps == 3


@pytest.mark.parametrize(
    "x, u, tau, dt, message",
    [
        (np.zeros(11), np.zeros(3), None, 1e-3, r"x: expected shape \(12,\), got \(11,\)"),
        (np.zeros(12), np.zeros(2), None, 1e-3, r"u: expected shape \(3,\)"),
        (np.zeros(12), np.array([0, np.nan, 0]), None, 1e-3, "u: expected finite"),
        (np.zeros(12), np.zeros(3), np.zeros(2), 1e-3, "tau_dist: expected shape"),
        (np.zeros(12), np.zeros(3), None, 0.0, "dt: expected a positive"),
    ],
)
def test_bad_step_inputs(robot, x, u, tau, dt, message):
    with pytest.raises(ValueError, match=message):
        plant_step(Plant.from_robot(robot), x, u, tau, dt)


def test_bat_motion_equals_kinematics(robot, rng):
    for _ in range(10):
        x = random_state(rng)
        p, v = bat_motion(robot, x)
        np.testing.assert_allclose(p, _f_kin(robot, x[:3]), atol=1e-14)
        np.testing.assert_allclose(v, _f_vel(robot, x[:3], x[3:6]), atol=1e-13)


def test_read_only_inputs_need_no_second_compilation(model):
    """Decoded messages hold read-only arrays; numba would compile every kernel again for them, mid-run."""
    from tloc_core import plant as P

    plant = Plant(model=model)
    x, u, d = np.zeros(12), np.ones(3), np.full(3, 0.1)
    P.plant_step(plant, x, u, d, 1e-3)
    P.simulate_policy(plant, x, np.zeros((4, 3, 13)), d, 1e-3)
    kernels = (P._rk4_kernel, P._policy_rollout_kernel)
    before = [len(k.signatures) for k in kernels]
    for a in (x, u, d):
        a.flags.writeable = False
    P.plant_step(plant, x, u, d, 1e-3)
    P.simulate_policy(plant, x, np.zeros((4, 3, 13)), d, 1e-3)
    assert [len(k.signatures) for k in kernels] == before


def test_arrays_of_compiled_kernels_take_the_1ms_fast_paths(robot):
    """numba's cached kernels hand out arrays whose dtype is an unpickled copy of float64, equal to numpy's
    but not the same object (the plant's x every tick): the 1 ms checks and State.fast treat them as float64
    (by identity alone they fell back to a copy and to the constructor, ~10 µs of a warm plant tick);
    another byte order is still converted."""
    from protocol.messages import State
    from tloc_core.checks import check_state

    unpickled = pickle.loads(pickle.dumps(np.dtype(np.float64)))
    assert unpickled is not np.dtype(np.float64)
    x = np.zeros(12, unpickled)
    x[:] = np.linspace(-1.0, 1.0, 12)
    assert x.dtype is unpickled and check_state(x) is x
    stepped = plant_step(Plant.from_robot(robot), x, np.ones(3), None, 1e-3)
    assert check_state(stepped) is stepped
    fields = {"tick": 1, "sim_time_ns": 1_000_000, "x": x, "bat_position": np.zeros(3, unpickled),
              "bat_velocity": np.ones(3, unpickled), "impacts": 0}
    assert State._LAYOUT.as_given(fields) is not None
    swapped = x.astype(">f8")
    assert check_state(swapped) is not swapped and State._LAYOUT.as_given(fields | {"x": swapped}) is None


def test_all_finite_agrees_with_isfinite_on_every_kind_of_value():
    from protocol.layout import _all_finite
    from tloc_core.checks import all_finite

    rng = np.random.default_rng(3)
    # NaNs of every sign and payload, and the finite values whose top byte is an inf's or a NaN's (from 2**1009 up)
    nans = np.array([0x7FF8000000000000, 0xFFF8000000000000, 0x7FF0000000000001, 0xFFFFFFFFFFFFFFFF], np.uint64).view(np.float64)
    specials = [0.0, -0.0, 5e-324, -1e308, 1e308, np.nan, np.inf, -np.inf, *nans, 2.0**1009, -(2.0**1009),
                np.nextafter(2.0**1009, 0.0), np.finfo(np.float64).max, -np.finfo(np.float64).max]
    for n in (1, 3, 12, 18, 64, 65, 200):
        for _ in range(50):
            a = rng.normal(size=n) * 10.0 ** rng.integers(-300, 300, size=n)
            a[rng.integers(0, n, size=rng.integers(0, 3))] = rng.choice(specials)
            expected = bool(np.isfinite(a).all())
            assert all_finite(a) == expected
            assert bool(_all_finite(a)) == expected
    with_inf = np.array([[1.0, np.inf], [2.0, 3.0]])
    unpickled = pickle.loads(pickle.dumps(np.dtype(np.float64)))  # float64 as numba's cached kernels return it
    others = [with_inf, with_inf[:, 0], with_inf.T, np.array([1.0, np.inf], np.float32), np.array([1.0, 2.0], ">f8"),
              np.array([1.0, np.nan], ">f8"), np.arange(3), np.zeros(0),
              np.array([1.0, np.nan], unpickled)]  # 2-D, strided, other dtypes and byte orders, empty, float64 unpickled
    for a in others:
        assert all_finite(a) == bool(np.isfinite(a).all()), a
