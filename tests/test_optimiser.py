"""Algorithm 1: interface, bad input, convergence, arbitrary and unreachable goals."""

import dataclasses

import numpy as np
import pytest

from nodes.run.scenarios import scenario
from tloc_core.costs import torque_cost, vibration_cost
from tloc_core.experiments import random_reachable_goals
from tloc_core.kinematics import f_kin
from tloc_core.optimiser import Goal, Optimiser, OptimiserSettings
from tloc_core.params import Weights
from tloc_core.plant import Plant, simulate_policy
from tloc_core.sim import Disturbance, simulate

from acceptance import FACTOR


@pytest.fixture
def optimiser(robot, params):
    opt = Optimiser(robot, params.timing)
    opt.set_goal(Goal(p_m=np.array([0, 0, 1.9]), v_mps=np.array([5.0, 0, 0]), T_tick=300, goal_id=4))
    return opt


def _run(params, p, v, T, **kwargs):
    plant = Plant.from_robot(params.robot)
    return simulate(robot=params.robot, plant=plant, timing=params.timing, p=np.asarray(p), v=np.asarray(v), hit_time_s=T, **kwargs)


def test_schedule_is_indexed_by_absolute_tick(optimiser):
    s0 = optimiser.update(np.zeros(12), 0)
    assert (s0.first_tick, s0.N, s0.goal_id) == (0, 300, 4)
    assert s0.gains.shape == (300, 3, 13) and s0.forecast.shape == (301, 12)
    s1 = optimiser.update(np.zeros(12), 50, latency_ticks=3)
    assert (s1.first_tick, s1.N, s1.end_tick) == (53, 247, 300)
    assert s1.schedule_id == s0.schedule_id + 1
    t = s1.timings
    parts = t.forecast_ms + t.linearise_ms + t.discretise_ms + t.dp_ms
    assert 0 < parts <= t.total_ms


def test_new_goal_replaces_the_old(optimiser):
    optimiser.update(np.zeros(12), 0)
    optimiser.set_goal(Goal(p_m=np.array([0.3, 0, 1.85]), v_mps=np.zeros(3), T_tick=400, goal_id=5))
    assert optimiser.plan is None
    s = optimiser.update(np.zeros(12), 50)
    assert (s.goal_id, s.first_tick, s.N) == (5, 50, 350)


@pytest.mark.parametrize(
    "x, tick, message",
    [
        (np.zeros(11), 0, r"x_measured: expected shape \(12,\)"),
        (np.full(12, np.nan), 0, "x_measured: expected finite values"),
        (np.zeros(12), 300, "goal time: expected T after the first planned tick 300"),
        (np.zeros(12), 350, "goal time: expected T after"),
    ],
)
def test_bad_update_input(optimiser, x, tick, message):
    with pytest.raises(ValueError, match=message):
        optimiser.update(x, tick)


def test_one_step_left_is_fine(optimiser):
    assert optimiser.update(np.zeros(12), 299).N == 1


def test_bad_goals_and_settings(robot, params):
    with pytest.raises(ValueError, match="no goal set"):
        Optimiser(robot, params.timing).update(np.zeros(12), 0)
    with pytest.raises(ValueError, match="Goal.p_m: expected 3 finite numbers"):
        Goal(p_m=np.array([0, np.nan, 1.9]), v_mps=np.zeros(3), T_tick=10)
    with pytest.raises(ValueError, match="Goal.v_mps"):
        Goal(p_m=np.zeros(3), v_mps=np.array([np.inf, 0, 0]), T_tick=10)
    with pytest.raises(ValueError, match="Goal.T_tick: expected an integer"):
        Goal(p_m=np.zeros(3), v_mps=np.zeros(3), T_tick=0.3)
    with pytest.raises(ValueError, match="weights.q_p: expected a positive"):
        Weights(q_p=-1.0)
    with pytest.raises(ValueError, match="forecast: expected 'nonlinear' or 'linear'"):
        OptimiserSettings(forecast="quadratic")
    with pytest.raises(ValueError, match="proximal_weight"):
        OptimiserSettings(proximal_weight=-1.0)
    with pytest.raises(ValueError, match="prediction_substeps: expected >= 1, got 1, 1, 0"):
        OptimiserSettings(prediction_substeps=0)


