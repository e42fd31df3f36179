"""The paper's experiments: the acceptance bounds, what each measure beyond the paper buys, and the command line."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from nodes.experiments import run_experiment
from nodes.run.scenarios import scenario
from tloc_core.experiments import EXPERIMENT_ORDER, goal_scenario
from tloc_core.optimiser import OptimiserSettings

from acceptance import FACTOR, MONTE_CARLO, experiment_bounds, measured

SINGLE = ("elasticity", "a", "b", "c", "friction")
KEYS = {
    "desired_position_m", "desired_velocity_mps", "reached_position_m", "reached_velocity_mps",
    "position_error_m", "velocity_error_mps", "peak_torque_nm", "final_state",
}


@pytest.fixture(scope="module")
def results(params):
    return {name: run_experiment(scenario(name)) for name in SINGLE}


@pytest.mark.parametrize("name", SINGLE)
def test_acceptance_bounds(results, name):
    r = results[name]
    assert KEYS <= set(r)
    p_bound, v_bound, u_bound = experiment_bounds(name)  # tests/acceptance.py: 3x measured (1.5x the torque)
    assert r["position_error_m"] <= p_bound
    assert r["velocity_error_mps"] <= v_bound
    assert max(r["peak_torque_nm"]) <= u_bound
    assert len(r["final_state"]) == 12 and len(r["peak_torque_nm"]) == 3
    np.testing.assert_allclose(
        np.linalg.norm(np.subtract(r["reached_position_m"], r["desired_position_m"])), r["position_error_m"]
    )


def test_more_time_needs_less_torque(results):
    """Experiment b (T = 0.8 s) peaks lower than a (T = 0.3 s): the paper's point about time."""
    assert max(results["b"]["peak_torque_nm"]) < max(results["a"]["peak_torque_nm"])


@pytest.mark.parametrize("name", sorted(MONTE_CARLO))
def test_monte_carlo(params, name):
    r = run_experiment(scenario(name), workers=2)
    errors = np.array(r["position_errors_m"])
    assert len(errors) == 100 and len(r["velocity_errors_mps"]) == 100
    # measured; the bounds are 3x (BKD's max, 21.7 mm, is within the paper's 25 mm of Figure 11)
    (p_median, p_max), (v_median, v_max) = MONTE_CARLO[name]
    assert np.median(errors) <= FACTOR * p_median and errors.max() <= FACTOR * p_max
    assert np.median(r["velocity_errors_mps"]) <= FACTOR * v_median and max(r["velocity_errors_mps"]) <= FACTOR * v_max
    assert r["position_error_max_m"] == errors.max() and r["position_error_median_m"] == np.median(errors)
    assert len(set(errors.tolist())) > 90  # the plants really differ


# What each measure beyond the paper buys (README, "What each measure bought"): the default against the
# default with that one measure off, on the experiment where the README's table shows the effect.
# The default must stay within 3x of its measured value (tests/acceptance.py), and the measure off must
# be worse by at least a third of the measured ratio. Measured off with the scenario's settings replaced by
# OFF[measure].
OFF = {
    "disturbance estimate": OptimiserSettings(estimate_disturbance=False),
    "proximal term": OptimiserSettings(proximal_weight=0.0),
    "exact zero-order hold": OptimiserSettings(discretisation="euler"),  # Eq. 38 instead
}


@pytest.mark.parametrize(
    "measure, name, quantity, measured_off",
    [
        ("disturbance estimate", "c", "velocity_error_mps", 2.06e-3),  # on: 0.164e-3 m/s, ratio 12.6
        ("disturbance estimate", "friction", "position_error_m", 0.210e-3),  # on: 0.0066 mm, ratio 32
        ("proximal term", "elasticity", "position_error_m", 156e-3),  # on: 0.30 mm, ratio 520: diverges without
        ("exact zero-order hold", "a", "position_error_m", 1.13e-3),  # on: 0.021 mm, ratio 54
        ("exact zero-order hold", "c", "velocity_error_mps", 13.7e-3),  # on: 0.164e-3 m/s, ratio 83
    ],
)
def test_what_each_measure_buys(params, results, measure, name, quantity, measured_off):
    on, off = results[name][quantity], run_experiment(dataclasses.replace(scenario(name), settings=OFF[measure]))[quantity]
    measured_on = measured(name, quantity)
    assert on <= FACTOR * measured_on, (measure, name, on)
    assert off / on >= (measured_off / measured_on) / FACTOR, (measure, name, on, off)


def test_goal_rejects_bad_time(params):
    with pytest.raises(ValueError, match="at least one firmware step"):
        goal_scenario(params, p=[0, 0, 1.9], v=[0, 0, 0], hit_time_s=0.0002)


def _cli(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "nodes.experiments", *args], capture_output=True, text=True, timeout=timeout
    )


def test_cli_help():
    out = _cli("--help")
    assert out.returncode == 0
    for word in ("--all", "--json", "goal", "--latency-ms", "Table 3", *EXPERIMENT_ORDER):
        assert word in out.stdout


def test_cli_runs_experiment_and_goal_with_json(tmp_path):
    path = tmp_path / "r.json"
    out = _cli("a", "goal", "--p", "0.3", "0.5", "1.6", "--v", "0", "-1", "0", "--T", "0.4", "--json", str(path), "--no-progress")
    assert out.returncode == 0, out.stderr
    assert "reached p [mm]" in out.stdout and "goal" in out.stdout
    data = json.loads(path.read_text())["experiments"]
    assert set(data) == {"a", "goal"}
    assert KEYS <= set(data["goal"])
    assert data["goal"]["desired_position_m"] == [0.3, 0.5, 1.6]


@pytest.mark.parametrize(
    "args, message",
    [
        (["nonsense"], "unknown scenario 'nonsense'"),
        ([], "name at least one experiment"),
        (["goal", "--p", "0", "0", "1.9"], "goal needs --p"),
        (["goal", "--p", "0", "0", "1.9", "--v", "0", "0", "0", "--T", "-1"], "hit_time_s"),
    ],
)
def test_cli_bad_input(args, message):
    out = _cli(*args, "--no-progress")
    assert out.returncode == 2
    assert message in out.stderr
