"""The ball game as nodes: plant (world + camera), tracker, optimiser handshake, thrower — on the in-memory bus.

The in-process game (tloc_core.game.play_throw) is the reference: the nodes call the same pure functions in
the same order, so a lockstep throw through them is the same arithmetic, and bad input must change nothing.
"""

import dataclasses

import numpy as np
import pytest

from nodes import optimiser as O
from nodes import plant as P
from nodes import tracker as T
from nodes.bus.transport import MemoryBus, Received
from nodes.run.catch import TOPICS, CatchLog, throw_results
from nodes.run.scenarios import BALL_GAME_SLOT_S, catch_scenario, plant_for
from protocol import messages as msg
from tloc_core.ball import default_ball_world
from tloc_core.game import make_game, play_throw, throw_rngs
from tloc_core.optimiser import Optimiser

from acceptance import FACTOR
from memory_stack import MemoryStack

pytestmark = pytest.mark.timeout(600)


RUN = MemoryBus().run_id  # the in-memory stack's run: messages of other runs are dropped unread


def _header(publisher="tester", sequence=0):
    return msg.Header(robot="doggy", publisher=publisher, sequence=sequence, run_id=RUN)


def _throw_message(throw, **changes):
    fields = dict(header=_header("goal", throw.ball_id), ball_id=throw.ball_id,
                  release_time_ns=round(throw.release_time_s * 1e9), release_position=throw.release_m,
                  release_velocity=throw.velocity_mps, target=throw.target_m)
    return msg.Throw(**(fields | changes))


def _game_result(sc, index=0):
    game = make_game(sc.params, default_ball_world(), perfect_camera=sc.camera == "perfect")
    return play_throw(game, sc.throws[index], rng=throw_rngs(sc.seed, index)[1])


def _stack_results(stack: MemoryStack, listener) -> list:
    log = CatchLog(dt_ns=stack.scenario.params.timing.firmware_period_ns)
    while (event := listener.receive(0)) is not None:
        if isinstance(event, Received):
            log.take(event.topic, event.message)
    return throw_results(stack.scenario, log)


WIRE_TIME_S = 1e-9
"""Times cross the wire as integer ns: the contact time and T are each within ½ ns of the game's."""


def assert_same_throw(a: dict, b: dict) -> None:
    """Every JSON key of ``ThrowResult.as_dict`` equal to 1e-9, but for what the ns rounding of times moves:
    the planned bat moved to the contact time (bat_position_error_m) by up to 1 ns × the bat speed (< 10 m/s)."""
    assert a.keys() == b.keys()
    for key in a:
        if a[key] is None or isinstance(a[key], (bool, str)) or key == "declined_frames":
            assert a[key] == b[key], key
        else:
            atol = WIRE_TIME_S * 10.0 if key == "bat_position_error_m" else 1e-9
            np.testing.assert_allclose(a[key], b[key], rtol=0, atol=atol, err_msg=key)


@pytest.mark.parametrize(("seed", "camera"), [(1, "default"), (3, "perfect"), (2, "default")])
def test_a_lockstep_throw_through_the_nodes_is_the_in_process_game(seed, camera):
    """Plant, firmware, optimiser, tracker and thrower on the in-memory bus against play_throw: the world's
    impact is bit for bit the game's, and every reported key within 1 ns rounding of the wire's times."""
    sc = catch_scenario(1, seed, camera)
    stack = MemoryStack(sc)
    listener = stack.bus.endpoint("launch", ("state", "command", *TOPICS))
    stack.run()
    expected = _game_result(sc)
    assert expected.hit and len(expected.revisions) > 5  # a real game: hit after many refinements
    now = stack.plant.game.now
    assert now.contact_time_s == expected.contact_time_s
    np.testing.assert_array_equal(now.impact.ball_velocity_after_mps, expected.impact.ball_velocity_after_mps)
    (got,) = _stack_results(stack, listener)
    assert_same_throw(got.as_dict(), expected.as_dict())
    c = stack.optimiser.health.counters
    assert c["impacts"] == 1 and c["handovers"] >= 1 and c["tracker_waits"] > 0  # hit to rest (and rest to hold)
    assert stack.tracker.health.counters["revisions"] == len(expected.revisions)
    # Hit before T: the hit's schedule is dropped at the impact (as in the game); after T the rest's runs.
    before_T = expected.contact_time_s < expected.revisions[-1].T_tick * sc.params.timing.firmware_period_s
    assert stack.firmware.health.counters["schedules_ended_at_impact"] == before_T