def test_unreachable_goal_ends_at_the_closest_reachable_point(params):
    """p off the sphere: the distance is minimised (paper Section 4.2), not an error."""
    robot = params.robot
    for p, measured_m in (([0.5, 0.5, 2.5], 0.0067e-3), ([1.5, 0.0, 1.0], 0.1505e-3)):  # distance to the closest point
        r = _run(params, p, np.zeros(3), 0.5)
        d = np.asarray(p) - robot.pivot_m
        closest = robot.pivot_m + robot.arm_length_m * d / np.linalg.norm(d)
        assert np.linalg.norm(r.reached_position - closest) < FACTOR * measured_m


# measured: how far three iterations per update move the reached position [m], and their |Δp| [m]
@pytest.mark.parametrize("name, moved_m, error_m", [("a", 1.1e-6, 22.0e-6), ("b", 0.4e-6, 6.3e-6), ("elasticity", 42.9e-6, 301.7e-6)])
def test_more_iterations_per_update_change_little(params, name, moved_m, error_m):
    """Converged: three iterations per update move the reached position by micrometres."""
    e = scenario(name).goals[0]
    one = _run(params, e.p_m, e.v_mps, e.hit_time_s)
    three = _run(params, e.p_m, e.v_mps, e.hit_time_s, settings=OptimiserSettings(iterations_per_update=3))
    assert np.linalg.norm(one.reached_position - three.reached_position) < FACTOR * moved_m
    assert three.position_error < FACTOR * error_m


def test_random_reachable_goals(params):
    measured_m = (0.2910e-3, 0.0714e-3, 0.0257e-3, 0.0703e-3, 0.1074e-3)  # |Δp| of each goal
    for (p, v, T), error_m in zip(random_reachable_goals(params.robot, np.random.default_rng(2014), 5), measured_m, strict=True):
        r = _run(params, p, v, T)
        assert r.position_error < FACTOR * error_m, (p, v, T, r.position_error)


def test_disturbance_estimate_finds_a_constant_torque(params):
    """A torque present from the start is recovered from the measured motion."""
    torque = np.array([3.0, -4.0, 2.0])
    e = scenario("a").goals[0]
    r = _run(params, e.p_m, e.v_mps, e.hit_time_s, disturbance=Disturbance(torque_nm=torque, start_tick=0))
    assert r.position_error < FACTOR * 0.0224e-3  # measured
    # The optimiser is deterministic: fed the same measured states at the same
    # ticks, a fresh one repeats the run's updates, and its estimate can be read.
    opt = Optimiser(params.robot, params.timing)
    opt.set_goal(r.goal)
    for k in r.update_ticks[:4]:
        opt.update(r.x[k], k)
    np.testing.assert_allclose(opt.plan.disturbance, torque, rtol=0, atol=FACTOR * 0.46e-6)  # measured: 0.46 µN m off


def test_optimiser_latency_runs(params):
    e = scenario("a").goals[0]
    r = _run(params, e.p_m, e.v_mps, e.hit_time_s, latency_ticks=10)
    assert r.update_ticks[0] == 0 and r.schedules_applied[:10].max() == 0  # safe command until the first schedule is due
    assert r.position_error < FACTOR * 0.0219e-3  # measured


@pytest.mark.parametrize("substeps, q_apart_rad, bat_apart_m", [(1, 7.1e-7, 4.3e-8), (2, 4.4e-8, 2.9e-9)])
def test_nonlinear_forecast_is_where_the_policy_really_goes(params, substeps, q_apart_rad, bat_apart_m):
    """What the nonlinear forecast buys: the linearisation points x*_n are the motion the plant makes under
    the previous policy; the paper's linear forecast (Eq. 18-19) strays from it where the motion is large.

    On elasticity (where the README's table shows the forecast's effect), the second update's forecast from
    the measured state, against the plant (RK4, 10 substeps) driven by the first schedule from that state.
    Measured: max |q* − q| 7.1e-7 rad with one RK4 step per ms (the default), 4.4e-8 with two (RK4's h⁴),
    and 0.085 rad with the linear forecast; the bat at T 43 nm, 2.9 nm and 6.85 mm apart.
    """
    e, robot = scenario("elasticity").goals[0], params.robot
    run = _run(params, e.p_m, e.v_mps, e.hit_time_s, weights=e.weights)
    k = run.update_ticks[1]
    apart = {}
    for forecast in ("nonlinear", "linear"):
        opt = Optimiser(robot, params.timing, settings=OptimiserSettings(forecast=forecast, rollout_substeps=substeps))
        opt.set_goal(run.goal)
        first = opt.update(run.x[0], 0)
        second = opt.update(run.x[k], k)
        moved, _ = simulate_policy(Plant.from_robot(robot), run.x[k], first.gains[k:], None, params.timing.firmware_period_s)
        bat_apart = np.linalg.norm(f_kin(robot, second.forecast[-1, :3]) - f_kin(robot, moved[-1, :3]))
        apart[forecast] = (np.abs(second.forecast[:, :3] - moved[:, :3]).max(), bat_apart)
    assert apart["nonlinear"][0] < FACTOR * q_apart_rad and apart["nonlinear"][1] < FACTOR * bat_apart_m, apart
    assert apart["linear"][0] > 0.085 / FACTOR and apart["linear"][1] > 6.85e-3 / FACTOR, apart


