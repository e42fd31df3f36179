"""The distributed stack end to end: real processes, real Zenoh sessions on loopback."""

import subprocess
import sys
import time

import numpy as np
import pytest

from pathlib import Path

from memory_stack import MemoryStack
from nodes.logs.mcap_file import RecordingFile
from nodes.run.config import load_run_config
from nodes.run.scenarios import scenario
from nodes.bus.transport import BusConfig, ZenohTransport
from protocol import tloc_pb2 as pb
from protocol import messages as msg
from stack import ROOT, env, launched, processes, run_config_file, unique_robot
from nodes.run.supervise import free_port
from nodes.experiments import run_experiment
from tloc_core.params import load_parameters

pytestmark = pytest.mark.timeout(400)


def _wait_for(predicate, timeout=120.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise TimeoutError(f"{what} not met within {timeout} s")


def _started(run):
    """The plant has started its clock (its log says so)."""
    path = run.run_dir / "plant.log"
    return path.exists() and "clock started" in path.read_text(errors="replace")


def _bus(run) -> ZenohTransport:
    """A test-side session on the run's bus (connects to launch's endpoint)."""
    return ZenohTransport(BusConfig(robot=run.robot, listen=(f"tcp/127.0.0.1:{free_port()}",), connect=(run.endpoint,)), "tester")


@pytest.mark.parametrize("name", ["a", "c"])
def test_lockstep_stack_equals_in_process_simulation(tmp_path, params, name):
    with launched(tmp_path, "--scenario", name) as run:
        assert run.wait() == 0, run.output
        got = run.result()[name]
    expected = run_experiment(scenario(name))
    np.testing.assert_allclose(got["final_state"], expected["final_state"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got["reached_position_m"], expected["reached_position_m"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got["reached_velocity_mps"], expected["reached_velocity_mps"], rtol=0, atol=1e-9)
    nodes = got["nodes"]
    assert nodes["plant"]["counters"]["ticks"] == 300 and nodes["plant"]["counters"].get("stale_commands", 0) == 0
    assert nodes["optimiser"]["counters"]["updates"] == 6
    assert got["completed"] and got["failed_nodes"] == []
    # launch recorded the run by default: every state and command is in the file, in sequence.
    recording = RecordingFile(got["recording"])
    sequences = {}
    for m in recording.messages():
        sequences.setdefault(m.key.rsplit("/", 1)[-1], []).append(m.sequence)
    assert recording.complete
    assert sequences["state"] == list(range(301)) and sequences["command"] == list(range(301))
    Path(got["recording"]).unlink()


def test_two_robots_on_one_network_never_hear_each_other(tmp_path, params):
    """Two stacks at once; the second connects to the first's endpoint too, so they share one Zenoh network."""
    with launched(tmp_path, "--scenario", "a") as first:
        with launched(tmp_path, "--scenario", "c", "--connect", first.endpoint) as second:
            assert first.wait() == 0, first.output
            assert second.wait() == 0, second.output
            a, c = first.result()["a"], second.result()["c"]
    np.testing.assert_allclose(a["final_state"], run_experiment(scenario("a"))["final_state"], atol=1e-9, rtol=0)
    np.testing.assert_allclose(c["final_state"], run_experiment(scenario("c"))["final_state"], atol=1e-9, rtol=0)
    for r in (a, c):
        counters = r["nodes"]["plant"]["counters"]
        assert counters["commands"] == 300 and counters.get("stale_commands", 0) == 0
        assert r["nodes"]["firmware"]["counters"].get("rejected", 0) == 0


def test_realtime_mode_runs_and_reports_lateness(tmp_path):
    with launched(tmp_path, "--scenario", "b", "--mode", "realtime") as run:
        code = run.wait()
        assert code == 0, run.output
        r = run.result()["b"]
    counters = r["nodes"]["plant"]["counters"]
    # Every node read mode and latency from the one file launch wrote: realtime's default latency is 10 ms.
    config = load_run_config(run.run_dir / "run-config.json")
    assert (config.mode, config.latency_ms, r["mode"], r["latency_ms"]) == ("realtime", 10, "realtime", 10)
    assert {"lateness_p50_us", "lateness_p99_us", "lateness_max_us", "missed_ticks"} <= set(counters)
    assert counters["ticks"] == 800
    # Real compute time is real latency here, and on a loaded two-core machine ticks are missed, so
    # accuracy is not lockstep's; but the controller acts: without it the bat would stay at rest (|Δv| = 5 m/s).
    assert r["velocity_error_mps"] < 0.5 and r["position_error_m"] < 0.05, (r["position_error_m"], r["velocity_error_mps"])


def test_killing_the_optimiser_mid_run(tmp_path):
    with launched(tmp_path, "--scenario", "batting") as run:
        pids = run.pids()
        _wait_for(lambda: _started(run), what="the run to start")
        time.sleep(0.5)
        subprocess.run(["kill", "-9", str(pids["optimiser"])], check=True)  # by PID
        code = run.wait()
        r = run.result()["batting"]
    assert code == 1, run.output  # a node failed: the exit code says so
    assert r["failed_nodes"] == ["optimiser"]
    fw = r["nodes"]["firmware"]
    assert fw["counters"]["optimiser_lost"] == 1 and "optimiser lost" in fw["last_error"]
    assert r["nodes"]["plant"]["counters"]["ticks"] == scenario("batting").end_tick  # the run completed
    assert "optimiser" in run.output


def test_killing_the_firmware_mid_run(tmp_path):
    with launched(tmp_path, "--scenario", "batting") as run:
        pids = run.pids()
        _wait_for(lambda: _started(run), what="the run to start")
        time.sleep(0.5)
        subprocess.run(["kill", "-9", str(pids["firmware"])], check=True)
        code = run.wait()
        r = run.result()["batting"]
    assert code == 1
    assert r["failed_nodes"] == ["firmware"]
    plant = r["nodes"]["plant"]
    assert plant["counters"]["firmware_lost"] >= 1 and plant["counters"]["ticks_without_command"] > 0
    assert "zero torque" in plant["last_error"]
    assert plant["counters"]["ticks"] == scenario("batting").end_tick


def _bad_payloads() -> list[bytes]:
    wrong_version = pb.State()
    wrong_version.header.schema_version = 7
    wrong_version.header.type = pb.MESSAGE_TYPE_STATE
    nan = pb.Command(tick=3, torque=[float("nan"), 0.0, 0.0])
    nan.header.schema_version, nan.header.type = msg.SCHEMA_VERSION, pb.MESSAGE_TYPE_COMMAND
    nan.header.robot, nan.header.publisher = "x", "y"
    good = msg.Goal(header=msg.Header(robot="x", publisher="y", sequence=0), id=1, position=np.zeros(3),
                    velocity=np.zeros(3), hit_time_ns=1, q_p=1, q_v=1, q_vib=1, r_tau=1).encode()
    return [b"\x00\xffgarbage\x13", wrong_version.SerializeToString(), good[:-3], nan.SerializeToString()]


def test_bad_messages_to_every_topic_of_a_running_stack(tmp_path):
    """Garbage, wrong version, truncated and NaN payloads on every key: logged, counted, nothing crashes or changes."""
    with launched(tmp_path, "--scenario", "batting") as run:
        _wait_for(lambda: _started(run), what="the run to start")
        tester = _bus(run)
        try:
            keys = [f"tloc/{run.robot}/{t}" for t in ("state", "command", "gains", "goal", "disturbance", "clock")]
            keys += [f"tloc/{run.robot}/status/forged"]
            for _ in range(3):
                for key in keys:
                    for payload in _bad_payloads():
                        tester.session.put(key, payload)
                time.sleep(0.2)
        finally:
            tester.close()
        assert run.wait() == 0, run.output
        r = run.result()["batting"]
    for node in ("plant", "firmware", "optimiser"):
        assert r["nodes"][node]["counters"]["rejected"] >= 4, node
    # Nothing lost: the run equals the undisturbed node logic bit for bit.
    reference = MemoryStack(scenario("batting")).run()
    for goal in r["goals"]:
        np.testing.assert_allclose(goal["final_state"], reference.states_at[goal["tick"]], atol=1e-9, rtol=0)


def test_goal_in_the_past_is_reported_and_ignored(tmp_path):
    with launched(tmp_path, "--scenario", "batting") as run:
        _wait_for(lambda: _started(run), what="the run to start")
        tester = _bus(run)
        try:
            goal = msg.Goal(header=tester.header("goal"), id=99, position=np.array([0.3, 0.0, 1.85]),
                            velocity=np.zeros(3), hit_time_ns=1_000_000, q_p=5e6, q_v=5e6, q_vib=1.0, r_tau=0.01)
            time.sleep(0.5)
            tester.publish("goal", goal)
            time.sleep(0.5)
        finally:
            tester.close()
        assert run.wait() == 0, run.output
        r = run.result()["batting"]
    opt = r["nodes"]["optimiser"]
    assert opt["counters"]["goals_rejected"] == 1
    assert "optimiser" in run.log("optimiser") and "goal 99: expected T after the current time" in run.log("optimiser")
    assert all(g["position_error_m"] < 1e-3 for g in r["goals"])


def test_disturb_command_against_a_running_stack(tmp_path):
    with launched(tmp_path, "--scenario", "batting") as run:
        _wait_for(lambda: _started(run), what="the run to start")
        out = subprocess.run(
            [sys.executable, "-m", "nodes.disturb", "--torque", "5", "0", "1", "--at", "2.0", "--until", "2.1",
             "--robot", run.robot, "--connect", run.endpoint, "--listen", f"tcp/127.0.0.1:{free_port()}"],
            cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60,
        )
        assert out.returncode == 0, out.stdout + out.stderr
        assert "acknowledged" in out.stderr
        assert run.wait() == 0, run.output
        r = run.result()["batting"]
    assert r["nodes"]["plant"]["counters"]["disturbances_received"] == 1


def test_nodes_find_each_other_only_through_configured_endpoints(tmp_path, params):
    """No launch: four node processes told one endpoint (the test's session); a session without it hears nothing."""
    robot, hub = unique_robot(), free_port()
    config = run_config_file(tmp_path, robot, "a")

    def join():
        return ["--config", str(config), "--connect", f"tcp/127.0.0.1:{hub}", "--listen", f"tcp/127.0.0.1:{free_port()}"]

    argvs = [[sys.executable, "-m", f"nodes.{name}", *join()] for name in ("plant", "firmware", "optimiser", "goal")]
    listener = ZenohTransport(BusConfig(robot=robot, listen=(f"tcp/127.0.0.1:{hub}",)), "listener", subscribe=("state",))
    stranger = ZenohTransport(BusConfig(robot=robot, listen=(f"tcp/127.0.0.1:{free_port()}",)), "stranger", subscribe=("state",))
    try:
        with processes(*argvs) as procs:
            plant = procs[0]
            out, _ = plant.communicate(timeout=300)
            assert plant.returncode == 0, out
            assert "done at tick 300" in out
        states = []
        while (event := listener.receive(0)) is not None:
            states.append(event.message)
        assert stranger.receive(0) is None  # multicast scouting is off: without an endpoint, nothing
    finally:
        stranger.close()
        listener.close()
    assert [s.tick for s in states] == list(range(301))
    np.testing.assert_allclose(states[-1].x, run_experiment(scenario("a"))["final_state"], atol=1e-9, rtol=0)


@pytest.mark.parametrize("module", ["launch.py", "nodes.plant", "nodes.firmware", "nodes.optimiser", "nodes.goal", "nodes.disturb"])
def test_help(module):
    argv = [sys.executable, module] if module.endswith(".py") else [sys.executable, "-m", module]
    out = subprocess.run([*argv, "--help"], cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "--robot" in out.stdout and "--connect" in out.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["--latency-ms", "-1"], "--latency-ms: expected >= 0"),
        (["--scenario", "z"], "unknown scenario 'z'"),
    ],
)
def test_launch_bad_arguments(args, message):
    out = subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and message in out.stderr


def test_disturb_bad_input():
    out = subprocess.run([sys.executable, "-m", "nodes.disturb", "--torque", "nan", "0", "0", "--robot", unique_robot()],
                         cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--torque: expected 3 finite numbers" in out.stderr


def test_launch_with_live_viewer_saves_a_complete_rerun_file(tmp_path):
    from test_viewer import rrd_contents

    with launched(tmp_path, "--scenario", "c", "--viewer") as run:
        assert run.wait() == 0, run.output
        r = run.result()["c"]
    rows, _, blueprints = rrd_contents(Path(r["rerun_file"]))
    assert rows["/plots/q"] == 301 and rows["/plots/u"] == 301 and rows["/world/goal"] == 1
    assert blueprints == 1
    Path(r["rerun_file"]).unlink()
    Path(r["recording"]).unlink()


def test_params_perturbs_the_stacks_plant_as_monte_carlo_does_in_process(tmp_path):
    """--params gives the plant another robot; the controller keeps the nominal model: the stack's run equals
    the in-process run on that plant, and differs from the nominal one."""
    text = (ROOT / "tloc_core/data/doggy.toml").read_text()
    perturbed = text.replace("stiffness_nm_per_rad = [1500.0, 1500.0, 1500.0]", "stiffness_nm_per_rad = [1350.0, 1650.0, 1500.0]")
    assert perturbed != text
    path = tmp_path / "perturbed.toml"
    path.write_text(perturbed)
    with launched(tmp_path, "--scenario", "a", "--params", str(path), "--no-record") as run:
        assert run.wait() == 0, run.output
        got = run.result()["a"]
    plant_robot = load_parameters(path).robot
    expected = run_experiment(scenario("a"), plant_robot=plant_robot)
    np.testing.assert_allclose(got["final_state"], expected["final_state"], rtol=0, atol=1e-9)
    assert np.max(np.abs(np.subtract(expected["final_state"], run_experiment(scenario("a"))["final_state"]))) > 1.0  # measured 4.7
