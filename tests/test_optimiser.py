"""Algorithm 1: interface, bad input, convergence, arbitrary and unreachable goals."""

import numpy as np
import pytest

from acceptance import FACTOR
from tloc_core.kinematics import f_kin
from tloc_core.optimiser import Goal, Optimiser, OptimiserSettings
from tloc_core.params import Weights
from tloc_core.plant import Plant, simulate_policy
from tloc_core.sim import Disturbance, simulate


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
    with pytest.raises(ValueError, match="Goal.T_tick: expected an integer tick"):
        Goal(p_m=np.zeros(3), v_mps=np.zeros(3), T_tick=0.3)
    with pytest.raises(ValueError, match="weights.q_p: expected a positive"):
        Weights(q_p=-1.0)
    with pytest.raises(ValueError, match="forecast: expected 'nonlinear' or 'linear'"):
        OptimiserSettings(forecast="quadratic")
    with pytest.raises(ValueError, match="proximal_weight"):
        OptimiserSettings(proximal_weight=-1.0)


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
    e = params.experiment(name)
    one = _run(params, e.p_m, e.v_mps, e.hit_time_s)
    three = _run(params, e.p_m, e.v_mps, e.hit_time_s, settings=OptimiserSettings(iterations_per_update=3))
    assert np.linalg.norm(one.reached_position - three.reached_position) < FACTOR * moved_m
    assert three.position_error < FACTOR * error_m


def _random_goals(robot, rng, n):
    goals = []
    while len(goals) < n:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        p = robot.pivot_m + robot.arm_length_m * d
        if p[2] < 1.3:
            continue
        t = rng.normal(size=3)
        t -= (t @ d) * d
        goals.append((p, t / np.linalg.norm(t) * rng.uniform(0.0, 5.0), rng.uniform(0.3, 0.8)))
    return goals


def test_random_reachable_goals(params):
    measured_m = (0.2910e-3, 0.0714e-3, 0.0257e-3, 0.0703e-3, 0.1074e-3)  # |Δp| of each goal
    for (p, v, T), error_m in zip(_random_goals(params.robot, np.random.default_rng(2014), 5), measured_m, strict=True):
        r = _run(params, p, v, T)
        assert r.position_error < FACTOR * error_m, (p, v, T, r.position_error)


def test_disturbance_estimate_finds_a_constant_torque(params):
    """A torque present from the start is recovered from the measured motion."""
    torque = np.array([3.0, -4.0, 2.0])
    e = params.experiment("a")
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
    e = params.experiment("a")
    r = _run(params, e.p_m, e.v_mps, e.hit_time_s, latency_ticks=10)
    assert r.update_ticks[0] == 0 and r.schedules_applied[:10].max() == 0  # safe command until the first schedule is due
    assert r.position_error < FACTOR * 0.0219e-3  # measured


def test_nonlinear_forecast_is_where_the_policy_really_goes(params):
    """What the nonlinear forecast buys: the linearisation points x*_n are the motion the plant makes under
    the previous policy; the paper's linear forecast (Eq. 18-19) strays from it where the motion is large.

    On elasticity (where the README's table shows the forecast's effect), the second update's forecast from
    the measured state, against the plant (RK4, 10 substeps) driven by the first schedule from that state.
    Measured: max |q* − q| 4.4e-8 rad (nonlinear) and 0.085 rad (linear); the bat at T 2.9 nm and 6.85 mm apart.
    """
    e, robot = params.experiment("elasticity"), params.robot
    run = _run(params, e.p_m, e.v_mps, e.hit_time_s, weights=e.weights)
    k = run.update_ticks[1]
    apart = {}
    for forecast in ("nonlinear", "linear"):
        opt = Optimiser(robot, params.timing, settings=OptimiserSettings(forecast=forecast))
        opt.set_goal(run.goal)
        first = opt.update(run.x[0], 0)
        second = opt.update(run.x[k], k)
        moved, _ = simulate_policy(Plant.from_robot(robot), run.x[k], first.gains[k:], None, params.timing.firmware_period_s)
        bat_apart = np.linalg.norm(f_kin(robot, second.forecast[-1, :3]) - f_kin(robot, moved[-1, :3]))
        apart[forecast] = (np.abs(second.forecast[:, :3] - moved[:, :3]).max(), bat_apart)
    assert apart["nonlinear"][0] < FACTOR * 4.4e-8 and apart["nonlinear"][1] < FACTOR * 2.9e-9, apart
    assert apart["linear"][0] > 0.085 / FACTOR and apart["linear"][1] > 6.85e-3 / FACTOR, apart
