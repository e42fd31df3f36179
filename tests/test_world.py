"""The world step: bit-identical to plant_step without contact, contact and landing times against closed forms
and an independent fine integration, the hit as a disturbance of the links only, one impact per ball."""

import dataclasses
import math

import numpy as np
import pytest
from conftest import random_state
from scipy.integrate import solve_ivp

from tloc_core.ball import Ball, default_ball_world, flight_path, flight_step
from tloc_core.kinematics import f_kin
from tloc_core.plant import Plant, bat_motion, plant_rhs, plant_step
from tloc_core.world import BallPhase, World, WorldState, contact_gap_m, throw_ball, world_step

DT = 1e-3
BALL_WORLD = default_ball_world()
REACH = BALL_WORLD.ball.radius_m + BALL_WORLD.contact.bat_radius_m
UPRIGHT_BAT = np.array([0.0, 0.0, 1.9])


def straight_ball(gravity=(0.0, 0.0, 0.0), ground_height_m=0.0) -> Ball:
    """The reference ball without drag (C_d = 1e-300 gives k ≈ 1e-302 1/m), so its flight is a closed form."""
    return dataclasses.replace(BALL_WORLD.ball, drag_coefficient=1e-300, gravity_mps2=gravity,
                               ground_height_m=ground_height_m)


def make_world(robot, ball=None, plant=None) -> World:
    return World(robot=robot, plant=plant or Plant.from_robot(robot), ball=ball or BALL_WORLD.ball,
                 contact=BALL_WORLD.contact)


def run(world, state, ticks, *, start_tick=0, u=None, tau_dist=None, until=None):
    """World states at ticks start_tick … start_tick + ticks (fewer if ``until(state)`` holds)."""
    states = [state]
    for k in range(start_tick, start_tick + ticks):
        state = world_step(world, state, np.zeros(3) if u is None else u[k - start_tick], tau_dist, DT, t_s=k * DT)
        states.append(state)
        if until is not None and until(state):
            break
    return states


def thrown_at_rest(world, s0):
    return throw_ball(world, WorldState(x=np.zeros(12)), ball_id=1, ball_state=s0)


def aimed(contact_point, velocity, contact_time):
    """A straight ball that reaches ``contact_point`` at ``contact_time`` from t = 0, (6,)."""
    velocity = np.asarray(velocity, dtype=float)
    return np.concatenate([np.asarray(contact_point) - velocity * contact_time, velocity])


# ------------------------------------------------------------------ unchanged without contact

@pytest.mark.parametrize("ball_state", [None, "far", "landed"])
def test_robot_bit_identical_to_plant_step_without_contact(robot, params, rng, ball_state):
    """With friction and a disturbance; no ball, a ball flying far from the bat, a ball lying on the ground."""
    plant = Plant.from_robot(robot, friction=params.friction)
    world = make_world(robot, plant=plant)
    x0 = random_state(rng)
    state = WorldState(x=x0)
    if ball_state == "far":
        state = throw_ball(world, state, ball_id=3, ball_state=np.array([4.0, 2.0, 1.8, -3.0, 0.0, 2.0]))
    elif ball_state == "landed":
        state = WorldState(x=x0, ball_state=np.array([2.0, 1.0, 0.105, 0, 0, 0]), ball_id=2, phase=BallPhase.LANDED)
    us, tau = rng.uniform(-30, 30, (200, 3)), np.array([3.0, -1.0, 0.5])
    states = run(world, state, 200, u=us, tau_dist=tau)
    x = x0
    for k, u in enumerate(us):
        x = plant_step(plant, x, u, tau, DT)
        np.testing.assert_array_equal(states[k + 1].x, x)
    assert states[-1].phase is state.phase and states[-1].impact is None


def test_a_ball_that_misses_flies_on_as_flight_path(robot):
    """The reference ball (drag, gravity) passing 0.8 m beside the bat at rest, until it lands."""
    world = make_world(robot)
    s0 = np.array([4.0, 0.8, 1.5, -6.0, 0.0, 2.5])
    states = run(world, thrown_at_rest(world, s0), 3000, until=lambda s: s.phase is BallPhase.LANDED)
    path = flight_path(world.ball, s0, DT, len(states) - 1)
    h = world.ball.landing_height_m
    flying = [s.phase for s in states[:-1]]
    assert set(flying) == {BallPhase.FLYING} and states[-1].phase is BallPhase.LANDED
    assert min(contact_gap_m(world, np.zeros(12), s) for s in path[:-1]) > 0.4  # it really passes beside
    np.testing.assert_array_equal(np.stack([s.ball_state for s in states[:-1]]), path[:-1])
    assert path[-2, 2] > h >= path[-1, 2]
    for s in states:
        np.testing.assert_array_equal(s.x, np.zeros(12))  # upright at rest is an equilibrium: nothing moved it
    assert states[-1].impact is None


