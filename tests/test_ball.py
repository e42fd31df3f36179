"""The ball world's defaults equal the reference table (../shared/reference-ball.md); the flight model
against an independent fine integration and its Jacobian against finite differences.

The numbers below are a copy of that table, typed in by hand; the project never reads ../shared at run time.
"""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tloc_core.ball import Camera, default_ball_world, flight_jacobian, flight_path, flight_rhs, flight_step, flight_transition

REFERENCE = {
    "ball": {"radius_m": 0.105, "mass_kg": 0.27, "gravity_mps2": (0, 0, -9.81), "air_density_kgpm3": 1.2,
             "drag_coefficient": 0.47, "ground_height_m": 0.0},
    "contact": {"bat_radius_m": 0.20, "restitution": 0.6},
    "camera": {"position_m": (0.10, 0, 1.60), "frame_period_s": 0.050, "sigma_across_m": 0.003,
               "sigma_along_at_1m_m": 0.003, "miss_probability": 0.05},
    "players": {"thrower_x_m": (3, 5), "thrower_y_m": (-1.5, 1.5), "release_height_m": (1.2, 1.8),
                "reach_time_s": (0.7, 1.2), "max_bat_speed_mps": 6.0, "target_height_m": (1.2, 1.8),
                "target_distance_m": (2, 5)},
}


def test_defaults_match_reference():
    world = default_ball_world()
    for section, fields in REFERENCE.items():
        for name, expected in fields.items():
            np.testing.assert_array_equal(getattr(getattr(world, section), name), expected, err_msg=f"{section}.{name}")


def test_drag_factor_is_half_rho_cd_area_over_mass():
    ball = default_ball_world().ball
    assert ball.drag_per_mass_1pm == pytest.approx(0.5 * 1.2 * 0.47 * math.pi * 0.105**2 / 0.27, rel=1e-15)


def _twin_rhs(_t, s):
    """The drag-ballistic model written out independently of tloc_core.ball."""
    v = s[3:]
    k = 0.5 * 1.2 * 0.47 * math.pi * 0.105**2 / 0.27
    return np.concatenate([v, np.array([0.0, 0.0, -9.81]) - k * np.linalg.norm(v) * v])


@pytest.mark.parametrize("s0", [(4.0, 0.5, 1.5, -6.0, -0.5, 3.0), (3.0, -1.2, 1.8, -4.0, 1.5, 4.5)])
def test_flight_matches_fine_scipy_integration(s0):
    ball = default_ball_world().ball
    s0 = np.asarray(s0)
    path = flight_path(ball, s0, 1e-3, 1000)
    fine = solve_ivp(_twin_rhs, (0.0, 1.0), s0, method="DOP853", rtol=1e-12, atol=1e-12, t_eval=[0.5, 1.0])
    np.testing.assert_allclose(path[[500, 1000]], fine.y.T, atol=1e-10)
    np.testing.assert_array_equal(flight_step(ball, s0, 1e-3), path[1])


def test_rhs_and_jacobian():
    ball = default_ball_world().ball
    rng = np.random.default_rng(3)
    for s in rng.normal(size=(10, 6)) * 4.0:
        np.testing.assert_allclose(flight_rhs(ball, s), _twin_rhs(0.0, s), rtol=1e-14)
        J = flight_jacobian(ball, s)
        h = 1e-6
        fd = np.stack([(flight_rhs(ball, s + h * e) - flight_rhs(ball, s - h * e)) / (2 * h) for e in np.eye(6)], 1)
        np.testing.assert_allclose(J, fd, atol=1e-8)
    np.testing.assert_array_equal(flight_jacobian(ball, np.zeros(6))[3:, 3:], 0.0)


def test_drag_only_removes_energy():
    ball = default_ball_world().ball
    path = flight_path(ball, np.array([4.0, 0.0, 1.5, -8.0, 0.0, 4.0]), 1e-3, 800)
    energy = 0.5 * (path[:, 3:] ** 2).sum(1) + 9.81 * path[:, 2]
    assert np.all(np.diff(energy) < 0.0)


@pytest.mark.parametrize("substeps", [1, 5, 40])
def test_transition_is_the_derivative_of_the_rk4_flight(substeps):
    """Φ against central differences of the same RK4 map; the state is flight_step's."""
    ball = default_ball_world().ball
    s0, dt, h = np.array([4.0, 0.5, 1.5, -6.0, -0.5, 3.0]), 0.8, 1e-6
    s, Phi = flight_transition(ball, s0, dt, substeps=substeps)
    np.testing.assert_allclose(s, flight_step(ball, s0, dt, substeps=substeps), rtol=0, atol=1e-14)
    fd = np.stack([(flight_step(ball, s0 + h * e, dt, substeps=substeps)
                    - flight_step(ball, s0 - h * e, dt, substeps=substeps)) / (2 * h) for e in np.eye(6)], 1)
    np.testing.assert_allclose(Phi, fd, rtol=0, atol=3e-9)  # measured 1e-9: the differences' rounding


def test_transition_backwards_inverts_and_obeys_liouville():
    """Flying back over −dt undoes the flight and Φ(−dt) = Φ(dt)⁻¹; det Φ = exp(∫ tr ∂f/∂s dt) = exp(−4k·arc length)."""
    ball = default_ball_world().ball
    s0, dt = np.array([3.0, -1.2, 1.8, -4.0, 1.5, 4.5]), 0.9
    s1, Phi = flight_transition(ball, s0, dt, substeps=900)
    s_back, Phi_back = flight_transition(ball, s1, -dt, substeps=900)
    np.testing.assert_allclose(s_back, s0, atol=1e-14)
    np.testing.assert_allclose(Phi_back @ Phi, np.eye(6), atol=1e-13)
    path = flight_path(ball, s0, 1e-4, 9000)
    length = np.sum(np.linalg.norm(np.diff(path[:, :3], axis=0), axis=1))
    assert np.linalg.det(Phi) == pytest.approx(math.exp(-4.0 * ball.drag_per_mass_1pm * length), rel=3e-9)  # measured 9e-10


def test_bad_input_is_named():
    ball = default_ball_world().ball
    with pytest.raises(ValueError, match="expected shape"):
        flight_step(ball, np.zeros(5), 1e-3)
    with pytest.raises(ValueError, match="finite"):
        flight_step(ball, np.array([0, 0, np.nan, 0, 0, 0]), 1e-3)
    with pytest.raises(ValueError, match="substeps"):
        flight_transition(ball, np.ones(6), 1e-3, substeps=0)
    with pytest.raises(ValueError, match="camera.miss_probability"):
        Camera((0, 0, 0), 0.05, 0.0, 0.0, 1.0)
    assert default_ball_world().camera.perfect().sigma_across_m == 0.0
