"""The distributed stack end to end: real processes, real Zenoh sessions on loopback."""

import subprocess
import sys
import time

import numpy as np
import pytest

from pathlib import Path

from memory_stack import MemoryStack
from nodes.logs.mcap_file import RecordingFile
from nodes.run.scenarios import scenario
from nodes.bus.transport import BusConfig, ZenohTransport
from protocol import keys
from protocol import tloc_pb2 as pb
from protocol import messages as msg
from stack import ROOT, env, launched, processes, unique_robot
from nodes.run.supervise import free_port
from nodes.experiments import run_experiment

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
    return ZenohTransport(BusConfig(robot=run.robot, listen=(f"tcp/127.0.0.1:{free_port()}",), connect=(run.endpoint,),
                                    run_id=run.run_id), "tester")


@pytest.mark.parametrize("name", ["a", "c"])
def test_lockstep_stack_equals_in_process_simulation(tmp_path, params, name):
    with launched(tmp_path, "--scenario", name) as run:
        assert run.wait() == 0, run.output
        got = run.result()[name]
    expected = run_experiment(params, name)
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
    np.testing.assert_allclose(a["final_state"], run_experiment(params, "a")["final_state"], atol=1e-9, rtol=0)
    np.testing.assert_allclose(c["final_state"], run_experiment(params, "c")["final_state"], atol=1e-9, rtol=0)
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


def _hostile(robot: str, run_id: int) -> dict[str, list[bytes]]:
    """Per topic, well-formed messages of this run that no node may act on: ticks 2**64-1, T = 2**63-1 ns,
    a header naming another robot; and a Status of a node that is not the run's."""
    from flood import foreign_messages

    def changed(data: bytes, topic: str, **fields) -> bytes:
        m = keys.TOPIC_MESSAGES[topic]._PB.FromString(data)
        for name, value in fields.items():
            setattr(m.header if name == "robot" else m, name, value)
        return m.SerializeToString()

    ours = foreign_messages(robot, run_id)  # well-formed, of this run
    huge = {"state": "tick", "update_state": "tick", "command": "tick", "gains": "first_tick", "clock": "tick",
            "goal": "hit_time_ns", "disturbance": "start_ns", "status": "sim_time_ns"}
    return {topic: [changed(data, topic, **{huge[topic]: 2**63 - 1 if huge[topic].endswith("_ns") else 2**64 - 1}),
                    changed(data, topic, robot="evil")] for topic, data in ours.items()}