# ------------------------------------------------------------------ contact time

CONTACTS = [  # (contact normal, ball velocity [m/s], contact time [s]): straight approaches to the bat at rest
    ((0.9, 0.0, 0.435889894354), (-5.0, 0.0, 0.0), 0.1234567),
    ((0.0, -0.6, 0.8), (0.3, 8.0, -2.0), 0.0420001),
    ((0.6, 0.48, -0.64), (-15.0, -3.0, 4.0), 0.0609999),
    ((0.0, 0.0, 1.0), (0.0, 0.0, -3.0), 0.2000005),  # onto the top: along the rod, a wall
]


@pytest.mark.parametrize("normal, velocity, contact_time", CONTACTS)
def test_contact_time_of_a_straight_approach(robot, normal, velocity, contact_time):
    """No gravity and no drag, the robot at rest: the contact is at the closed-form time, inside a step."""
    world = make_world(robot, straight_ball())
    n = np.asarray(normal) / np.linalg.norm(normal)
    contact_point = UPRIGHT_BAT + REACH * n
    s0 = aimed(contact_point, velocity, contact_time)
    states = run(world, thrown_at_rest(world, s0), 400, until=lambda s: s.phase is BallPhase.HIT)
    hit = states[-1]
    assert hit.phase is BallPhase.HIT
    assert abs(hit.contact_time_s - contact_time) < 3e-14  # measured ≤ 8e-15: rounding of the aimed ball
    k = len(states) - 2  # the step [k dt, (k + 1) dt) that holds the contact
    assert k * DT < hit.contact_time_s < (k + 1) * DT
    np.testing.assert_allclose(hit.impact.ball_position_m, contact_point, atol=5e-14, rtol=0)
    np.testing.assert_allclose(hit.impact.normal, n, atol=1.5e-13, rtol=0)
    for s in states[:-1]:
        np.testing.assert_array_equal(s.x, np.zeros(12))
    # After the impact the ball flew straight on for the rest of the step with its new velocity.
    rest = (k + 1) * DT - hit.contact_time_s
    np.testing.assert_allclose(hit.ball_state[:3], contact_point + hit.impact.ball_velocity_after_mps * rest, atol=5e-14, rtol=0)
    np.testing.assert_array_equal(hit.ball_state[3:], hit.impact.ball_velocity_after_mps)


def test_contact_time_with_a_moving_robot_against_a_fine_integration(robot, rng):
    """The bat moving under held torques: the contact instant against DOP853 with an event on the same gap."""
    plant = Plant.from_robot(robot)
    world = make_world(robot, straight_ball(), plant)
    x0, u = random_state(rng), np.array([20.0, -35.0, 10.0])
    t_contact = 0.37e-3
    p_contact = f_kin(robot, plant_step(plant, x0, u, None, t_contact)[:3])
    n = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    s0 = aimed(p_contact + REACH * n, -6.0 * n + np.array([1.0, 1.0, 0.25]), t_contact)
    state = world_step(world, WorldState(x=x0, ball_state=s0, ball_id=1, phase=BallPhase.FLYING), u, None, DT, t_s=0.0)

    def gap(t, x):
        return np.linalg.norm(s0[:3] + s0[3:] * t - f_kin(robot, x[:3])) - REACH
    gap.terminal = True
    fine = solve_ivp(lambda t, x: plant_rhs(plant, x, u), (0.0, DT), x0, method="DOP853", rtol=1e-13, atol=1e-13,
                     events=gap)
    assert state.phase is BallPhase.HIT
    assert abs(state.contact_time_s - fine.t_events[0][0]) < 1e-15  # measured 1.6e-16 over 5 seeds


def test_a_graze_inside_the_step_is_found(robot):
    """A fast ball cutting 0.1 mm into the bat sphere for 0.52 ms, outside it at both ticks around."""
    world = make_world(robot, straight_ball())
    speed, depth = 30.0, 1e-4
    v = np.array([-speed, 0.0, 0.0])
    half_chord = math.sqrt(REACH**2 - (REACH - depth) ** 2)
    entry = UPRIGHT_BAT + np.array([half_chord, 0.0, REACH - depth])
    t_entry = 0.0502
    assert 0.0502 + 2 * half_chord / speed < 0.051  # the ball is out again before the tick
    states = run(world, thrown_at_rest(world, aimed(entry, v, t_entry)), 100, until=lambda s: s.phase is BallPhase.HIT)
    assert states[-1].phase is BallPhase.HIT and len(states) - 2 == 50
    assert all(contact_gap_m(world, s.x, s.ball_state) > 0 for s in states[:-1])
    assert abs(states[-1].contact_time_s - t_entry) < 1e-15


