"""The outgoing flight and the inverse rebound.

The impact law and the flight are written out here as independent twins (reference-ball.md), so the
round trip shares no code with tloc_core.rebound: solve for the bat, apply the impact, the ball leaves
with v_out, and its flight passes through the target.
"""

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tloc_core.ball import Ball, default_ball_world, flight_path
from tloc_core.camera import camera_frame
from tloc_core.impact import effective_mass_kg
from tloc_core.kinematics import f_kin
from tloc_core.rebound import (
    ReboundSettings,
    bat_velocity,
    first_reach_time,
    forecast_configuration,
    inverse_rebound,
    lowest_speed_arc,
    shoot,
)
from tloc_core.schedule import GainSchedule
from tloc_core.throws import random_throw
from tloc_core.tracker import tracker_update

WORLD = default_ball_world()
BALL = WORLD.ball
RHO = 0.105 + 0.20
E, M_BALL = 0.6, 0.27
K_DRAG = 0.5 * 1.2 * 0.47 * math.pi * 0.105**2 / 0.27
# Release states (b, ḃ) of throws the generator made (seed 7, rounded): playable lobs onto the sphere.
PLAYABLE = [
    (3.51, -0.165, 1.503, -2.551, 0.133, 5.973),
    (3.071, 0.045, 1.48, -3.568, -0.328, 5.488),
    (3.646, -1.049, 1.69, -2.883, 0.959, 4.967),
    (4.748, 0.487, 1.279, -3.871, -0.586, 6.831),
]


def _twin_flight(s0, t_end, **kw):
    def rhs(_t, s):
        v = s[3:]
        return np.concatenate([v, [0.0, 0.0, -9.81] - K_DRAG * np.linalg.norm(v) * v])
    return solve_ivp(rhs, (0.0, t_end), s0, method="DOP853", rtol=1e-12, atol=1e-12, **kw)


def _twin_impact(v_ball, v_bat, n, m_eff):
    """reference-ball.md: j = −(1 + e)(v_ball − v_bat)·n / (1/m_b + 1/m_eff); v_ball + (j/m_b) n."""
    v_rel = (v_ball - v_bat) @ n
    assert v_rel < 0.0, "approaching"
    j = -(1.0 + E) * v_rel / (1.0 / M_BALL + 1.0 / m_eff)
    return v_ball + j / M_BALL * n


def _closest_distance(s0, target, t_end):
    """Smallest distance of the twin flight from s0 to target over [0, t_end], resolved by a dense output."""
    sol = _twin_flight(s0, t_end, dense_output=True)
    t = np.linspace(0.0, t_end, 20001)
    i = int(np.argmin(np.linalg.norm(sol.sol(t)[:3].T - target, axis=1)))
    fine = np.linspace(t[max(i - 1, 0)], t[min(i + 1, len(t) - 1)], 2001)
    return float(np.min(np.linalg.norm(sol.sol(fine)[:3].T - target, axis=1)))


@pytest.fixture(scope="module")
def intercepts(robot, model):
    return [inverse_rebound(np.array(s), 0.0, np.array(s[:3]), world=WORLD, robot=robot, model=model)
            for s in PLAYABLE]


def test_lowest_speed_arc_passes_the_target_and_is_the_slowest():
    b0, target = np.array([0.6, 0.1, 2.0]), np.array([4.0, -0.8, 1.5])
    arc = lowest_speed_arc(BALL, b0, target)
    end = _twin_flight(np.concatenate([b0, arc.velocity_mps]), arc.flight_time_s).y[:3, -1]
    assert np.linalg.norm(end - target) < 1e-6  # the solver's tolerance (measured 1.5e-7 m)
    speed = np.linalg.norm(arc.velocity_mps)
    for tau in arc.flight_time_s * np.array([0.97, 0.995, 1.005, 1.03]):
        v = shoot(BALL, b0, target, tau, arc.velocity_mps)[0]
        assert np.linalg.norm(v) > speed
    # ‖v₀(τ)‖² is flat at the optimum: its central difference over ±1 ms is second order small.
    v_minus, v_plus = (shoot(BALL, b0, target, arc.flight_time_s + d, arc.velocity_mps)[0] for d in (-1e-3, 1e-3))
    assert abs(v_plus @ v_plus - v_minus @ v_minus) / 2e-3 < 1e-5 * speed**2  # measured 3.4e-6