def test_bad_messages_to_every_topic_of_a_running_stack(tmp_path):
    """Garbage, wrong version, truncated and NaN payloads on every key, as they come (another run's, or none) and
    ending with this run's id; ticks of 2**64-1, a goal at T = 2**63-1 ns, headers naming another robot; forged
    Status: dropped or rejected, counted, no node dies, launch's table and the result do not change."""
    with launched(tmp_path, "--scenario", "batting") as run:
        _wait_for(lambda: _started(run), what="the run to start")
        tester = _bus(run)
        tail = msg.header_tail(run.run_id)
        forged = msg.Status(header=msg.Header(robot=run.robot, publisher="plant", sequence=0, run_id=run.run_id),
                            node="forged", state=msg.NodeState.FAILED, sim_time_ns=0, counters={"ticks": 1})
        impostor = msg.Status(header=msg.Header(robot=run.robot, publisher="tester", sequence=0, run_id=run.run_id),
                              node="plant", state=msg.NodeState.FAILED, sim_time_ns=0, counters={"ticks": 1})
        try:
            time.sleep(1.0)  # until the tester's session has learnt every subscriber (puts before that are lost)
            topics = ("state", "update_state", "command", "gains", "goal", "disturbance", "clock")
            hostile = _hostile(run.robot, run.run_id)
            for _ in range(3):
                for topic in (*topics, "status"):
                    key = f"tloc/{run.robot}/status/forged" if topic == "status" else f"tloc/{run.robot}/{topic}"
                    for payload in _bad_payloads():
                        tester.session.put(key, payload)
                        tester.session.put(key, payload + tail)
                    for payload in hostile[topic]:
                        tester.session.put(key, payload)
                tester.session.put(f"tloc/{run.robot}/status/forged", forged.encode())
                tester.session.put(f"tloc/{run.robot}/status/plant", impostor.encode())
                time.sleep(0.2)
        finally:
            tester.close()
        assert run.wait() == 0, run.output
        r = run.result()["batting"]
    subscribed = {"plant": 4, "firmware": 3, "optimiser": 3}  # command, disturbance, clock, status / state, gains, status / ...
    for node, n in subscribed.items():
        counters = r["nodes"][node]["counters"]
        # Per subscribed topic and round: 4 bad payloads ending with this run's id, 2 hostile ones (status: 2 forged
        # ones more, which are well-formed: a node only notes that it hears them).
        assert counters["rejected"] >= 3 * 6 * n - 3 * 2, (node, counters)
        assert sum(v for k, v in counters.items() if k.startswith("foreign.")) >= 3 * 4 * n, (node, counters)
        assert r["exit_codes"][node] == 0
    assert set(r["nodes"]) == {"plant", "firmware", "optimiser", "recorder"}, r["nodes"].keys()  # no "forged"
    assert r["nodes"]["plant"]["counters"]["ticks"] == scenario("batting").end_tick  # not the impostor's 1
    assert r["foreign_status_ignored"] >= 6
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
             "--robot", run.robot, "--connect", run.endpoint, "--listen", f"tcp/127.0.0.1:{free_port()}",
             "--run-id", str(run.run_id)],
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
    py = [sys.executable, "-m"]

    def join():
        return ["--robot", robot, "--connect", f"tcp/127.0.0.1:{hub}", "--listen", f"tcp/127.0.0.1:{free_port()}",
                "--run-id", "7"]

    argvs = [
        [*py, "nodes.plant", *join(), "--scenario", "a"],
        [*py, "nodes.firmware", *join()],
        [*py, "nodes.optimiser", *join()],
        [*py, "nodes.goal", *join(), "--scenario", "a"],
    ]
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
    np.testing.assert_allclose(states[-1].x, run_experiment(params, "a")["final_state"], atol=1e-9, rtol=0)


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
        (["--scenario", "z"], "invalid choice"),
        (["--run-id", "0"], "--run-id: expected an id >= 1"),
        (["--run-id", "x1"], "--run-id: expected an integer 0 <= id < 2**64, got 'x1'"),
        (["--run-id", str(2**64)], "--run-id: expected an integer 0 <= id < 2**64"),
    ],
)
def test_launch_bad_arguments(args, message):
    out = subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and message in out.stderr


@pytest.mark.parametrize("module", ["nodes.plant", "nodes.firmware", "nodes.optimiser", "nodes.goal", "nodes.recorder",
                                    "nodes.disturb"])
