"""Scenario files: today's scenarios load to today's values, a file round-trips, a bad file is named.

The expected values are typed in by hand from the paper's Section 8 (the
experiments' goals, disturbance, friction and Monte Carlo spreads, as the
parameter file held them before they became scenario files); batting's goals
are recomputed here from their definition (hit directions on the bat's
sphere, velocities tangent to it, 4 decimals), sharing no code with the files.
"""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from nodes.run.scenarios import SCENARIO_DIR, ScenarioError, load_scenario, scenario, scenario_names
from tloc_core.optimiser import OptimiserSettings
from tloc_core.params import Weights
from tloc_core.scenario import MonteCarlo, Scenario, ScenarioGoal, ScriptedDisturbance, scenario_from_dict, scenario_to_dict

from stack import ROOT, env

HIT = ((0.0, 0.0, 1.9), (5.0, 0.0, 0.0))
TODAY = {
    "elasticity": ("8.1, Table 1", [((0.45, 0.636, 1.45), (0.0, -1.0, 1.414), 0.5)], (), False, None),
    "a": ("8.2, Table 2", [(*HIT, 0.3)], (), False, None),
    "b": ("8.2", [(*HIT, 0.8)], (), False, None),
    "c": ("8.2", [(*HIT, 0.3)], (ScriptedDisturbance((10.0, 0.0, 2.0), 0.054),), False, None),
    "friction": ("8.3", [(*HIT, 0.3)], (), True, None),
    "montecarlo-BK": ("8.4", [(*HIT, 0.3)], (), False, MonteCarlo(100, 20140101, 0.10, 0.0)),
    "montecarlo-BKD": ("8.4", [(*HIT, 0.3)], (), False, MonteCarlo(100, 20140102, 0.10, 0.10)),
}


def _batting_goals() -> list[tuple]:
    pivot, arm = np.array([0.0, 0.0, 1.0]), 0.9
    rest = ((0.0, 0.0, 1.9), (0.0, 0.0, 0.0))
    goals, t = [], 0.0
    for direction, hint, speed in (((0, 0, 1), (1, 0, 0), 5.0), ((0.5, 0.7, -0.5), (0, -1, 1), 1.7),
                                   ((-0.6, 0.3, 0.6), (0, 1, 0.5), 3.0), ((0.2, -0.7, 0.55), (-1, 0, 0.3), 4.0)):
        d = np.array(direction, dtype=float) / np.linalg.norm(direction)
        p = (pivot + arm * d).round(4)
        r = p - pivot
        tangent = np.array(hint, dtype=float) - (np.array(hint) @ r) / (r @ r) * r
        v = (speed * tangent / np.linalg.norm(tangent)).round(4)
        t += 0.4
        goals.append((tuple(p.tolist()), tuple(v.tolist()), round(t, 3)))
        t += 0.5
        goals.append((*rest, round(t, 3)))
    return goals


def _expected(name: str) -> Scenario:
    if name == "batting":
        paper, goals, disturbances, friction, mc = "8.5", _batting_goals(), (), False, None
    else:
        paper, goals, disturbances, friction, mc = TODAY[name]
    return Scenario(name, scenario(name).description, tuple(ScenarioGoal(p, v, T, Weights()) for p, v, T in goals),
                    disturbances, friction, paper=paper, monte_carlo=mc, settings=OptimiserSettings(), mode="lockstep",
                    latency_ms=None)


@pytest.mark.parametrize("name", [*TODAY, "batting"])
def test_todays_scenarios_load_to_todays_values(name):
    assert scenario(name) == _expected(name)


def test_the_files_are_todays_scenarios_and_no_more():
    assert set(scenario_names()) == {*TODAY, "batting", "catch", "throw"}


def test_batting_hits_lie_on_the_sphere_and_move_along_it(robot):
    for g in scenario("batting").goals:
        r = np.subtract(g.p_m, robot.pivot_m)
        assert abs(np.linalg.norm(r) - robot.arm_length_m) < 1e-4
        assert abs(r @ g.v_mps) < 1e-3 * max(1.0, np.linalg.norm(g.v_mps))


@pytest.mark.parametrize("name", scenario_names())
def test_a_scenario_round_trips_through_its_table(name, params):
    sc = scenario(name)
    assert scenario_from_dict(name, scenario_to_dict(sc), params) == sc