def test_launch_velocity_along_the_family_of_flight_times():
    """dv₀/dτ = −Φ_bv⁻¹ ḃ(τ), the derivative the arc's optimality condition uses, against central differences."""
    b0, target, tau, d = np.array([0.6, 0.1, 2.0]), np.array([4.0, -0.8, 1.5]), 0.81, 1e-5  # 41 RK4 steps at ±d
    v, s, Phi = shoot(BALL, b0, target, tau, np.zeros(3), settings=ReboundSettings(target_tolerance_m=1e-12))
    v_plus, v_minus = (shoot(BALL, b0, target, tau + e, v, settings=ReboundSettings(target_tolerance_m=1e-12))[0]
                       for e in (d, -d))
    fd = (v_plus - v_minus) / (2 * d)
    np.testing.assert_allclose(-np.linalg.solve(Phi[:3, 3:], s[3:]), fd, atol=5e-8)  # measured 1.5e-8 m/s²


def test_lowest_speed_arc_without_drag_is_the_classical_one():
    """No drag: v² = g (Δz + √(D² + Δz²)) and the launch and arrival velocities are perpendicular."""
    vacuum = dataclasses.replace(BALL, air_density_kgpm3=1e-12)
    b0, target = np.array([0.5, 0.0, 2.0]), np.array([3.0, 2.0, 1.2])
    arc = lowest_speed_arc(vacuum, b0, target)
    D, dz = np.linalg.norm((target - b0)[:2]), (target - b0)[2]
    assert np.linalg.norm(arc.velocity_mps) ** 2 == pytest.approx(9.81 * (dz + math.hypot(D, dz)), rel=1e-12)
    v_end = arc.velocity_mps + np.array([0.0, 0.0, -9.81]) * arc.flight_time_s
    assert abs(arc.velocity_mps @ v_end) < 1e-10  # measured 2e-12 m²/s²


def test_shoot_is_newton_on_the_flight():
    b0, target, tau = np.array([4.0, 0.0, 1.5]), np.array([0.0, 0.2, 2.2]), 0.9
    v, s, _ = shoot(BALL, b0, target, tau, np.zeros(3))
    np.testing.assert_allclose(_twin_flight(np.concatenate([b0, v]), tau).y[:3, -1], target, atol=1e-6)
    np.testing.assert_array_equal(s[3:], flight_path(BALL, np.concatenate([b0, v]), tau / 45, 45)[-1, 3:])


def test_first_reach_time_of_a_straight_line():
    """No gravity, no drag: the ball flies straight, and the sphere crossing is a quadratic's smaller root."""
    straight = Ball(0.105, 0.27, (0.0, 0.0, 0.0), 1e-12, 0.47)
    s0, centre, radius = np.array([3.0, 0.4, 1.3, -5.0, 0.0, 0.5]), np.array([0.0, 0.0, 1.0]), 0.9
    offset = np.array([0.1, -0.05, 0.2])
    settings = ReboundSettings()
    path = flight_path(straight, s0, settings.sample_s, 400)
    t = first_reach_time(path, 2.0, offset_m=offset, centre_m=centre, radius_m=radius)
    r, v = s0[:3] - offset - centre, s0[3:]
    a, b, c = v @ v, 2 * r @ v, r @ r - radius**2
    assert t - 2.0 == pytest.approx((-b - math.sqrt(b * b - 4 * a * c)) / (2 * a), abs=1e-9)
    assert first_reach_time(path, 0.0, offset_m=np.array([0.0, 3.0, 0.0]), centre_m=centre,
                            radius_m=radius) is None
    assert math.isnan(first_reach_time(path, 0.0, offset_m=np.zeros(3), centre_m=s0[:3], radius_m=1.0))