def test_a_node_of_a_run_needs_the_run_id(module):
    """Guessing the run (from the first clock or goal heard) would let a replay or another stack capture the node."""
    extra = ["--torque", "0", "0", "0"] if module == "nodes.disturb" else []
    out = subprocess.run([sys.executable, "-m", module, "--robot", unique_robot(), *extra], cwd=ROOT, env=env(),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--run-id: expected the id of the run this node is part of" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_disturb_bad_input():
    out = subprocess.run([sys.executable, "-m", "nodes.disturb", "--torque", "nan", "0", "0", "--robot", unique_robot(),
                          "--run-id", "1"],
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


_UNDISTURBED: dict[str, dict] = {}


def _undisturbed(params, name: str) -> dict:
    if name not in _UNDISTURBED:
        _UNDISTURBED[name] = run_experiment(params, name)
    return _UNDISTURBED[name]


def _assert_undisturbed(r: dict, expected: dict) -> None:
    """Bit for bit the in-process run: final state, reached position and velocity, and the peak torque."""
    np.testing.assert_array_equal(r["final_state"], expected["final_state"])
    np.testing.assert_array_equal(r["peak_torque_nm"], expected["peak_torque_nm"])
    for field in ("reached_position_m", "reached_velocity_mps"):  # computed from the state here and there: an ulp apart
        np.testing.assert_allclose(r[field], expected[field], rtol=0, atol=1e-12, err_msg=field)
    assert r["completed"] and r["failed_nodes"] == []


@pytest.fixture(scope="module")
def recording_of_a(tmp_path_factory) -> Path:
    """A recording of scenario a (launch records by default), for replays onto other runs."""
    tmp = tmp_path_factory.mktemp("recorded")
    with launched(tmp, "--scenario", "a") as run:
        assert run.wait() == 0, run.output
        return Path(run.result()["a"]["recording"])


@pytest.mark.parametrize("topics", ["status", "all"])
def test_a_replay_onto_a_starting_stack_does_not_drive_it(tmp_path, params, recording_of_a, topics):
    """A recording replayed in a loop on the robot of a stack that is starting (every node connects to the replay):
    its Clock, its plant's RUNNING Status, its goals, states, commands are another run's, so no node takes them;
    the run is the undisturbed one and launch exits 0 because its goals were reached."""
    robot, port = unique_robot(), free_port()
    replay = [sys.executable, "-m", "nodes.replay", str(recording_of_a), "--loop", "--rate", "2", "--robot", robot,
              "--listen", f"tcp/127.0.0.1:{port}", *(["--topics", topics] if topics != "all" else [])]
    with processes(replay) as (replaying,):
        with launched(tmp_path, "--scenario", "a", "--connect", f"tcp/127.0.0.1:{port}", robot=robot) as run:
            assert run.wait() == 0, run.output
            r = run.result()["a"]
        assert replaying.poll() is None, "expected the replay to be still looping"
    _assert_undisturbed(r, _undisturbed(params, "a"))
    for node in ("plant", "firmware", "optimiser", "recorder"):
        foreign = sum(v for k, v in r["nodes"][node]["counters"].items() if k.startswith("foreign."))
        assert foreign > 0, (node, r["nodes"][node]["counters"])  # the replay reached it, and was dropped
    assert r["launch_bus_counters"].get("foreign.status", 0) > 0


def test_a_flood_on_every_key_changes_nothing(tmp_path, params):
    """≈ 3 000 payloads/s (random bytes, and well-formed messages of another run) on every key of a lockstep run:
    each is dropped for a few bytes' test, the result is bit for bit the undisturbed one, the logs stay small."""
    robot, port = unique_robot(), free_port()
    flood = [sys.executable, str(ROOT / "tests" / "flood.py"), "--robot", robot, "--listen", f"tcp/127.0.0.1:{port}",
             "--rate", "300", "--seconds", "120"]
    with processes(flood) as (flooding,):
        assert flooding.stdout.readline().strip() == "flooding"
        with launched(tmp_path, "--scenario", "c", "--connect", f"tcp/127.0.0.1:{port}", robot=robot) as run:
            assert run.wait() == 0, run.output
            r = run.result()["c"]
            logs = {node: len(run.log(node)) for node in ("plant", "firmware", "optimiser", "goal", "recorder")}
        assert flooding.poll() is None, "expected the flood to last the whole run"
    _assert_undisturbed(r, _undisturbed(params, "c"))
    for node in ("plant", "firmware", "optimiser", "recorder"):
        foreign = sum(v for k, v in r["nodes"][node]["counters"].items() if k.startswith("foreign."))
        assert foreign > 1000, (node, r["nodes"][node]["counters"])
    assert max(logs.values()) < 20_000, logs  # a line per second at most for the drops, not one per payload
