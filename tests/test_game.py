"""The ball game in one process (tloc_core.game, nodes.experiments throw/catch): hits, goal revisions, warm
starts, unplayable throws, bad input, and a small catch run with bounds near the measured figures."""

import json
import subprocess
import sys

import numpy as np
import pytest

from tloc_core.ball import default_ball_world, flight_step
from tloc_core.game import (
    GameSettings,
    catch_summary,
    closest_approach_m,
    generated_throw,
    goal_from_intercept,
    make_game,
    play_throw,
    throw_rngs,
)
from tloc_core.initial_guess import straight_line_forecast
from tloc_core.kinematics import f_kin
from tloc_core.optimiser import Optimiser
from tloc_core.rebound import inverse_rebound
from tloc_core.throws import Throw

BALL_WORLD = default_ball_world()
JSON_KEYS = {"hit", "contact_time_s", "planned_T_s", "goal_revisions", "contact_ball_position_m",
             "ball_velocity_before_mps", "ball_velocity_after_mps", "bat_position_at_contact_m",
             "bat_velocity_at_contact_mps", "contact_normal", "effective_mass_kg", "impulse_ns", "target_m",
             "landing_error_m", "peak_torque_nm", "rest_error_m"}


class CountingGuess:
    """The optimiser's initial guess, counting its calls (a call = a start from the initial guess)."""

    def __init__(self):
        self.calls = 0

    def __call__(self, *args):
        self.calls += 1
        return straight_line_forecast(*args)


def _play(params, index, *, seed=1, perfect=True, settings=GameSettings(), guess=None):
    game = make_game(params, BALL_WORLD, perfect_camera=perfect, initial_guess=guess or straight_line_forecast)
    throw_rng, camera_rng = throw_rngs(seed, index)
    throw = generated_throw(game, throw_rng, ball_id=index + 1, settings=settings)
    return game, play_throw(game, throw, rng=camera_rng, settings=settings)


@pytest.fixture(scope="module")
def perfect_throw(params):
    guess = CountingGuess()
    game, result = _play(params, 0, guess=guess)
    return game, result, guess.calls


def test_a_perfect_camera_throw_is_hit_and_returned_to_the_thrower(perfect_throw):
    game, r, _ = perfect_throw
    assert r.hit and r.playable and r.reason == ""
    # Measured 2.4 mm (seed 1, throw 0); 20 perfect throws: median 4.9 mm, max 21.7 mm.
    assert r.landing_error_m < 0.01
    assert abs(r.contact_time_s - r.revisions[-1].T_s) < 0.5e-3  # measured 0.04 ms
    assert np.array_equal(r.throw.target_m, r.throw.release_m)  # played back to the thrower
    # The impact the world recorded is where the last revision put the bat, within a few mm.
    assert np.linalg.norm(r.impact.bat_position_m - r.revisions[-1].p_m) < 5e-3
    assert r.rest_error_m < 1e-3  # measured 0.05 mm at the rest goal's T
    # The controller's errors at contact against the last revision: measured 0.46 mm and 0.0018 m/s.
    position_error, velocity_error = r.bat_errors()
    assert position_error < 1.5e-3 and velocity_error < 0.006
    # m_eff converges with the forecast: the first revision's (inverse kinematics) is 0.7 % off the m_eff at
    # contact, the last one's (the optimiser's forecast at T) 0.01 %.
    estimates = [rv.effective_mass_kg / r.impact.effective_mass_kg - 1.0 for rv in r.revisions]
    assert abs(estimates[-1]) < 1e-3 < abs(estimates[0])
    assert np.max(r.peak_torque_nm) < 120.0  # measured 37 N m


def test_landing_error_is_the_closest_approach_of_the_flight_after_contact(perfect_throw):
    # Independent twin: the post-impact flight stepped at 0.1 ms, the smallest sampled distance.
    game, r, _ = perfect_throw
    s = np.concatenate([r.impact.ball_position_m, r.impact.ball_velocity_after_mps])
    best = np.inf
    while s[2] > game.world.ball.landing_height_m:
        best = min(best, float(np.linalg.norm(s[:3] - r.throw.target_m)))
        s = flight_step(game.world.ball, s, 1e-4)
    assert abs(best - r.landing_error_m) < 1e-4  # a 0.1 ms grid at ~8 m/s samples within 0.4 mm


def test_closest_approach_of_a_segment():
    path = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 2.0, 0.0]])
    assert closest_approach_m(path, np.array([1.0, 1.0, 0.0])) == pytest.approx(1.0)
    assert closest_approach_m(path, np.array([3.0, -1.0, 0.0])) == pytest.approx(np.sqrt(2.0))


