"""The run configuration: one file for every node of a run, resolved by launch, read by the nodes."""

import dataclasses
import json
import subprocess
import sys

import pytest

from nodes.run.config import RunConfig, RunConfigError, load_run_config, resolve
from nodes.run.scenarios import scenario

from stack import ROOT, env, run_config_file, unique_robot


@pytest.mark.parametrize("name, mode, latency", [("a", "lockstep", 0), ("batting", "realtime", 10), ("c", "realtime", 3)])
def test_launch_resolves_the_latency_for_the_mode(name, mode, latency):
    sc = dataclasses.replace(scenario(name), mode=mode, latency_ms=3 if name == "c" else None)
    config = resolve(sc, robot="r1")
    assert (config.mode, config.latency_ms) == (mode, latency)


@pytest.mark.parametrize("name", ["a", "c", "friction", "batting"])
def test_the_file_round_trips(tmp_path, name):
    sc = dataclasses.replace(scenario(name), settings=dataclasses.replace(scenario(name).settings, iterations_per_update=2))
    config = resolve(sc, robot="r1", run_id="x-1")
    back = RunConfig.from_json(config.to_json(), "test")
    assert back == config and back.scenario == config.scenario and back.settings.iterations_per_update == 2
    assert back.params.robot.arm_length_m == config.params.robot.arm_length_m


def test_params_perturbs_the_plant_only(tmp_path):
    text = (ROOT / "tloc_core/data/doggy.toml").read_text().replace("stiffness_nm_per_rad = [1500.0, 1500.0, 1500.0]",
                                                                    "stiffness_nm_per_rad = [1400.0, 1500.0, 1600.0]")
    path = tmp_path / "perturbed.toml"
    path.write_text(text)
    config = RunConfig.from_json(resolve(scenario("a"), robot="r1", plant_params_path=path).to_json(), "test")
    assert config.plant_params().robot.stiffness_nm_per_rad.tolist() == [1400.0, 1500.0, 1600.0]
    assert config.params.robot.stiffness_nm_per_rad.tolist() == [1500.0] * 3  # the controller's model is nominal


def test_a_bad_plant_file_and_monte_carlo_are_refused(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[robot]\ngravity_mps2 = -1\n")
    with pytest.raises(RunConfigError, match=str(path)):
        resolve(scenario("a"), robot="r1", plant_params_path=path)
    with pytest.raises(RunConfigError, match="Monte Carlo scenario runs many plants, in-process only"):
        resolve(scenario("montecarlo-BK"), robot="r1")


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("robot"), "robot: missing"),
    (lambda d: d.update(format=7), "format: expected 1, got 7"),
    (lambda d: d["scenario"].pop("latency_ms"), "scenario.latency_ms: missing"),
    (lambda d: d["scenario"]["goals"][0].update(p_m=[1, 2]), r"goals\[0\].p_m: expected 3 numbers"),
])
def test_a_bad_configuration_file_is_named(tmp_path, change, message):
    data = json.loads(resolve(scenario("a"), robot="r1").to_json())
    change(data)
    path = tmp_path / "run-config.json"
    path.write_text(json.dumps(data))
    with pytest.raises(RunConfigError, match=f"{path}: .*{message}"):
        load_run_config(path)


@pytest.mark.parametrize("node", ["plant", "firmware", "optimiser", "goal"])
def test_a_node_refuses_another_robot_than_its_configuration(tmp_path, node):
    config = run_config_file(tmp_path, "r1")
    out = subprocess.run([sys.executable, "-m", f"nodes.{node}", "--config", str(config), "--robot", "r2"],
                         cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        f"python -m nodes.{node}: error: --robot 'r2': the run configuration is robot 'r1'"], out.stderr


def test_a_node_without_configuration_says_so(tmp_path):
    out = subprocess.run([sys.executable, "-m", "nodes.firmware", "--robot", unique_robot(), "--config-timeout-s", "1"],
                         cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "no run configuration on tloc/" in out.stderr and "is launch running" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_launch_gives_every_node_the_same_file_and_no_separate_settings(tmp_path):
    import launch
    from nodes.bus.transport import BusConfig

    args = launch.parse_args(["--scenario", "c", "--mode", "realtime", "--latency-ms", "7", "--robot", "r1"])
    commands = launch.node_commands(args, BusConfig(robot="r1"), "tcp/127.0.0.1:1", tmp_path / "run-config.json")
    assert set(commands) == {"plant", "firmware", "optimiser", "goal"}
    for argv in commands.values():
        assert argv[argv.index("--config") + 1] == str(tmp_path / "run-config.json")
        assert not {"--mode", "--latency-ms", "--scenario", "--iterations"} & set(argv)
    assert (args.config.mode, args.config.latency_ms) == ("realtime", 7)