def test_goal_weights_and_settings_override_the_defaults(params):
    sc = scenario_from_dict("x", {
        "mode": "realtime", "latency_ms": 7,
        "goals": [{"p_m": [0, 0, 1.9], "v_mps": [0, 0, 0], "hit_time_s": 0.5, "weights": {"q_p": 1e3}}],
        "disturbances": [{"torque_nm": [1, 2, 3], "start_s": 0.1, "end_s": 0.2}],
        "optimiser": {"iterations_per_update": 3, "estimate_disturbance": False, "proximal_weight": 0},
    }, params)
    assert sc.goals[0].weights == dataclasses.replace(params.weights, q_p=1e3)
    assert sc.settings == OptimiserSettings(iterations_per_update=3, estimate_disturbance=False, proximal_weight=0.0)
    assert (sc.mode, sc.latency_ms, sc.disturbances[0].end_s, sc.end_tick) == ("realtime", 7, 0.2, 500)


GOAL = '[[goals]]\np_m = [0, 0, 1.9]\nv_mps = [0, 0, 0]\nhit_time_s = 0.5\n'


@pytest.mark.parametrize("text, message", [
    ("", "goals: missing"),
    ("speed = 3\n" + GOAL, "speed: unknown key"),
    (GOAL.replace("[0, 0, 1.9]", "[0, 1.9]"), r"goals\[0\].p_m: expected 3 numbers, got \[0, 1.9\]"),
    (GOAL.replace("0.5", "-1"), r"goals\[0\].hit_time_s: expected a positive number"),
    (GOAL.replace("0.5", '"soon"'), r"goals\[0\].hit_time_s: expected a finite number, got 'soon'"),
    (GOAL + GOAL, "goals: expected strictly increasing hit_time_s"),
    ('mode = "fast"\n' + GOAL, "mode: expected 'lockstep' or 'realtime', got 'fast'"),
    ("latency_ms = 2.5\n" + GOAL, "latency_ms: expected a whole number >= 0"),
    (GOAL + "weights = { q_z = 1 }\n", r"goals\[0\].weights.q_z: unknown key"),
    (GOAL + "[plant]\nfriction = 1\n", "plant.friction: expected true or false, got 1"),
    (GOAL + "[plant.monte_carlo]\nruns = 0\nseed = 1\n", "plant.monte_carlo.runs: expected a whole number >= 1"),
    (GOAL + '[optimiser]\ndiscretisation = "rk4"\n', "optimiser.discretisation: expected 'zoh' or 'euler'"),
    (GOAL + "[optimiser]\niterations = 3\n", "optimiser.iterations: unknown key"),
    (GOAL + "[[disturbances]]\ntorque_nm = [1, 0, 0]\nstart_s = 0.2\nend_s = 0.1\n", r"disturbances\[0\].end_s: expected a number >= 0.2"),
    ("goals = [", "Expected"),  # not TOML at all
])
def test_a_bad_file_is_named_with_its_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=f"^{path}: .*{message}" if message != "Expected" else str(path)) as info:
        load_scenario(path)
    assert "\n" not in str(info.value)


def test_an_unknown_name_lists_the_files():
    with pytest.raises(ScenarioError, match=r"unknown scenario 'z'; expected one of \['a', "):
        load_scenario("z")


@pytest.mark.parametrize("argv", [["launch.py", "--scenario"], ["-m", "nodes.experiments"]])
def test_the_command_lines_say_which_file_and_key_in_one_line(tmp_path, argv):
    path = tmp_path / "bad.toml"
    path.write_text(GOAL.replace("0.5", "-1"))
    out = subprocess.run([sys.executable, *argv, str(path)],
                         cwd=ROOT, env=env(), capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    lines = [line for line in out.stderr.splitlines() if str(path) in line]
    assert len(lines) == 1 and "goals[0].hit_time_s: expected a positive number, got -1" in lines[0], out.stderr
    assert "Traceback" not in out.stderr


def test_every_scenario_file_is_in_the_package_directory():
    assert SCENARIO_DIR == ROOT / "scenarios" and all((SCENARIO_DIR / f"{n}.toml").exists() for n in scenario_names())