# ------------------------------------------------------------------ the hit as a disturbance

def test_the_hit_jumps_the_link_velocities_not_the_motor_side(robot):
    """Over the rest r of the step after the jump Δq̇, only the belt (D = 0) moves the motors: θ̇ ≈ (K/B) Δq̇ r²/2."""
    assert not np.any(robot.damping_nms_per_rad)
    world = make_world(robot, straight_ball())
    normal, velocity, contact_time = CONTACTS[0]
    n = np.asarray(normal) / np.linalg.norm(normal)
    states = run(world, thrown_at_rest(world, aimed(UPRIGHT_BAT + REACH * n, velocity, contact_time)), 400,
                 until=lambda s: s.phase is BallPhase.HIT)
    hit = states[-1]
    jump = hit.impact.link_velocity_jump_radps
    assert np.abs(jump).max() > 1.0  # a real disturbance: rad/s
    rest = (len(states) - 1) * DT - hit.contact_time_s
    K_over_B = robot.stiffness_nm_per_rad / robot.motor_inertia_kgm2
    np.testing.assert_allclose(hit.x[3:6], jump, rtol=1e-3, atol=1e-12)  # measured 2.7e-4
    np.testing.assert_allclose(hit.x[9:12], K_over_B * jump * rest**2 / 2, rtol=2.5e-3, atol=1e-12)  # 7.8e-4
    np.testing.assert_allclose(hit.x[6:9], K_over_B * jump * rest**3 / 6, rtol=1.5e-3, atol=1e-15)  # 4.7e-4
    # The bat was hit backwards: its velocity after is the impact's, and the robot moves on from there.
    later = run(world, hit, 50, start_tick=len(states) - 1)[-1]
    assert later.phase is BallPhase.HIT and np.abs(later.x[6:9]).max() > 1e-3


def test_one_impact_per_ball(robot):
    """A hit ball is never hit again: even overlapping and approaching the bat, the robot steps as plant_step."""
    world = make_world(robot, straight_ball())
    x0 = np.zeros(12)
    x0[4] = 2.0  # the bat swings forward (+x) into the ball
    s = np.array([0.25, 0.0, 1.9, -1.0, 0.0, 0.0])  # inside the bat sphere, coming closer
    state = WorldState(x=x0, ball_state=s, ball_id=4, phase=BallPhase.HIT)
    states = run(world, state, 20)
    x = x0
    for k in range(20):
        x = plant_step(world.plant, x, np.zeros(3), None, DT)
        np.testing.assert_array_equal(states[k + 1].x, x)
        np.testing.assert_array_equal(states[k + 1].ball_state, flight_step(world.ball, states[k].ball_state, DT))
    assert all(st.phase is BallPhase.HIT and st.impact is None for st in states)
    # The same ball while FLYING is hit at once (the step's start: it already overlaps and approaches).
    flying = world_step(world, dataclasses.replace(state, phase=BallPhase.FLYING), np.zeros(3), None, DT, t_s=0.0)
    assert flying.phase is BallPhase.HIT and flying.contact_time_s == 0.0


# ------------------------------------------------------------------ the ground

def test_a_drop_lands_at_the_closed_form_time(robot):
    """No drag: z(t) = z0 + v_z t − g t²/2 reaches r_b at the root of the quadratic; the ball then lies still."""
    world = make_world(robot, straight_ball(gravity=(0.0, 0.0, -9.81)))
    s0 = np.array([3.0, 0.5, 1.5, -1.0, 0.0, 2.0])
    g, h = 9.81, world.ball.landing_height_m
    t_land = (s0[5] + math.sqrt(s0[5] ** 2 + 2 * g * (s0[2] - h))) / g
    states = run(world, thrown_at_rest(world, s0), 2000, until=lambda s: s.phase is BallPhase.LANDED)
    landed = states[-1]
    assert landed.phase is BallPhase.LANDED
    assert abs(landed.landed_time_s - t_land) < 1e-15
    assert (len(states) - 2) * DT < landed.landed_time_s < (len(states) - 1) * DT
    np.testing.assert_allclose(landed.ball_state, [3.0 - t_land, 0.5, h, 0, 0, 0], atol=2.5e-13, rtol=0)
    later = run(world, landed, 10, start_tick=len(states) - 1)
    assert all(s.phase is BallPhase.LANDED and np.array_equal(s.ball_state, landed.ball_state) for s in later)
    assert all(s.landed_time_s == landed.landed_time_s for s in later)


