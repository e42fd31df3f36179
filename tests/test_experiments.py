"""The paper's experiments: the acceptance bounds, and the command line."""

import json
import subprocess
import sys

import numpy as np
import pytest

from nodes.experiments import run_experiment
from nodes.run.scenarios import scenario
from tloc_core.experiments import EXPERIMENT_ORDER, goal_scenario

# (position bound [m], velocity bound [m/s]) per experiment.
BOUNDS = {"a": (0.5e-3, 0.005), "b": (0.5e-3, 0.005), "friction": (0.5e-3, 0.005), "elasticity": (1.0e-3, 0.01), "c": (1.0e-3, 0.01)}
KEYS = {
    "desired_position_m", "desired_velocity_mps", "reached_position_m", "reached_velocity_mps",
    "position_error_m", "velocity_error_mps", "peak_torque_nm", "final_state",
}


@pytest.fixture(scope="module")
def results(params):
    return {name: run_experiment(scenario(name)) for name in BOUNDS}


@pytest.mark.parametrize("name", sorted(BOUNDS))
def test_acceptance_bounds(results, name):
    r = results[name]
    assert KEYS <= set(r)
    p_bound, v_bound = BOUNDS[name]
    assert r["position_error_m"] <= p_bound
    assert r["velocity_error_mps"] <= v_bound
    assert len(r["final_state"]) == 12 and len(r["peak_torque_nm"]) == 3
    np.testing.assert_allclose(
        np.linalg.norm(np.subtract(r["reached_position_m"], r["desired_position_m"])), r["position_error_m"]
    )


def test_more_time_needs_less_torque(results):
    """Experiment b (T = 0.8 s) peaks lower than a (T = 0.3 s): the paper's point about time."""
    assert max(results["b"]["peak_torque_nm"]) < max(results["a"]["peak_torque_nm"])


@pytest.mark.parametrize("name, bound", [("montecarlo-BK", 5e-3), ("montecarlo-BKD", 25e-3)])
def test_monte_carlo(params, name, bound):
    r = run_experiment(scenario(name), workers=2)
    errors = np.array(r["position_errors_m"])
    assert len(errors) == 100 and len(r["velocity_errors_mps"]) == 100
    assert errors.max() <= bound
    assert r["position_error_max_m"] == errors.max() and r["position_error_median_m"] == np.median(errors)
    assert len(set(errors.tolist())) > 90  # the plants really differ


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