def test_bad_input_is_rejected_counted_and_changes_nothing():
    """Before the run: a payload with NaN, a throw released below the ground, one whose target is inside the
    robot, one with a ball id already thrown, and camera frames of a ball never thrown. Each is rejected and
    counted on Status; the run still plays the throw exactly as the game does."""
    sc = catch_scenario(1, 1, "default")
    throw = sc.throws[0]
    stack = MemoryStack(sc)
    listener = stack.bus.endpoint("launch", ("state", "command", *TOPICS))
    tester = stack.bus.endpoint("tester")
    nan = _throw_message(throw, ball_id=9)._PB.FromString(_throw_message(throw, ball_id=9).encode())
    nan.release_velocity[1] = float("nan")
    stack.bus.inject("throw", nan.SerializeToString())
    tester.publish("throw", _throw_message(throw, ball_id=7, release_position=np.array([4.0, 0.0, -0.5])))
    tester.publish("throw", _throw_message(throw, ball_id=8, target=np.array([0.2, 0.0, 1.5])))
    tester.publish("camera", msg.BallObservation(header=_header(), tick=0, sim_time_ns=0, ball_id=5,
                                                 position=np.array([4.0, 0.0, 1.5])))
    stack.run()
    for node in (stack.plant, stack.tracker):
        c = node.health.counters
        assert c["rejected"] == 1 and c["throws_rejected"] == 2, (node.health.node, dict(c))
    assert stack.tracker.health.counters["frames_rejected"] == 1
    (got,) = _stack_results(stack, listener)
    assert_same_throw(got.as_dict(), _game_result(sc).as_dict())


def _tracker(sc):
    bus = MemoryBus()
    state = T.make_state(lockstep=True, latency_ticks=0, header=bus.endpoint("tracker").header)
    T.step(state, Received("throw", _throw_message(sc.throws[0])))
    return state


def _frame(tick, ball_id, position=(4.0, 0.0, 1.5), sequence=0):
    return msg.BallObservation(header=_header("plant", sequence), tick=tick, sim_time_ns=tick * 1_000_000,
                               ball_id=ball_id, position=None if position is None else np.array(position))


def test_tracker_rejects_frames_from_the_past_of_an_older_ball_and_of_an_unknown_one():
    sc = catch_scenario(2, 1, "default")
    state = _tracker(sc)
    T.step(state, Received("throw", _throw_message(sc.throws[1])))
    T.step(state, Received("update_state", msg.State(header=_header("plant"), tick=0, sim_time_ns=0, x=np.zeros(12),
                                                     bat_position=np.zeros(3), bat_velocity=np.zeros(3))))
    _, out = T.step(state, Received("camera", _frame(0, 2)))
    answers = [m for t, m in out if t == "ball"]
    assert len(answers) == 1 and answers[0].tick == 0 and answers[0].ball_id == 2  # answered: a new track
    for frame, why in ((_frame(0, 2, sequence=1), "from the past"), (_frame(50, 1), "older than the ball in play"),
                       (_frame(50, 6), "was never thrown")):
        _, out = T.step(state, Received("camera", frame))
        assert [t for t, _ in out] == ["status"] and why in state.health.last_error
    assert state.health.counters["frames_rejected"] == 3 and state.health.counters["frames"] == 1


def test_tracker_answers_a_frame_only_after_the_optimisers_previous_answer_in_lockstep():
    sc = catch_scenario(1, 1, "default")
    state = _tracker(sc)
    for tick in (0, 50):
        T.step(state, Received("update_state", msg.State(header=_header("plant", tick), tick=tick,
                                                         sim_time_ns=tick * 1_000_000, x=np.zeros(12),
                                                         bat_position=np.zeros(3), bat_velocity=np.zeros(3))))
    _, out = T.step(state, Received("camera", _frame(50, 0, position=None)))
    assert out == []  # the optimiser has not answered the update at 0: its forecast may be on its way
    ack = msg.GainSchedule(header=_header("optimiser"), id=1, first_tick=0, gains=np.zeros((0, 3, 13)),
                           forecast=np.zeros((1, 12)), goal_id=0,
                           timing=msg.OptimiserTiming(forecast_ms=0, linearise_ms=0, discretise_ms=0, dp_ms=0,
                                                      total_ms=0))
    _, out = T.step(state, Received("gains", ack))
    assert [(t, m.tick, m.reason) for t, m in out] == [("ball", 50, "no ball in flight")]