# ------------------------------------------- forecast across latency and hand-overs

def _roll_as_firmware(plant, schedules, x, tick, end_tick, dt):
    """The state at end_tick from x at tick, each tick under the latest schedule begun by then,
    stepped by the firmware and plant functions (not the optimiser's rollout), (12,)."""
    from tloc_core.firmware import firmware_step
    from tloc_core.plant import plant_step
    from tloc_core.schedule import GainSchedule

    for k in range(tick, end_tick):
        plan = max((p for p in schedules if p.first_tick <= k), key=lambda p: p.first_tick)
        schedule = GainSchedule(schedule_id=1, first_tick=plan.first_tick, gains=plan.gains, forecast=plan.x_star)
        u, covered = firmware_step(schedule, k, x)
        assert covered
        x = plant_step(plant, x, u, None, dt)
    return x


def _prediction_plant(optimiser):
    """The optimiser's model integrated as it predicts the robot (the state at k + D, d̂'s prediction)."""
    return Plant(model=optimiser.model, friction=None, substeps=optimiser.settings.prediction_substeps)


def _forecast_plant(optimiser):
    """The optimiser's model integrated as its forecast (the linearisation points)."""
    return Plant(model=optimiser.model, friction=None, substeps=optimiser.settings.rollout_substeps)


@pytest.mark.parametrize("iterations", [1, 2, 3])
def test_with_latency_every_iteration_plans_from_where_the_running_schedule_leads(params, iterations):
    """Update at 50 with D = 10: the robot runs the schedule of the update at 0 over ticks 50 … 59,
    so every iteration's forecast starts at the state that schedule leads to at 60, not at x(50)."""
    settings = OptimiserSettings(iterations_per_update=iterations, estimate_disturbance=False)
    opt = Optimiser(params.robot, params.timing, settings=settings)
    opt.set_goal(Goal(p_m=np.array([0, 0, 1.9]), v_mps=np.array([5.0, 0, 0]), T_tick=300, goal_id=1))
    opt.update(np.zeros(12), 0, latency_ticks=10)
    running, plant, dt = opt.plan, _prediction_plant(opt), params.timing.firmware_period_s
    x50 = _roll_as_firmware(plant, [running], np.zeros(12), 10, 50, dt)  # at rest upright until 10
    opt.update(x50, 50, latency_ticks=10)
    expected = _roll_as_firmware(plant, [running], x50, 50, 60, dt)
    assert opt.plan.first_tick == 60
    np.testing.assert_allclose(opt.plan.x_star[0], expected, rtol=0, atol=1e-9)
    assert np.linalg.norm(expected[:6] - x50[:6]) > 1e-2  # the robot moves in those 10 ms: the check can fail


def test_after_an_off_grid_hand_over_the_next_update_plans_from_both_running_schedules(params):
    """Goal 1 due at 305, D = 10: the update at 250 plans 260 … 305, the hand-over plans goal 2 from 305.
    The update at 300 (first tick 310) must forecast through goal 1's schedule (300 … 304) and the
    hand-over's (305 … 309), not restart goal 2 from x(300)."""
    settings = OptimiserSettings(estimate_disturbance=False)
    opt = Optimiser(params.robot, params.timing, settings=settings)
    opt.set_goal(Goal(p_m=np.array([0, 0, 1.9]), v_mps=np.array([5.0, 0, 0]), T_tick=305, goal_id=1))
    opt.update(np.zeros(12), 0, latency_ticks=10)
    opt.update(opt.plan.x_star[240], 250, latency_ticks=10)
    last = opt.plan
    opt.set_goal(Goal(p_m=np.array([0, 0, 1.9]), v_mps=np.zeros(3), T_tick=600, goal_id=2))
    opt.update(last.x_star[-1], 305)
    handover = opt.plan
    x300 = last.x_star[40]
    opt.update(x300, 300, latency_ticks=10)
    expected = _roll_as_firmware(_prediction_plant(opt), [last, handover], x300, 300, 310, params.timing.firmware_period_s)
    np.testing.assert_allclose(opt.plan.x_star[0], expected, rtol=0, atol=1e-9)
    assert np.linalg.norm(expected[:6] - x300[:6]) > 1e-2


