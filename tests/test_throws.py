"""Throws: the checks, the reach time, and the generator's throws (playable, inside the reference ranges)."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tloc_core.ball import default_ball_world
from tloc_core.rebound import inverse_rebound
from tloc_core.throws import Throw, check_throw, random_throw, reach_time_s

WORLD = default_ball_world()
PLAYERS = WORLD.players
K_DRAG = 0.5 * 1.2 * 0.47 * math.pi * 0.105**2 / 0.27


@pytest.fixture(scope="module")
def draws(robot, model):
    rng = np.random.default_rng(2014)
    return [random_throw(rng, ball_id=i, release_time_s=1.5 * i, world=WORLD, robot=robot, model=model)
            for i in range(30)]


def test_generated_throws_are_inside_the_ranges(draws):
    for i, draw in enumerate(draws):
        throw = draw.throw
        assert throw.ball_id == i and throw.release_time_s == 1.5 * i
        x, y, z = throw.release_m
        assert PLAYERS.thrower_x_m[0] <= x <= PLAYERS.thrower_x_m[1]
        assert PLAYERS.thrower_y_m[0] <= y <= PLAYERS.thrower_y_m[1]
        assert PLAYERS.release_height_m[0] <= z <= PLAYERS.release_height_m[1]
        np.testing.assert_array_equal(throw.target_m, throw.release_m)  # played back to the thrower


def test_reach_time_is_where_the_twin_flight_enters_the_reach_shell(draws, robot):
    """An independent integration: the distance from the pivot falls through R + ρ at the reach time."""
    def rhs(_t, s):
        v = s[3:]
        return np.concatenate([v, [0.0, 0.0, -9.81] - K_DRAG * np.linalg.norm(v) * v])

    shell = 0.9 + 0.105 + 0.20
    for draw in draws[:10]:
        t = reach_time_s(draw.throw, world=WORLD, robot=robot)
        assert PLAYERS.reach_time_s[0] <= t <= PLAYERS.reach_time_s[1]
        sol = solve_ivp(rhs, (0.0, t), draw.throw.state, method="DOP853", rtol=1e-12, atol=1e-12,
                        t_eval=np.linspace(0.0, t, 2001))
        distance = np.linalg.norm(sol.y[:3].T - robot.pivot_m, axis=1)
        assert distance[-1] == pytest.approx(shell, abs=1e-8)
        assert np.all(distance[:-1] > shell)


def test_generated_throws_are_playable(draws, robot, model):
    """Solved again from the release: playable, bat speed within the players' limit, T after the reach."""
    for draw in draws:
        throw = draw.throw
        hit = inverse_rebound(throw.state, throw.release_time_s, throw.target_m, world=WORLD, robot=robot, model=model)
        assert hit.playable, hit.reason
        assert hit.bat_speed_mps <= PLAYERS.max_bat_speed_mps
        assert hit.T_s == draw.intercept.T_s
        assert hit.T_s - throw.release_time_s > reach_time_s(throw, world=WORLD, robot=robot)


def test_acceptance_rate(draws):
    """Measured 0.52 over 200 throws (seed 1) and 0.54 over 1000 draws (seed 2); 30 throws vary by ~0.07."""
    rate = len(draws) / sum(d.attempts for d in draws)
    assert 0.35 < rate < 0.75, rate


def test_generator_is_seeded(robot, model):
    a, b = (random_throw(np.random.default_rng(9), ball_id=0, release_time_s=0.0, world=WORLD, robot=robot,
                         model=model) for _ in range(2))
    np.testing.assert_array_equal(a.throw.velocity_mps, b.throw.velocity_mps)
    assert a.attempts == b.attempts


def test_a_given_target_and_an_impossible_one(robot, model):
    target = np.array([2.0, 2.0, 1.6])
    draw = random_throw(np.random.default_rng(3), ball_id=0, release_time_s=0.0, world=WORLD, robot=robot,
                        model=model, target_m=target)
    np.testing.assert_array_equal(draw.throw.target_m, target)
    assert draw.intercept.playable
    with pytest.raises(ValueError, match="no playable throw in 5 draws"):
        random_throw(np.random.default_rng(3), ball_id=0, release_time_s=0.0, world=WORLD, robot=robot,
                     model=model, target_m=np.array([40.0, 0.0, 1.5]), max_attempts=5)


@pytest.mark.parametrize("field, value, words", [
    ("release_m", (4.0, np.nan, 1.5), "Throw.release_m: expected 3 finite numbers"),
    ("velocity_mps", (np.inf, 0.0, 0.0), "Throw.velocity_mps: expected 3 finite numbers"),
    ("target_m", (1.0, 2.0), "Throw.target_m: expected 3 finite numbers"),
    ("release_time_s", np.nan, "Throw.release_time_s"),
    ("release_time_s", -1.0, "Throw.release_time_s"),
    ("ball_id", -2, "Throw.ball_id"),
])
def test_throw_rejects_malformed_fields(field, value, words):
    fields = dict(ball_id=0, release_time_s=0.0, release_m=(4.0, 0.0, 1.5), velocity_mps=(-4.0, 0.0, 5.0))
    with pytest.raises(ValueError, match=words):
        Throw(**{**fields, field: value})


@pytest.mark.parametrize("release, target, words", [
    ((4.0, 0.0, 0.05), None, r"Throw.release_m: the ball's centre at z = 0.05 m is below the ground"),
    ((4.0, 0.0, 1.5), (4.0, 0.0, -0.2), r"Throw.target_m: the ball's centre at z = -0.2 m is below the ground"),
    ((4.0, 0.0, 1.5), (0.3, 0.2, 1.9), r"Throw.target_m: .* is inside the robot's reach \(0.970 m from the pivot"),
    ((0.5, 0.0, 1.5), (4.0, 0.0, 1.5), r"Throw.release_m: .* is inside the robot's reach"),
])
def test_check_throw_names_the_field(robot, release, target, words):
    throw = Throw(0, 0.0, release, (-4.0, 0.0, 5.0), target)
    with pytest.raises(ValueError, match=words):
        check_throw(throw, world=WORLD, robot=robot)


def test_a_sound_throw_passes_its_check(draws, robot):
    assert check_throw(draws[0].throw, world=WORLD, robot=robot) is draws[0].throw
    assert not draws[0].throw.release_m.flags.writeable