def test_bat_velocity_is_the_smallest_tangent_one():
    rng = np.random.default_rng(1)
    for _ in range(20):
        n, radial = (x / np.linalg.norm(x) for x in rng.normal(size=(2, 3)))
        v = bat_velocity(n=n, radial=radial, normal_speed_mps=2.5)
        assert abs(v @ radial) < 1e-12 and v @ n == pytest.approx(2.5)
        # Every other tangent velocity with the same normal speed: v + α w, w ⊥ radial and ⊥ n.
        w = np.cross(radial, n)
        w /= np.linalg.norm(w)
        assert np.all(np.linalg.norm(v + np.outer([-1.0, -0.1, 0.1, 1.0], w), axis=1) > np.linalg.norm(v))


def test_round_trip_the_impact_returns_the_ball_to_the_target(intercepts, robot, model):
    for s0, hit in zip(PLAYABLE, intercepts, strict=True):
        assert hit.playable, hit.reason
        target = np.array(s0[:3])
        # Geometry: p on the workspace sphere, the ball touching the bat, v tangent, n ∥ v_out − v_in.
        assert np.linalg.norm(hit.p_m - robot.pivot_m) == pytest.approx(0.9, abs=1e-9)
        assert np.linalg.norm(hit.ball_m - hit.p_m) == pytest.approx(RHO, abs=1e-12)
        np.testing.assert_allclose((hit.ball_m - hit.p_m) / RHO, hit.n, atol=1e-12)
        assert abs(hit.v_mps @ (hit.p_m - robot.pivot_m)) < 1e-9
        delta = hit.ball_velocity_out_mps - hit.ball_velocity_in_mps
        np.testing.assert_allclose(delta / np.linalg.norm(delta), hit.n, atol=1e-6)  # the fixed point's tolerance
        # The ball's predicted state at T is the twin flight's.
        before = _twin_flight(np.array(s0), hit.T_s).y[:, -1]
        np.testing.assert_allclose(before[:3], hit.ball_m, atol=5e-11)  # measured 1.2e-11
        np.testing.assert_allclose(before[3:], hit.ball_velocity_in_mps, atol=5e-11)
        # m_eff at the least-motion configuration of p from upright.
        np.testing.assert_allclose(f_kin(robot, hit.q_rad), hit.p_m, atol=1e-12)
        assert hit.effective_mass_kg == effective_mass_kg(robot, model, hit.q_rad, hit.n)
        # The impact with the planned bat velocity sends the ball off with v_out ...
        after = _twin_impact(before[3:], hit.v_mps, hit.n, hit.effective_mass_kg)
        np.testing.assert_allclose(after, hit.ball_velocity_out_mps, atol=1e-6)  # measured 1.1e-7 m/s
        # ... and its flight passes the target within the solver's tolerances.
        miss = _closest_distance(np.concatenate([before[:3], after]), target, hit.flight_time_s + 0.1)
        assert miss < 1e-6, miss  # the arc's tolerance; measured 1.5e-7 m


def test_T_is_the_first_intersection(intercepts, robot):
    for s0, hit in zip(PLAYABLE, intercepts, strict=True):
        t = np.linspace(0.0, hit.T_s, 4001)[:-1]
        b = _twin_flight(np.array(s0), hit.T_s, t_eval=t).y[:3].T
        assert np.all(np.linalg.norm(b - RHO * hit.n - robot.pivot_m, axis=1) > 0.9)


def test_the_fixed_point_is_one(intercepts, robot, model):
    """At the answer, the lowest-speed arc from b(T) gives n again, and n gives T again."""
    for s0, hit in zip(PLAYABLE, intercepts, strict=True):
        arc = lowest_speed_arc(BALL, hit.ball_m, np.array(s0[:3]))
        delta = arc.velocity_mps - hit.ball_velocity_in_mps
        np.testing.assert_allclose(delta / np.linalg.norm(delta), hit.n, atol=1e-6)
        path = flight_path(BALL, np.array(s0), 0.005, 400)
        T = first_reach_time(path, 0.0, offset_m=RHO * hit.n, centre_m=robot.pivot_m, radius_m=0.9)
        assert T == pytest.approx(hit.T_s, abs=1e-9)
        assert 2 <= hit.iterations <= 6  # measured 3-4 secant turns from the radial start