# --------------------------------------------------------------- a moving goal

GOAL_A = dict(p_m=np.array([0.0, 0.0, 1.9]), v_mps=np.array([5.0, 0.0, 0.0]))


def _counting_initial_guess(calls):
    """straight_line_forecast, noting the horizon N of every call in ``calls``."""
    from tloc_core.initial_guess import straight_line_forecast

    def guess(robot, model, x, p, v, N):
        calls.append(N)
        return straight_line_forecast(robot, model, x, p, v, N)

    return guess


def test_a_refinement_warm_starts_and_a_new_goal_starts_from_the_initial_guess(params):
    """Goal 1 refined at tick 50 (p 5 mm off, T 10 ms later): no initial guess; the forecast is the
    previous gains, re-timed onto the new horizon, from the measured state. Goal 2: the initial guess."""
    calls = []
    settings = OptimiserSettings(estimate_disturbance=False)
    opt = Optimiser(params.robot, params.timing, settings=settings, initial_guess=_counting_initial_guess(calls))
    goal = Goal(**GOAL_A, T_tick=300, goal_id=1)
    opt.set_goal(goal)
    opt.update(np.zeros(12), 0)
    assert calls == [300]
    previous, plant, dt = opt.plan, _forecast_plant(opt), params.timing.firmware_period_s
    x50 = _roll_as_firmware(plant, [previous], np.zeros(12), 0, 50, dt)
    opt.set_goal(Goal(p_m=goal.p_m + [0.005, 0.0, 0.0], v_mps=goal.v_mps, T_tick=310, goal_id=1, revision=1))
    s = opt.update(x50, 50)
    assert calls == [300] and (s.goal_id, s.first_tick, s.N) == (1, 50, 260)
    # 250 gains left for 260 steps: step n uses gain 50 + floor(250 n / 260).
    from tloc_core.plant import simulate_policy

    stretched = previous.gains[50 + (np.arange(260) * 250) // 260]
    expected, _ = simulate_policy(plant, x50, stretched, None, dt)
    np.testing.assert_allclose(opt.plan.x_star, expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(opt.plan.x_star[0], x50)
    opt.set_goal(Goal(p_m=np.array([0.0, 0.0, 1.9]), v_mps=np.zeros(3), T_tick=600, goal_id=2))
    assert opt.plan is None
    opt.update(x50, 100)
    assert calls == [300, 500]


def test_retimed_stretches_and_compresses_the_schedule_proportionally():
    from tloc_core.optimiser import _retimed

    np.testing.assert_array_equal(_retimed(7, 7), np.arange(7))
    for M, N in [(250, 260), (260, 250), (3, 40), (40, 3), (1, 5)]:
        steps = _retimed(M, N)
        assert steps.shape == (N,) and steps[0] == 0 and steps.max() <= M - 1
        assert np.all(np.diff(steps) >= 0)
        np.testing.assert_array_less(np.abs(steps / M - np.arange(N) / N), 1.0 / min(M, N) + 1e-12)


def test_a_stale_revision_is_rejected_and_keeps_the_plan(optimiser):
    optimiser.set_goal(Goal(**GOAL_A, T_tick=300, goal_id=4, revision=2))  # the fixture's goal 4, refined
    optimiser.update(np.zeros(12), 0)
    plan = optimiser.plan
    for revision in (2, 1):
        with pytest.raises(ValueError, match=f"goal 4 revision {revision} is stale: expected a revision above 2"):
            optimiser.set_goal(Goal(**GOAL_A, T_tick=320, goal_id=4, revision=revision))
    assert optimiser.plan is plan and optimiser.goal.T_tick == 300
    with pytest.raises(ValueError, match="Goal.revision: expected an integer >= 0"):
        Goal(**GOAL_A, T_tick=300, revision=-1)
    with pytest.raises(ValueError, match="Goal.revision: expected an integer"):
        Goal(**GOAL_A, T_tick=300, revision=1.0)


def _closed_loop(params, opt, torque, end_tick, before_update):
    """Plant (with a constant torque), firmware and ``opt`` from rest up to end_tick;
    ``before_update[k](opt)`` runs just before the update at tick k. Returns d̂ of each update's plan."""
    from tloc_core.firmware import firmware_step
    from tloc_core.plant import plant_step

    plant, x, estimates, schedule = Plant.from_robot(params.robot), np.zeros(12), {}, None
    for k in range(end_tick):
        if k % params.timing.ticks_per_update == 0:
            before_update.get(k, lambda o: None)(opt)
            schedule = opt.update(x, k)
            estimates[k] = opt.plan.disturbance
        u, _ = firmware_step(schedule, k, x)
        x = plant_step(plant, x, u, torque, params.timing.firmware_period_s)
    return estimates


def test_the_disturbance_estimate_is_kept_across_refinements_and_goals(params):
    """A torque acting from tick 0: d̂ found by tick 100 stays through a refinement (150) and a new goal (300)."""
    torque = np.array([3.0, -4.0, 2.0])
    opt = Optimiser(params.robot, params.timing)
    opt.set_goal(Goal(**GOAL_A, T_tick=300, goal_id=1))
    def refine(o):
        o.set_goal(Goal(p_m=GOAL_A["p_m"] + [0, 0.004, 0], v_mps=GOAL_A["v_mps"], T_tick=300, goal_id=1, revision=1))

    def rest(o):
        o.set_goal(Goal(p_m=np.array([0, 0, 1.9]), v_mps=np.zeros(3), T_tick=600, goal_id=2))

    estimates = _closed_loop(params, opt, torque, 400, {150: refine, 300: rest})
    for k in (100, 150, 200, 250, 300, 350):  # off by at most 3.5e-4 N m (measured)
        np.testing.assert_allclose(estimates[k], torque, rtol=0, atol=1e-3, err_msg=f"tick {k}")


def test_forget_disturbance_drops_the_estimate_and_skips_one_estimate(params):
    torque = np.array([3.0, -4.0, 2.0])
    opt = Optimiser(params.robot, params.timing)
    opt.set_goal(Goal(**GOAL_A, T_tick=400, goal_id=1))
    forgotten = []
    estimates = _closed_loop(params, opt, torque, 350, {200: lambda o: (o.forget_disturbance(), forgotten.append(o.disturbance))})
    np.testing.assert_allclose(estimates[150], torque, rtol=0, atol=1e-3)
    np.testing.assert_array_equal(forgotten[0], np.zeros(3))
    np.testing.assert_array_equal(estimates[200], np.zeros(3))  # the residual at 200 would span the change
    # Estimated afresh from the plan made at 200 (with d̂ = 0): off by 0.043 N m (measured), as the first estimate is.
    np.testing.assert_allclose(estimates[250], torque, rtol=0, atol=0.15)
    np.testing.assert_array_equal(opt.disturbance, estimates[300])


def test_a_hand_over_from_a_forecast_state_keeps_the_disturbance_estimate(params):
    """The hand-over plans the next goal from the state the last schedule forecasts at T: nothing measured."""
    import copy

    torque = np.array([3.0, -4.0, 2.0])
    opt = Optimiser(params.robot, params.timing)
    opt.set_goal(Goal(**GOAL_A, T_tick=300, goal_id=1))
    _closed_loop(params, opt, torque, 251, {})
    found, at_T = opt.disturbance, opt.plan.x_star[-1]
    opt.set_goal(Goal(p_m=np.array([0, 0, 1.9]), v_mps=np.zeros(3), T_tick=600, goal_id=2))
    as_if_measured = copy.deepcopy(opt)
    opt.update(at_T, 300, measured=False)
    np.testing.assert_array_equal(opt.disturbance, found)
    as_if_measured.update(at_T, 300)  # the forecast's departure from the new gains' rollout, taken for a torque
    assert np.abs(as_if_measured.disturbance - found).max() > 0.1  # measured 0.35 N m


def test_warm_start_follows_a_moving_goal_better_than_restarting(params):
    """Tracker-like refinements every 50 ms (benchmarks/bench_refinement.py); on 6 goals the warm start's
    median errors at T measured 0.16 mm and 0.23 mm/s, restarting at every frame 0.44 mm and 1.96 mm/s."""
    import sys

    from stack import ROOT

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_refinement

    s = bench_refinement.summary(bench_refinement.compare(params, seeds=1, random_goals=3))
    warm, restart = s["warm"], s["restart"]
    assert warm["position_error_m"]["median"] < 0.5e-3 and warm["velocity_error_mps"]["median"] < 0.7e-3
    assert restart["position_error_m"]["median"] > 2.0 * warm["position_error_m"]["median"]
    assert restart["velocity_error_mps"]["median"] > 3.0 * warm["velocity_error_mps"]["median"]


def _goal_arrays(goal):
    """A scenario goal with p and v as arrays, for arithmetic."""
    return dataclasses.replace(goal, p_m=np.asarray(goal.p_m), v_mps=np.asarray(goal.v_mps))


def test_simulate_plays_goal_events(params):
    e = _goal_arrays(scenario("a").goals[0])
    plain = _run(params, e.p_m, e.v_mps, e.hit_time_s)
    # A new id at tick 0 replaces the (p, v, hit_time_s) goal before the first update: the same run, to the bit.
    elsewhere = _run(params, [0.3, 0.0, 1.5], np.zeros(3), 0.6,
                     goal_events=[(0, Goal(p_m=e.p_m, v_mps=e.v_mps, T_tick=300, goal_id=1))])
    np.testing.assert_array_equal(elsewhere.x, plain.x)
    # Refinements of goal 0 every 50 ms, the last 8 ms later and 6 mm off: the run ends at the last T, there.
    final = Goal(p_m=e.p_m + [0, 0.006, 0], v_mps=e.v_mps, T_tick=308, revision=5)
    events = [(50 * i, Goal(p_m=e.p_m + [0, 0.0012 * i, 0], v_mps=e.v_mps, T_tick=300 + 2 * i, revision=i))
              for i in range(1, 5)] + [(250, final)]
    refined = _run(params, e.p_m, e.v_mps, e.hit_time_s, goal_events=events)
    assert refined.goal is final and refined.x.shape == (309, 12) and refined.update_ticks == list(range(0, 301, 50))
    assert refined.position_error < 0.6e-3 and refined.velocity_error < 0.6e-3  # measured 0.20 mm, 0.18 mm/s


@pytest.mark.parametrize(
    "events, message",
    [
        ([(25, Goal(**GOAL_A, T_tick=300))], r"goal_events\[0\]: expected an update tick \(a multiple of 50\) after -1, got 25"),
        ([(100, Goal(**GOAL_A, T_tick=300, revision=1)), (50, Goal(**GOAL_A, T_tick=300, revision=2))],
         r"goal_events\[1\]: expected an update tick .* after 100, got 50"),
        ([(200, Goal(**GOAL_A, T_tick=200, revision=1))], r"goal_events\[0\]: expected T after the first tick planned at tick 200"),
        ([(0, "goal")], r"goal_events\[0\]: expected a pair \(tick, Goal\), got \(0, 'goal'\)"),
        ([Goal(**GOAL_A, T_tick=300)], r"goal_events\[0\]: expected a pair \(tick, Goal\)"),
        ([(50, Goal(**GOAL_A, T_tick=300, revision=0))], "goal 0 revision 0 is stale"),
    ],
)
def test_simulate_rejects_bad_goal_events(params, events, message):
    e = _goal_arrays(scenario("a").goals[0])
    with pytest.raises(ValueError, match=message):
        _run(params, e.p_m, e.v_mps, e.hit_time_s, goal_events=events)


@pytest.mark.parametrize("rho", [0.0, 1.0, 7.5])
def test_running_cost_is_vibration_plus_the_proximal_term(robot, params, rng, rho):
    opt = Optimiser(robot, params.timing, settings=OptimiserSettings(proximal_weight=rho))
    x_star, x = rng.normal(size=(40, 12)), rng.normal(size=(40, 12))
    Q, q, R = opt.running_costs(x_star, Weights())
    Q_vib = vibration_cost(Weights())
    xbar = np.concatenate([x, np.ones((40, 1))], axis=1)
    # x̄ᵀ Q x̄ + 2 q_nᵀ x̄ = x̄ᵀ Q_vib x̄ + ρ |x − x*_n|² (Eq. 32 plus the proximal term), written out.
    expected = np.einsum("ni,ij,nj->n", xbar, Q_vib, xbar) + rho * np.sum((x - x_star) ** 2, axis=1)
    got = np.einsum("ni,ij,nj->n", xbar, Q, xbar) + 2.0 * np.einsum("ni,ni->n", q, xbar)
    np.testing.assert_allclose(got, expected, rtol=3e-15)  # measured 7e-16
    np.testing.assert_array_equal(Q, Q.T)
    np.testing.assert_array_equal(R, torque_cost(Weights()))
    if rho == 0.0:
        np.testing.assert_array_equal(Q, Q_vib)
        np.testing.assert_array_equal(q, 0.0)