def test_optimiser_plans_an_update_tick_only_once_it_has_the_trackers_answer_and_the_goals_it_names(params):
    bus = MemoryBus()
    opt = O.OptimiserNodeState(optimiser=Optimiser(params.robot, params.timing), timing=params.timing,
                               latency_ticks=0, lockstep=True, header=bus.endpoint("optimiser").header,
                               await_tracker=True)
    state = msg.State(header=_header("plant"), tick=100, sim_time_ns=100_000_000, x=np.zeros(12),
                      bat_position=np.zeros(3), bat_velocity=np.zeros(3))
    goal = msg.Goal(header=_header("tracker"), id=1_000_001, position=np.array([0.3, 0.0, 1.85]),
                    velocity=np.array([1.0, 0.0, 0.0]), hit_time_ns=500_000_000, q_p=5e6, q_v=5e6, q_vib=1.0,
                    r_tau=0.01)
    answer = msg.BallEstimate(header=_header("tracker"), tick=100, ball_id=1, goal_id=1_000_001, revision=0,
                              impacts=0)
    _, out = O.step(opt, Received("update_state", state))
    assert out == [] and opt.held is not None
    _, out = O.step(opt, Received("ball", answer))  # the goal it names has not come yet
    assert not [m for t, m in out if t == "gains"]
    _, out = O.step(opt, Received("goal", goal))
    schedules = [m for t, m in out if t == "gains"]
    assert len(schedules) == 1 and schedules[0].goal_id == 1_000_001 and schedules[0].first_tick == 100


def test_a_refinement_whose_T_has_passed_is_rejected_and_the_plan_kept(params):
    bus = MemoryBus()
    opt = O.OptimiserNodeState(optimiser=Optimiser(params.robot, params.timing), timing=params.timing,
                               latency_ticks=0, lockstep=True, header=bus.endpoint("optimiser").header)
    goal = msg.Goal(header=_header("tracker"), id=3, position=np.array([0.3, 0.0, 1.85]),
                    velocity=np.array([1.0, 0.0, 0.0]), hit_time_ns=500_000_000, q_p=5e6, q_v=5e6, q_vib=1.0,
                    r_tau=0.01)
    O.step(opt, Received("goal", goal))
    O.step(opt, Received("update_state", msg.State(header=_header("plant"), tick=200, sim_time_ns=200_000_000,
                                                   x=np.zeros(12), bat_position=np.zeros(3),
                                                   bat_velocity=np.zeros(3))))
    late = dataclasses.replace(goal, revision=1, hit_time_ns=150_000_000)
    O.step(opt, Received("goal", late))
    assert opt.health.counters["goals_rejected"] == 1 and "expected T after the current time" in opt.health.last_error
    assert opt.goals[3].revision == 0 and opt.refused[3] == 1


def test_the_plants_warm_up_leaves_a_ball_games_throws_and_world_alone():
    sc = catch_scenario(1, 1, "default")
    bus = MemoryBus()
    robot, plant = plant_for(sc)
    t = bus.endpoint("plant")
    state = P.PlantState(robot=robot, plant=plant, dt_ns=1_000_000, end_tick=sc.end_tick, header=t.header,
                         game=P.ball_game(sc, plant))
    P.step(state, Received("throw", _throw_message(sc.throws[0])))
    game = state.game
    before = (dict(game.throws), dict(game.rngs), game.now, dict(state.health.counters))
    P.warm_up(state, t)
    assert state.game is game and (dict(game.throws), dict(game.rngs), game.now, dict(state.health.counters)) == before
    assert t.published == {} and t.header("camera").sequence == 0


def test_plant_rejects_a_throw_released_in_the_past_or_with_an_old_ball_id():
    sc = catch_scenario(1, 1, "default")
    bus = MemoryBus()
    robot, plant = plant_for(sc)
    state = P.PlantState(robot=robot, plant=plant, dt_ns=1_000_000, end_tick=sc.end_tick,
                         header=bus.endpoint("plant").header, game=P.ball_game(sc, plant))
    P.step(state, Received("throw", _throw_message(sc.throws[0])))
    P.step(state, Received("clock", msg.Clock(header=_header("goal"), tick=0, sim_time_ns=0)))
    for _ in range(60):
        P.step(state, Received("command", msg.Command(header=_header("firmware"), tick=state.tick,
                                                        torque=np.zeros(3), gain_schedule_id=0)))
    assert state.game.now.ball_id == 1  # released at its tick
    P.step(state, Received("throw", _throw_message(sc.throws[0], ball_id=2, release_time_ns=10_000_000)))
    assert "expected after the current tick 60" in state.health.last_error
    P.step(state, Received("throw", _throw_message(sc.throws[0], ball_id=1, release_time_ns=round(BALL_GAME_SLOT_S * 1e9))))
    assert state.health.counters["throws_rejected"] == 2 and "expected a new ball id above 1" in state.health.last_error
    assert state.tick == 60 and not state.done  # and it runs on