def test_warm_start_from_the_previous_intercept(intercepts, robot, model):
    """The same flight 50 ms later: from the previous frame's n and arc one turn confirms the same hit."""
    for s0, hit in zip(PLAYABLE, intercepts, strict=True):
        later = _twin_flight(np.array(s0), 0.05).y[:, -1]
        cold = inverse_rebound(later, 0.05, np.array(s0[:3]), world=WORLD, robot=robot, model=model)
        warm = inverse_rebound(later, 0.05, np.array(s0[:3]), world=WORLD, robot=robot, model=model, previous=hit)
        assert warm.iterations == 1 < cold.iterations
        assert warm.T_s == pytest.approx(cold.T_s, abs=1e-8)  # measured 2.7e-9 s
        np.testing.assert_allclose(warm.v_mps, cold.v_mps, atol=1e-6)  # measured 1.9e-7 m/s


def test_a_warm_start_from_another_throws_intercept_finds_the_same_hit(intercepts, robot, model):
    for s0, hit in zip(PLAYABLE, intercepts, strict=True):
        for other in intercepts:
            again = inverse_rebound(np.array(s0), 0.0, np.array(s0[:3]), world=WORLD, robot=robot, model=model,
                                    previous=other)
            assert again.playable and again.T_s == pytest.approx(hit.T_s, abs=2e-8)  # measured 6e-9 s


def test_a_late_estimate_inside_the_reach_shell_finds_the_same_hit(intercepts, robot, model):
    """A frame after the ball entered the reach shell but before T: the cold start seeds from where it is."""
    for s0, hit in zip(PLAYABLE, intercepts, strict=True):
        path = flight_path(BALL, np.array(s0), 1e-3, round(hit.T_s / 1e-3))
        inside = np.flatnonzero(np.linalg.norm(path[:, :3] - robot.pivot_m, axis=1) < 0.9 + RHO)
        late = int(inside[0]) + (round(hit.T_s / 1e-3) - int(inside[0])) // 2
        again = inverse_rebound(path[late], late * 1e-3, np.array(s0[:3]), world=WORLD, robot=robot, model=model)
        assert again.playable and again.T_s == pytest.approx(hit.T_s, abs=1e-10)  # measured 3.5e-12 s
        np.testing.assert_allclose(again.v_mps, hit.v_mps, atol=1e-9)  # measured 8e-11 m/s


def test_forecast_configuration_sets_the_effective_mass(intercepts, robot, model):
    """A forecast q(T) is used as given; as it approaches the inverse kinematics of p, m_eff and v follow."""
    hit = intercepts[0]
    s0 = np.array(PLAYABLE[0])
    previous = None
    for shift in (0.2, 0.05, 0.0):
        q = hit.q_rad + np.array([shift, -shift, shift])
        forecast = inverse_rebound(s0, 0.0, s0[:3], world=WORLD, robot=robot, model=model, q_at_T=q)
        np.testing.assert_array_equal(forecast.q_rad, q)
        assert forecast.effective_mass_kg == effective_mass_kg(robot, model, q, forecast.n)
        error = abs(forecast.effective_mass_kg - hit.effective_mass_kg)
        assert previous is None or error < previous
        previous = error
    assert previous == 0.0
    np.testing.assert_array_equal(forecast.v_mps, hit.v_mps)