def test_goal_revisions_every_frame_with_warm_starts(perfect_throw, params):
    game, r, guess_calls = perfect_throw
    ticks = [rv.tick for rv in r.revisions]
    period = params.timing.ticks_per_update
    # From the second frame (the tracker's first state) to the last frame before the hit, every frame.
    assert ticks[0] == r.revisions[0].tick and ticks[0] <= 2 * period + r.throw.release_time_s * 1e3
    assert np.all(np.diff(ticks) == period)
    assert ticks[-1] + period >= r.revisions[-1].T_tick - GameSettings().min_refinement_lead_s * 1e3
    assert [rv.revision for rv in r.revisions] == list(range(len(r.revisions)))
    # Warm start: the initial guess runs once for the hit goal and once for the rest goal, not per revision.
    assert len(r.revisions) > 10 and guess_calls == 2


def test_restarting_at_every_refinement_calls_the_initial_guess_each_time(params):
    guess = CountingGuess()
    _, r = _play(params, 0, settings=GameSettings(warm_start=False), guess=guess)
    assert r.hit and guess.calls == len(r.revisions) + 1


def test_impacts_make_the_optimiser_forget_its_disturbance_estimate(params, monkeypatch):
    calls = []
    original = Optimiser.forget_disturbance
    monkeypatch.setattr(Optimiser, "forget_disturbance", lambda self: (calls.append(1), original(self)))
    _, r = _play(params, 1)
    assert r.hit and len(calls) == 1


def test_an_unplayable_throw_sends_no_goal_and_the_robot_stays_at_rest(params):
    # Thrown away from the robot: the flight never comes within reach.
    game = make_game(params, BALL_WORLD)
    throw = Throw(1, 0.0, np.array([3.0, 0.0, 1.5]), np.array([2.0, 0.0, 3.0]))
    r = play_throw(game, throw, rng=np.random.default_rng(0))
    assert not r.playable and not r.hit and r.revisions == ()
    assert "does not come within reach" in r.reason
    assert np.all(r.u == 0.0) and np.all(r.x == 0.0) and r.rest_error_m == 0.0
    assert r.as_dict()["goal_revisions"] == 0 and r.as_dict()["landing_error_m"] is None


@pytest.mark.parametrize("release, velocity, target, message", [
    ((3.0, 0.0, np.nan), (-3.0, 0.0, 4.0), None, "release_m: expected 3 finite numbers"),
    ((3.0, 0.0, 0.05), (-3.0, 0.0, 4.0), None, "release_m: the ball's centre at z = 0.05 m is below the ground"),
    ((3.0, 0.0, 1.5), (-3.0, 0.0, 4.0), (0.3, 0.0, 1.5), "target_m: .* is inside the robot's reach"),
])
def test_bad_throws_are_refused(params, release, velocity, target, message):
    game = make_game(params, BALL_WORLD)
    with pytest.raises(ValueError, match=message):
        play_throw(game, Throw(1, 0.0, np.array(release), np.array(velocity),
                               None if target is None else np.array(target)), rng=np.random.default_rng(0))


def test_a_refinement_whose_time_is_past_is_refused(params):
    game = make_game(params, BALL_WORLD)
    throw = generated_throw(game, throw_rngs(1, 0)[0], ball_id=1)
    intercept = inverse_rebound(throw.state, throw.release_time_s, throw.target_m, world=BALL_WORLD,
                                robot=params.robot, model=game.model)
    T_tick = round(intercept.T_s / 1e-3)
    goal = goal_from_intercept(intercept, tick=T_tick - 1, dt=1e-3, goal_id=1, revision=3, weights=params.weights)
    assert goal.T_tick == T_tick and goal.revision == 3
    # p is shifted along v to the tick's time, so the bat passes the intercept's p at T itself.
    assert np.allclose(goal.p_m, intercept.p_m + intercept.v_mps * (T_tick * 1e-3 - intercept.T_s), atol=1e-15)
    with pytest.raises(ValueError, match="the refinement's T is past"):
        goal_from_intercept(intercept, tick=T_tick, dt=1e-3, goal_id=1, revision=4, weights=params.weights)