def test_a_catch_sequence_plays_every_throw_and_holds_the_robot_between_them():
    """Two throws in two slots: the first is the game's; the second starts from the hold at the first
    slot's end instead of the exact rest, so it is the game's from rest only nearly. Measured (seed 1):
    contact 4.8e-8 s, landing error 0.043 mm, peak torque 0.066 N m apart, the bat 0.36 µm off the rest
    at the end; the bounds are 3x that."""
    sc = catch_scenario(2, 1, "default")
    stack = MemoryStack(sc)
    listener = stack.bus.endpoint("launch", ("state", "command", *TOPICS))
    stack.run()
    first, second = _stack_results(stack, listener)
    assert_same_throw(first.as_dict(), _game_result(sc, 0).as_dict())
    throw = sc.throws[1]
    game = make_game(sc.params, default_ball_world())
    from_rest = play_throw(game, dataclasses.replace(throw, release_time_s=throw.release_time_s - BALL_GAME_SLOT_S),
                           rng=throw_rngs(1, 1)[1])
    assert second.hit and from_rest.hit
    assert abs(second.contact_time_s - BALL_GAME_SLOT_S - from_rest.contact_time_s) < FACTOR * 4.8e-8
    assert abs(second.landing_error_m - from_rest.landing_error_m) < FACTOR * 0.043e-3
    assert abs(second.peak_torque_nm.max() - from_rest.peak_torque_nm.max()) < FACTOR * 0.066
    # At the end of the second slot, held upright by its rest goal (q1 turns the upright bat about itself).
    from tloc_core.kinematics import f_kin

    held = np.linalg.norm(f_kin(sc.params.robot, stack.plant.x[:3]) - game.rest_position_m)
    assert held < FACTOR * 0.363e-6 and stack.optimiser.health.counters["impacts"] == 2, held


def test_a_slot_holds_the_longest_throw_the_game_plays():
    """The slot: the players' latest reach time, the intercept horizon, the rest goal's time and one update
    period, on the update grid (the game ends a throw at most that long after its release)."""
    from tloc_core.game import GameSettings
    from tloc_core.rebound import ReboundSettings

    params, settings = catch_scenario(1, 1, "default").params, GameSettings()
    period = params.timing.optimiser_period_s
    longest = (default_ball_world().players.reach_time_s[1] + ReboundSettings().horizon_s + settings.rest_after_hit_s
               + period)
    assert longest <= BALL_GAME_SLOT_S < longest + period
    assert abs(BALL_GAME_SLOT_S / period - round(BALL_GAME_SLOT_S / period)) < 1e-9


def test_the_throw_scenario_through_the_nodes_is_experiments_throw():
    """scenarios/throw.toml (a given throw, seed 2) on the in-memory bus against play_throw with the camera
    ``python -m nodes.experiments throw --seed 2`` uses (throw 0 of a catch seeded 2)."""
    from nodes.run.scenarios import scenario

    sc = scenario("throw")
    assert sc.ball_game and not sc.generated and sc.seed == 2
    stack = MemoryStack(sc)
    listener = stack.bus.endpoint("launch", ("state", "command", *TOPICS))
    stack.run()
    (got,) = _stack_results(stack, listener)
    assert got.hit
    assert_same_throw(got.as_dict(), _game_result(sc).as_dict())


@pytest.mark.parametrize("generate", [0, 2])
def test_a_ball_game_round_trips_through_the_run_configuration(generate):
    """What launch writes for the nodes (scenario_to_dict) reads back as the same ball game: the same throws
    at the same times, the same hold goals and length (so every node plays the same run)."""
    from nodes.run.scenarios import scenario
    from tloc_core.scenario import scenario_from_dict, scenario_to_dict

    sc = catch_scenario(generate, 3, "perfect") if generate else scenario("throw")
    back = scenario_from_dict(sc.name, scenario_to_dict(sc))
    assert back == sc and back.end_tick == sc.end_tick and back.goals == sc.goals
    for a, b in zip(back.throws, sc.throws, strict=True):
        assert a.ball_id == b.ball_id and a.release_time_s == b.release_time_s
        assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("release_m", "velocity_mps", "target_m"))


def test_bad_ball_game_tables_are_named():
    from tloc_core.scenario import scenario_from_dict

    with pytest.raises(ValueError, match="ball_game.throws: expected either a number of generated throws"):
        scenario_from_dict("x", {"ball_game": {}})
    with pytest.raises(ValueError, match="Throw.release_m: the ball's centre at z = -1.0 m is below the ground"):
        scenario_from_dict("x", {"ball_game": {}, "throws": [{"release_m": [4, 0, -1], "velocity_mps": [-4, 0, 4]}]})
    with pytest.raises(ValueError, match=r"throws\[0\].release_time_s: expected within its slot's first 0.05 s"):
        scenario_from_dict("x", {"ball_game": {}, "throws": [{"release_m": [4, 0, 1.5], "velocity_mps": [-4, 0, 4],
                                                              "release_time_s": 0.2}]})
    with pytest.raises(ValueError, match="ball_game.camera: expected 'default' or 'perfect'"):
        scenario_from_dict("x", {"ball_game": {"throws": 1, "camera": "blurry"}})