def test_refinement_from_noisy_frames_converges_to_the_true_intercept(robot, model):
    """The tracker's estimate at every frame, warm-started from the last intercept: T, p and v approach the
    intercept of the true flight as frames come in (medians over 15 generated throws, default camera)."""
    rng = np.random.default_rng(3)
    errors = []
    for ball_id in range(15):
        draw = random_throw(rng, ball_id=ball_id, release_time_s=0.0, world=WORLD, robot=robot, model=model)
        true, dt = draw.intercept, WORLD.camera.frame_period_s
        frames = int(true.T_s / dt)
        truth = flight_path(BALL, draw.throw.state, dt, frames)
        track, hit, row = None, None, []
        for k in range(frames + 1):
            frame = camera_frame(WORLD.camera, truth[k, :3], time_s=k * dt, ball_id=ball_id, rng=rng)
            track, _ = tracker_update(track, frame, world=WORLD)
            if track is not None and track.initialised:
                hit = inverse_rebound(track.state, track.time_s, draw.throw.target_m, world=WORLD, robot=robot,
                                      model=model, previous=hit)
                row.append((abs(hit.T_s - true.T_s), np.linalg.norm(hit.p_m - true.p_m),
                            np.linalg.norm(hit.v_mps - true.v_mps)))
        errors.append(row[-12:])  # aligned on the last frame before the hit
    T, p, v = np.nanmedian(np.array(errors), axis=0).T
    # Measured: 5.5 ms, 17 mm, 0.10 m/s twelve frames before the hit; 0.5 ms, 4 mm, 0.018 m/s at the last frame.
    assert T[-1] < 1.5e-3 and p[-1] < 0.012 and v[-1] < 0.05
    assert T[-3:].mean() < 0.4 * T[:3].mean() and p[-3:].mean() < 0.4 * p[:3].mean()
    assert v[-3:].mean() < 0.4 * v[:3].mean()


def test_forecast_configuration_reads_the_schedule_at_T():
    forecast = np.zeros((11, 12))
    forecast[:, :3] = np.arange(11)[:, None] * [1.0, 2.0, 3.0]
    schedule = GainSchedule(1, 100, np.zeros((10, 3, 13)), forecast)
    np.testing.assert_array_equal(forecast_configuration(schedule, 0.1034, tick_s=1e-3), [3.0, 6.0, 9.0])
    np.testing.assert_array_equal(forecast_configuration(schedule, 0.2, tick_s=1e-3), [10.0, 20.0, 30.0])
    assert forecast_configuration(schedule, 0.0994, tick_s=1e-3) is None


def _unplayable(robot, model, s0):
    hit = inverse_rebound(np.array(s0), 0.0, np.array([4.0, 0.0, 1.5]), world=WORLD, robot=robot, model=model)
    assert not hit.playable
    return hit


def test_unplayable_throws_say_why(robot, model):
    # Past the robot: the flight never comes within reach.
    assert "does not come within reach" in _unplayable(robot, model, (4.0, 2.5, 1.5, -5.0, 0.0, 3.0)).reason
    # Leaving the robot from inside the reach shell (as after the hit): too late.
    assert "too late" in _unplayable(robot, model, (0.3, 0.0, 2.0, 3.0, 0.0, 1.0)).reason
    # Lands first: it hits the ground before the robot.
    assert "does not come within reach" in _unplayable(robot, model, (4.0, 0.0, 0.3, -2.0, 0.0, 0.0)).reason
    # A fast, flat throw at the front of the sphere at the height where the normal is radial (head-on);
    # 8 cm lower the normal is 5° off radial and the tangential speed too high; 40 cm lower it is playable.
    assert "head-on: the normal is 0.2°" in _unplayable(robot, model, (4.0, 0.0, 1.48, -12.0, 0.0, 1.0)).reason
    too_fast = _unplayable(robot, model, (4.0, 0.0, 1.40, -12.0, 0.0, 1.0))
    assert "bat speed of 8.36 m/s > 6.0 m/s" in too_fast.reason and too_fast.bat_speed_mps > 6.0
    low = inverse_rebound(np.array([4.0, 0.0, 1.08, -12.0, 0.0, 1.0]), 0.0, np.array([4.0, 0.0, 1.5]), world=WORLD,
                          robot=robot, model=model)
    assert low.playable and low.bat_speed_mps < 0.5  # the fast ball bounces back off a nearly resting bat


def test_bad_input_is_named(robot, model):
    with pytest.raises(ValueError, match="target_m"):
        inverse_rebound(np.array(PLAYABLE[0]), 0.0, np.array([1.0, np.nan, 0.0]), world=WORLD, robot=robot,
                        model=model)
    with pytest.raises(ValueError, match="state"):
        inverse_rebound(np.zeros(5), 0.0, np.ones(3), world=WORLD, robot=robot, model=model)
    with pytest.raises(ValueError, match="ReboundSettings.sample_s"):
        ReboundSettings(sample_s=-1.0)