def test_small_default_camera_catch(params):
    game = make_game(params, BALL_WORLD)
    results = []
    for i in range(5):
        throw_rng, camera_rng = throw_rngs(7, i)
        results.append(play_throw(game, generated_throw(game, throw_rng, ball_id=i + 1), rng=camera_rng))
    s = catch_summary(results)
    # Measured (seed 7, 5 throws): all hit; landing errors 16-137 mm; peak torque 30-44 N m; rest 0.04-0.20 mm.
    assert s["hit_rate"] == 1.0
    assert s["landing_error_m"]["max"] < 0.4
    assert s["rest_error_m"]["max"] < 0.6e-3
    assert s["peak_torque_nm"]["max"] < 130.0
    for r in results:  # every throw ends at rest, upright
        assert np.linalg.norm(f_kin(params.robot, r.x[-1, :3]) - game.rest_position_m) == pytest.approx(r.rest_error_m)


def _catch(params, throws, *, perfect):
    game = make_game(params, BALL_WORLD, perfect_camera=perfect)
    results = []
    for i in range(throws):
        throw_rng, camera_rng = throw_rngs(1, i)
        results.append(play_throw(game, generated_throw(game, throw_rng, ball_id=i + 1), rng=camera_rng))
    return catch_summary(results), results


@pytest.mark.slow
def test_acceptance_perfect_camera_20_throws(params):
    # Measured (seed 1): 20/20 hit, landing error median 4.9 mm, max 21.7 mm; peak 57.6 N m; rest 0.30 mm.
    s, results = _catch(params, 20, perfect=True)
    assert s["hits"] == 20
    assert s["landing_error_m"]["max"] <= 0.05  # the issue's bound
    assert s["landing_error_m"]["median"] < 0.015
    assert s["peak_torque_nm"]["max"] < 160.0 and s["rest_error_m"]["max"] < 1e-3


@pytest.mark.slow
def test_acceptance_default_camera_100_throws(params):
    # Measured (seed 1): 100/100 hit; landing error median 52.7 mm, p95 137 mm; peak 79 N m; rest 0.30 mm.
    s, _ = _catch(params, 100, perfect=False)
    assert s["hit_rate"] >= 0.98  # the issue's bounds
    assert s["landing_error_m"]["median"] <= 0.15 and s["landing_error_m"]["p95"] <= 0.40
    assert s["peak_torque_nm"]["max"] < 240.0 and s["rest_error_m"]["max"] < 1e-3


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "nodes.experiments", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_cli_throw_writes_the_issue_keys(tmp_path, params):
    game = make_game(params, BALL_WORLD, perfect_camera=True)
    throw = generated_throw(game, throw_rngs(1, 0)[0], ball_id=1)
    path = tmp_path / "throw.json"
    out = _cli("throw", "--release", *map(str, throw.release_m), "--velocity", *map(str, throw.velocity_mps),
               "--release-time", str(throw.release_time_s), "--camera", "perfect", "--json", str(path))
    assert out.returncode == 0, out.stderr
    assert "hit: yes" in out.stdout and "landing error" in out.stdout
    data = json.loads(path.read_text())["throw"]
    assert JSON_KEYS <= set(data)
    assert data["hit"] and data["landing_error_m"] < 0.01


def test_cli_catch_in_two_workers_equals_one_process(tmp_path, params):
    path = tmp_path / "catch.json"
    out = _cli("catch", "--throws", "2", "--seed", "3", "--workers", "2", "--json", str(path))
    assert out.returncode == 0, out.stderr
    assert "hit rate" in out.stdout and "landing error [mm]" in out.stdout
    data = json.loads(path.read_text())
    assert {"hit_rate", "landing_error_m", "peak_torque_nm", "rest_error_m"} <= set(data["summary"])
    game = make_game(params, BALL_WORLD)
    for i, remote in enumerate(data["throws"]):
        throw_rng, camera_rng = throw_rngs(3, i)
        local = play_throw(game, generated_throw(game, throw_rng, ball_id=i + 1), rng=camera_rng).as_dict()
        assert json.loads(json.dumps(local)) == remote


@pytest.mark.parametrize("args, message", [
    (("throw", "--release", "3", "0", "nan", "--velocity", "-3", "0", "4"), "expected 3 finite numbers"),
    (("throw", "--release", "3", "0", "0.05", "--velocity", "-3", "0", "4"), "below the ground"),
    (("throw", "--release", "3", "0", "1.5", "--velocity", "-3", "0", "4", "--target", "0.3", "0", "1.5"),
     "inside the robot's reach"),
    (("throw", "--release", "3", "0"), "expected 3 arguments"),
    (("catch", "--throws", "0"), "expected >= 1"),
    (("catch", "--throws", "2", "--camera", "blurry"), "invalid choice"),
])
def test_cli_bad_input_is_one_line_and_exit_2(args, message):
    out = _cli(*args, timeout=60)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in out.stderr