def test_hit_and_landing_in_one_step(robot):
    """Hit from below the bat centre, the ball is sent down onto a ground 0.1 mm below the contact height."""
    z = 1.7  # ball height; the contact normal points down and forward
    world = make_world(robot, straight_ball(ground_height_m=z - 1e-4 - BALL_WORLD.ball.radius_m))
    contact_point = np.array([math.sqrt(REACH**2 - (z - 1.9) ** 2), 0.0, z])
    t_contact = 0.1003
    states = run(world, thrown_at_rest(world, aimed(contact_point, (-5.0, 0.0, 0.0), t_contact)), 200,
                 until=lambda s: s.phase is not BallPhase.FLYING)
    done = states[-1]
    assert done.phase is BallPhase.LANDED and done.impact is not None
    assert abs(done.contact_time_s - t_contact) < 1e-15
    v_after = done.impact.ball_velocity_after_mps
    assert v_after[2] < 0
    assert abs(done.landed_time_s - (t_contact + 1e-4 / -v_after[2])) < 1e-15
    assert done.landed_time_s < (len(states) - 1) * DT
    np.testing.assert_allclose(done.ball_state[:3], contact_point + v_after * 1e-4 / -v_after[2], atol=1e-14, rtol=0)


def test_a_ball_on_the_ground_is_not_hit_later_in_the_step(robot):
    """Falling past the bat's side onto a ground 5 mm above where it would have touched the bat, in the same step."""
    offset = 0.25
    z_touch = 1.9 + math.sqrt(REACH**2 - offset**2)
    world = make_world(robot, straight_ball(ground_height_m=z_touch + 5e-3 - BALL_WORLD.ball.radius_m))
    t_land = 0.0302
    s0 = aimed([offset, 0.0, z_touch + 5e-3], (0.0, 0.0, -20.0), t_land)  # it would touch 0.25 ms later
    states = run(world, thrown_at_rest(world, s0), 100, until=lambda s: s.phase is not BallPhase.FLYING)
    done = states[-1]
    assert done.phase is BallPhase.LANDED and done.impact is None and len(states) - 2 == 30
    assert abs(done.landed_time_s - t_land) < 1e-15
    np.testing.assert_array_equal(done.x, np.zeros(12))


# ------------------------------------------------------------------ bad input

def test_bad_throws_are_named(robot):
    world = make_world(robot)
    state = WorldState(x=np.zeros(12))
    good = np.array([3.0, 0.0, 1.5, -5.0, 0.0, 2.0])
    for kwargs, match in [
        (dict(ball_id=1, ball_state=[3.0, 0.0, np.nan, -5.0, 0.0, 2.0]), "finite"),
        (dict(ball_id=1, ball_state=[3.0, 0.0, 0.05, -5.0, 0.0, 2.0]), "above the ground"),
        (dict(ball_id=1, ball_state=[0.1, 0.0, 2.0, -5.0, 0.0, 2.0]), "outside the bat sphere"),
        (dict(ball_id=0, ball_state=good), "integer >= 1"),
        (dict(ball_id=True, ball_state=good), "integer >= 1"),
        (dict(ball_id=1, ball_state=good[:5]), "shape"),
    ]:
        with pytest.raises(ValueError, match=match):
            throw_ball(world, state, **kwargs)
    thrown = throw_ball(world, state, ball_id=1, ball_state=good)
    with pytest.raises(ValueError, match="new ball id"):
        throw_ball(world, thrown, ball_id=1, ball_state=good)
    with pytest.raises(ValueError, match="phase is not 'none'"):
        WorldState(x=np.zeros(12), ball_state=good, phase=BallPhase.NONE)
    with pytest.raises(ValueError, match="BallPhase"):
        WorldState(x=np.zeros(12), ball_state=good, phase="flying")
    with pytest.raises(ValueError, match="dt"):
        world_step(world, thrown, np.zeros(3), None, 0.0, t_s=0.0)


def test_contact_gap(robot):
    world = make_world(robot)
    x = np.zeros(12)
    x[:3] = [0.4, -0.3, 0.2]
    b = np.array([0.5, 0.2, 1.4])
    p, _ = bat_motion(robot, x)
    assert contact_gap_m(world, x, np.concatenate([b, np.zeros(3)])) == pytest.approx(np.linalg.norm(b - p) - REACH, abs=1e-15)
