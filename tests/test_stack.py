"""The distributed stack end to end: real processes, real Zenoh sessions on loopback."""

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_game_nodes import assert_same_throw

from nodes.bus.transport import BusConfig, Received, ZenohTransport
from nodes.experiments import run_experiment
from nodes.logs.mcap_file import RecordingFile
from nodes.plant import MISSED_LOGGED
from nodes.run.config import load_run_config
from nodes.run.scenarios import ScriptedDisturbance, scenario
from nodes.run.supervise import free_port
from protocol import keys
from protocol import messages as msg
from protocol import tloc_pb2 as pb
from tloc_core.params import load_parameters

from acceptance import FACTOR, assert_batting_goals
from memory_stack import MemoryStack
from stack import REALTIME, ROOT, env, launched, processes, run_config_file, unique_robot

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


def _running(pid: int) -> bool:
    """Whether the process runs (exists and is not a zombie launch has yet to reap)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in "ZX"
    except (FileNotFoundError, ProcessLookupError):
        return False


def _bus(run) -> ZenohTransport:
    """A test-side session on the run's bus (connects to launch's endpoint)."""
    return ZenohTransport(BusConfig(robot=run.robot, listen=(f"tcp/127.0.0.1:{free_port()}",), connect=(run.endpoint,),
                                    run_id=run.run_id), "tester")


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
    assert got["completed"] and got["failed_nodes"] == [] and got["failures"] == []
    # launch recorded the run by default: every state and command is in the file, in sequence.
    recording = RecordingFile(got["recording"])
    sequences = {}
    for m in recording.messages():
        sequences.setdefault(m.key.rsplit("/", 1)[-1], []).append(m.sequence)
    assert recording.complete
    assert sequences["state"] == list(range(301)) and sequences["command"] == list(range(301))
    Path(got["recording"]).unlink()


def _catch_throw(seed: int) -> dict:
    """The in-process game's JSON of throw 0 of the catch scenario seeded ``seed`` (default camera)."""
    from nodes.run.scenarios import catch_scenario
    from tloc_core.ball import default_ball_world
    from tloc_core.game import make_game, play_throw, throw_rngs

    sc = catch_scenario(1, seed, "default")
    return play_throw(make_game(sc.params, default_ball_world()), sc.throws[0], rng=throw_rngs(seed, 0)[1]).as_dict()


def test_lockstep_catch_equals_the_in_process_game(tmp_path):
    """One generated throw as processes (plant with world and camera, firmware, optimiser, tracker, thrower,
    recorder) against tloc_core.game.play_throw: every JSON key of the issue to 1e-9 (times crossed the wire
    as integer ns), and the ball game's messages are in the recording."""
    with launched(tmp_path, "--scenario", "catch", "--throws", "1", "--seed", "1") as run:
        assert run.wait() == 0, run.output
        got = run.result()["catch"]
    expected = _catch_throw(1)
    (throw,) = got["throws"]
    assert expected["hit"] and throw["hit"] and throw["goal_revisions"] == expected["goal_revisions"] > 5
    assert_same_throw(throw, expected)
    assert got["summary"]["hit_rate"] == 1.0 and got["completed"] and got["failed_nodes"] == []
    counts = {}
    for m in RecordingFile(got["recording"]).messages():
        topic = m.key.rsplit("/", 1)[-1]
        counts[topic] = counts.get(topic, 0) + 1
    assert counts["throw"] == 1 and counts["impact"] == 1 and counts["camera"] == counts["ball"] == 75 + 1
    Path(got["recording"]).unlink()


@REALTIME
def test_realtime_catch_hits(tmp_path):
    """The ball game in realtime, the optimiser's real compute time as latency: the throw is hit near where
    lockstep hits it. Where the hit lands depends on when the optimiser's answers come, and this test shares
    two cores with the suite's other worker: alone on the host a run hit 7.8 and 17.2 µs before lockstep,
    but with six to eight busy loops beside it (nine runs) and in one CI run it hit up to 3.68 ms earlier,
    its landing error up to 351 mm off lockstep's (314 mm) and its rest error up to 2.13 mm (lockstep
    0.07); the bounds are 3x those."""
    with launched(tmp_path, "--scenario", "catch", "--throws", "1", "--seed", "1", "--mode", "realtime",
                  "--no-record") as run:
        assert run.wait() == 0, run.output
        (throw,) = run.result()["catch"]["throws"]
    lockstep = _catch_throw(1)
    assert throw["hit"], throw
    assert abs(throw["contact_time_s"] - lockstep["contact_time_s"]) < FACTOR * 3.68e-3, throw["contact_time_s"]
    assert abs(throw["landing_error_m"] - lockstep["landing_error_m"]) < FACTOR * 0.351, throw["landing_error_m"]
    assert throw["rest_error_m"] < FACTOR * 2.13e-3, throw["rest_error_m"]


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


@REALTIME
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
    # Real compute time is real latency here, yet the result hardly depends on the load: a missed tick waits
    # for its command, and a late schedule applies from the tick it arrives with the gains from there on.
    # Measured in 18 runs of `launch.py --scenario b --mode realtime` at load averages 2.9-9.1 (up to four
    # busy loops beside it), 63-633 ticks missed, p99 lateness 3.3-10.4 ms: |Δp| 0.00574-0.00600 mm,
    # |Δv| 6.68e-5-6.85e-5 m/s (lockstep: 0.00588 mm). The bounds are 3x the worst of them: far above
    # the ±3 % that load made, far below what a regression makes (b in-process with Eq. 38 instead of
    # the exact zero-order hold: 0.57 mm; the controller not acting at all: |Δv| = 5 m/s).
    assert r["position_error_m"] < FACTOR * 0.00600e-3, r["position_error_m"]
    assert r["velocity_error_mps"] < FACTOR * 0.0685e-3, r["velocity_error_mps"]


def test_killing_the_optimiser_mid_run(tmp_path):
    with launched(tmp_path, "--scenario", "batting") as run:
        pids = run.pids()
        _wait_for(lambda: _started(run), what="the run to start")
        time.sleep(0.2)  # mid-run on a quick host too (lockstep batting: ~1.3 s at a real-time factor of 2.7)
        # The goal node stays on the bus until launch stops it: a peer leaving mid-run costs every session a
        # route update (a missed realtime tick 0.2 s into every run when it left then).
        assert _running(pids["goal"])
        subprocess.run(["kill", "-9", str(pids["optimiser"])], check=True)  # by PID
        code = run.wait()
        r = run.result()["batting"]
    assert code == 1, run.output  # a node failed: the exit code says so
    assert "stopped (SIGTERM)" in run.log("goal")
    assert r["failed_nodes"] == ["optimiser"]
    fw = r["nodes"]["firmware"]
    assert fw["counters"]["optimiser_lost"] == 1 and "optimiser lost" in fw["last_error"]
    plant = r["nodes"]["plant"]["counters"]
    assert plant["ticks"] == scenario("batting").end_tick  # the run went on to its end
    # ... but the last schedule ended at its goal's T, and from then on the robot had no control.
    assert plant["unscheduled_commands"] > 2000, plant
    assert "run FAILED: node optimiser exited with code -9" in run.output
    assert f"run FAILED: the firmware held safe (zero-torque) commands on {plant['unscheduled_commands']} ticks" in run.output
    assert "run complete" not in run.output and not r["completed"]


def test_killing_the_firmware_mid_run(tmp_path):
    with launched(tmp_path, "--scenario", "batting") as run:
        pids = run.pids()
        _wait_for(lambda: _started(run), what="the run to start")
        time.sleep(0.2)
        subprocess.run(["kill", "-9", str(pids["firmware"])], check=True)
        code = run.wait()
        r = run.result()["batting"]
    assert code == 1
    assert r["failed_nodes"] == ["firmware"]
    plant = r["nodes"]["plant"]
    assert plant["counters"]["firmware_lost"] >= 1 and plant["counters"]["ticks_without_command"] > 0
    assert "zero torque" in plant["last_error"]
    assert plant["counters"]["ticks"] == scenario("batting").end_tick
    assert "run FAILED: node firmware exited with code -9" in run.output
    assert f"run FAILED: the plant applied zero torque on {plant['counters']['ticks_without_command']} ticks" in run.output
    assert "run complete" not in run.output


@REALTIME
def test_realtime_plant_keeps_its_clock_while_the_firmware_is_stopped(tmp_path):
    """SIGSTOP the firmware for the last 0.5 s of a realtime run: the plant ticks on at 1 kHz on zero torque,
    counting each such tick as missed. (It used to block 50 ms per tick, and then every put to the
    stopped peer's full socket.)"""
    with launched(tmp_path, "--scenario", "b", "--mode", "realtime") as run:
        pids = run.pids()
        _wait_for(lambda: _started(run), what="the run to start")
        time.sleep(0.3)
        os.kill(pids["firmware"], signal.SIGSTOP)  # by PID
        try:
            _wait_for(lambda: "done at tick" in run.log("plant"), timeout=30.0, what="the plant to finish")
        finally:
            os.kill(pids["firmware"], signal.SIGCONT)
        code = run.wait()
        r = run.result()["b"]
    plant = r["nodes"]["plant"]["counters"]
    assert plant["ticks"] == 800
    # Every node is alive and exits 0, yet the robot went without control: the run failed, and says why.
    assert code == 1 and r["failed_nodes"] == [], run.output
    assert r["failures"] == [f"the plant applied zero torque on {plant['ticks_without_command']} ticks without a "
                             "command (it lost the firmware 1 time)"], run.output
    assert "run complete" not in run.output
    # Stopped from ~0.3 s of sim time to the end, less the 100 ms the plant waits before it declares the
    # firmware lost: 400-600 measured; under heavy load host stalls of the firmware add some (731 seen).
    assert 300 <= plant["ticks_without_command"] <= 800, plant
    assert plant["missed_ticks"] >= plant["ticks_without_command"]
    # The first missed ticks are logged one by one, naming tick and lateness; the rest only counted.
    missed = re.findall(r"missed tick (\d+): (.*) ([\d]+) µs after its deadline", run.log("plant"))
    assert len(missed) == MISSED_LOGGED and [int(t) for t, _, _ in missed] == sorted(int(t) for t, _, _ in missed)
    assert any(why.startswith("no command (firmware lost):") for _, why, _ in missed), missed
    # Measured 0.62 alone and 0.35 at a load average of 15 on 2 cores (the 100 ms wait and a slow start of a
    # 0.8 s run); waiting 50 ms per tick gave < 0.05.
    assert r["real_time_factor"] > 0.2, r["real_time_factor"]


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
            "goal": "hit_time_ns", "disturbance": "start_ns", "status": "sim_time_ns", "throw": "release_time_ns",
            "camera": "tick", "ball": "tick", "impact": "contact_time_ns"}
    return {topic: [changed(data, topic, **{huge[topic]: 2**63 - 1 if huge[topic].endswith("_ns") else 2**64 - 1}),
                    changed(data, topic, robot="evil")] for topic, data in ours.items()}


def test_bad_messages_to_every_topic_of_a_running_stack(tmp_path):
    """Garbage, wrong version, truncated and NaN payloads on every key, as they come (another run's, or none) and
    ending with this run's id; ticks of 2**64-1, a goal at T = 2**63-1 ns, headers naming another robot; forged
    Status: dropped or rejected, counted, no node dies, launch's table and the result do not change."""
    with launched(tmp_path, "--scenario", "batting") as run:
        # On the bus before the nodes start, the tester's session learns every subscriber while they warm up
        # (puts before that are lost): then it sends at once, well before a quick host ends the 3.6 s run.
        run.wait_for_line(r"^tloc: scenario batting")
        tester = _bus(run)
        _wait_for(lambda: _started(run), what="the run to start")
        tail = msg.header_tail(run.run_id)
        forged = msg.Status(header=msg.Header(robot=run.robot, publisher="plant", sequence=0, run_id=run.run_id),
                            node="forged", state=msg.NodeState.FAILED, sim_time_ns=0, counters={"ticks": 1})
        impostor = msg.Status(header=msg.Header(robot=run.robot, publisher="tester", sequence=0, run_id=run.run_id),
                              node="plant", state=msg.NodeState.FAILED, sim_time_ns=0, counters={"ticks": 1})
        try:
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
                time.sleep(0.1)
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


def _goal(tester, goal_id: int, tick: int) -> msg.Goal:
    return msg.Goal(header=tester.header("goal"), id=goal_id, position=np.array([0.3, 0.0, 1.85]), velocity=np.zeros(3),
                    hit_time_ns=tick * 1_000_000, q_p=5e6, q_v=5e6, q_vib=1.0, r_tau=0.01)


def test_goals_sent_to_a_running_stack_that_cannot_be_met_fail_the_run(tmp_path):
    """A goal in the past is rejected; one accepted but never planned is missed: it has the T of a scenario goal
    and a larger id, so it is never the earliest goal (ties go by id) until its T has passed. The scenario's own
    goals are still reached, but two goals sent to the run were not met: exit code 1, a line each. (Nothing
    here races the run: a goal due before the next update, the way to miss one that once was used, lost that
    race on a quick host.)"""
    tied = scenario("batting").goal_ticks()[-2]  # goal 7's T: 3.1 s
    with launched(tmp_path, "--scenario", "batting") as run:
        run.wait_for_line(r"^tloc: scenario batting")  # on the bus before the nodes start: it learns their subscriptions
        tester = ZenohTransport(BusConfig(robot=run.robot, listen=(f"tcp/127.0.0.1:{free_port()}",),
                                          connect=(run.endpoint,), run_id=run.run_id), "tester", subscribe=("gains",))
        try:
            deadline = time.monotonic() + 120
            while not (isinstance(event := tester.receive(0.1), Received) and event.message.first_tick >= 100):
                assert time.monotonic() < deadline, "no schedule from tick 100 on"  # the optimiser is at 100 or later
            tester.publish("goal", _goal(tester, 99, 1))  # T = 1 ms, passed
            tester.publish("goal", _goal(tester, 98, tied))
        finally:
            tester.close()
        code = run.wait()
        r = run.result()["batting"]
    opt = r["nodes"]["optimiser"]
    assert (opt["counters"].get("goals_rejected"), opt["counters"].get("goals_missed")) == (1, 1), opt
    assert "goal 99: expected T after the current time" in run.log("optimiser")
    assert_batting_goals([g["position_error_m"] for g in r["goals"]], [g["velocity_error_mps"] for g in r["goals"]])
    assert code == 1, run.output
    last = opt["last_error"]
    assert r["failures"] == [f"the optimiser rejected 1 goal (its last error: {last})",
                             f"the optimiser missed 1 goal (its last error: {last})"], run.output
    assert last.startswith("goal 98: its time T = ") and "passed before it could be planned for" in last
    assert "run FAILED: the optimiser missed 1 goal" in run.output and "run complete" not in run.output


def _disturb(run, torque, at_s, until_s) -> list[str]:
    return [sys.executable, "-m", "nodes.disturb", "--torque", *map(str, torque), "--at", str(at_s), "--until", str(until_s),
            "--robot", run.robot, "--connect", run.endpoint, "--listen", f"tcp/127.0.0.1:{free_port()}",
            "--run-id", str(run.run_id)]


def test_two_disturb_commands_against_a_running_stack_both_act_from_their_tick(tmp_path):
    """Two injectors at once: each is acknowledged, each is applied, and the motion leaves the run without it
    exactly at its tick (every disturb process used to publish as ("disturb", 0): the second was taken
    for a re-send of the first and dropped)."""
    first, second = ((5.0, 0.0, 1.0), 2.0, 2.1), ((0.0, -4.0, 2.0), 2.5, 2.6)
    with launched(tmp_path, "--scenario", "batting") as run:
        _wait_for(lambda: _started(run), what="the run to start")
        with processes(_disturb(run, *first), _disturb(run, *second)) as injectors:
            outputs = [p.communicate(timeout=60)[0] for p in injectors]
            assert [p.returncode for p in injectors] == [0, 0], outputs
        assert all("acknowledged" in out for out in outputs), outputs
        assert run.wait() == 0, run.output
        r = run.result()["batting"]
    plant = r["nodes"]["plant"]["counters"]
    assert plant["disturbances_received"] == 2
    assert len([k for k in plant if k.startswith("disturbances_from.disturb-")]) == 2  # two identities
    recorded = {m.tick: m.x for m in (msg.State.decode(item.data) for item in RecordingFile(r["recording"]).messages()
                                      if item.key == f"tloc/{run.robot}/state")}
    sc = scenario("batting")

    def first_difference(*disturbances) -> int:
        reference = MemoryStack(replace(sc, disturbances=tuple(ScriptedDisturbance(*d) for d in disturbances))).run()
        return next(t for t in sorted(recorded) if not np.allclose(recorded[t], reference.trajectory[t], atol=1e-9, rtol=0))

    assert first_difference() == 2001  # the first acts from tick 2000 on: State(2001) is the first it moves
    assert first_difference(first) == 2501  # with the first alone the run is the same up to the second's tick
    Path(r["recording"]).unlink()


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


@pytest.mark.parametrize("module", ["launch.py", "nodes.plant", "nodes.firmware", "nodes.optimiser", "nodes.goal", "nodes.disturb",
                                    "nodes.tracker"])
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
        (["--scenario", "catch", "--throws", "0"], "--throws: expected an integer >= 1, got 0"),
        (["--scenario", "catch", "--camera", "blurry"], "invalid choice"),
        (["--scenario", "throw", "--release", "3.9", "-0.6", "-1", "--velocity", "-3.4", "0.9", "6.2"],
         "Throw.release_m: the ball's centre at z = -1.0 m is below the ground"),
        (["--scenario", "throw", "--release", "3.9", "-0.6", "1.2", "--velocity", "-3.4", "nan", "6.2"],
         "Throw.velocity_mps: expected 3 finite numbers"),
        (["--scenario", "throw", "--release", "3.9", "-0.6", "1.2", "--velocity", "-3.4", "0.9", "6.2",
          "--target", "0.2", "0", "1.5"], "Throw.target_m: [0.2, 0.0, 1.5] is inside the robot's reach"),
        (["--scenario", "throw", "--release", "3.9", "-0.6", "1.2"], "--release, --velocity: expected both"),
        (["--scenario", "a", "--throws", "2"], "--throws: scenario a is no ball game"),
        (["--robot", "a/*"], "--robot: 'a/*' contains '/'"),
        (["--run-id", "0"], "--run-id: expected an id >= 1"),
        (["--run-id", "x1"], "--run-id: expected an integer 0 <= id < 2**64, got 'x1'"),
        (["--run-id", str(2**64)], "--run-id: expected an integer 0 <= id < 2**64"),
    ],
)
def test_launch_bad_arguments(args, message):
    out = subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and message in out.stderr
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr and out.stdout == "", out.stderr


def test_the_recorder_needs_the_run_id():
    """Guessing the run (from the first clock or goal heard) would let a replay or another stack capture the node.
    (The nodes of a run take the run id from the run configuration; nodes.disturb without --run-id from the one
    launch serves.)"""
    out = subprocess.run([sys.executable, "-m", "nodes.recorder", "--robot", unique_robot()], cwd=ROOT, env=env(),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--run-id: expected the id of the run this node is part of" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize(
    "module, args, message",
    [
        ("nodes.plant", ["--command-timeout-ms", "-5"], "argument --command-timeout-ms: expected a positive number, got -5"),
        ("nodes.firmware", ["--robot", "a/*"], "argument --robot: robot name: 'a/*' contains '/'"),
        ("nodes.optimiser", ["--zenoh-config", "/nonexistent.json5"], "argument --zenoh-config: expected a Zenoh JSON5 config"),
        ("nodes.recorder", ["--listen", "tcp/127.0.0.1:99999"], "argument --listen: expected a port in 0..65535"),
    ],
)
def test_node_bad_arguments(module, args, message):
    out = subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and message in out.stderr and out.stderr.count("\n") == 1, out.stderr


def _usage_error(capsys, *args: str) -> str:
    """launch's checks in process (the same parse_args the command line runs): exit code 2, one line on stderr."""
    import launch

    with pytest.raises(SystemExit) as exit_:
        launch.parse_args(list(args))
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1, err
    return err


def test_launch_refuses_every_argument_it_cannot_run_with_before_it_starts(tmp_path, capsys):
    a_file, a_dir = tmp_path / "file", tmp_path / "dir"
    a_file.write_text("x")
    a_dir.mkdir()
    bad_config = tmp_path / "zenoh.json5"
    bad_config.write_text("{ mode: ")
    ok = ["--recordings", str(tmp_path / "rec")]
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cases = [
            (["--zenoh-config", str(tmp_path / "absent.json5")], "--zenoh-config: expected a Zenoh JSON5 config file"),
            (["--zenoh-config", str(bad_config)], "not a configuration Zenoh can read"),
            (["--port", "99999"], "--port: expected 0 (a free one) to 65535, got 99999"),
            (["--port", "-1"], "--port: expected 0 (a free one) to 65535, got -1"),
            (["--port", str(port)], f"--port: cannot listen on 127.0.0.1:{port}: Address already in use"),
            (["--listen", f"tcp/127.0.0.1:{port}"], f"--listen: cannot listen on 127.0.0.1:{port}"),
            (["--connect", "127.0.0.1:7447"], "--connect: expected an endpoint <tcp|udp|tls|quic|ws>/<host>:<port>"),
            (["--connect", "tcp/127.0.0.1:0"], "--connect: expected a port in 1..65535"),
            (["--listen", "tcp/localhost"], "--listen: expected an endpoint"),
            (["--robot", "a/*"], "--robot: 'a/*' contains '/'"),
            (["--recordings", str(a_file)], "--recordings: expected a writable directory, got"),
            (["--recordings", "/proc"], "--recordings: expected a writable directory, got '/proc'"),  # not even root writes there
            ([*ok, "--run-dir", str(a_file / "logs")], "--run-dir: expected a writable directory"),
            ([*ok, "--json", str(a_dir)], "--json: expected a writable file"),
            ([*ok, "--json", "/proc/result.json"], "--json: expected a writable file"),
            (["--start-timeout-s", "-1"], "--start-timeout-s: expected a positive number of seconds, got -1.0"),
            (["--run-timeout-s", "nan"], "--run-timeout-s: expected a positive number of seconds, got nan"),
            (["--latency-ms", "300"], "--latency-ms: expected less than the earliest goal's T = 300 ms of scenario a"),
            (["--scenario", "batting", "--latency-ms", "400"], "earliest goal's T = 400 ms of scenario batting"),
        ]
        for args, message in cases:
            assert message in _usage_error(capsys, *args), args
    assert not (a_dir / "result.json").exists() and a_file.read_text() == "x"  # the checks leave nothing behind
    import launch

    assert launch.parse_args([*ok, "--json", str(tmp_path / "r.json"), "--latency-ms", "299"]).latency_ms == 299
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--torque", "nan", "0", "0"], "--torque: expected 3 finite numbers"),
        (["--torque", "1e308", "0", "0"], "--torque: expected at most 1000 N m per axis (robot.max_disturbance_nm)"),
        (["--torque", "1", "0", "0", "--at", "1e308"], "--at: expected a time in [0, 1e+06] s, got 1e+308"),  # was an OverflowError
        (["--torque", "1", "0", "0", "--at", "1", "--until", "0.5"], "--until: expected a time after --at = 1.0 s"),
        (["--torque", "1", "0", "0", "--connect", "localhost:7447"], "argument --connect: expected an endpoint"),
        (["--torque", "1", "0", "0", "--timeout-s", "nan"], "argument --timeout-s: expected a positive number, got nan"),
    ],
)
def test_disturb_bad_input(args, message):
    out = subprocess.run([sys.executable, "-m", "nodes.disturb", *args, "--robot", unique_robot(), "--run-id", "1"],
                         cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and message in out.stderr and out.stderr.count("\n") == 1, out.stderr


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


@contextlib.contextmanager
def _small_disk(path: Path, size: str):
    """A tmpfs of ``size`` at ``path`` (needs root and mount; skips otherwise), unmounted on the way out."""
    path.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=True)


def test_a_full_disk_fails_the_recording_not_the_run_and_says_where(tmp_path):
    """The recording runs out of space mid-run: the recorder says so on Status and goes on counting what it cannot
    write; launch keeps the result (it follows the goal-tick states live) and names the file and the cause. It
    used to die with a traceback at close, and launch blamed the run ("ended before T")."""
    with _small_disk(tmp_path / "small", "64k") as small, launched(tmp_path, "--scenario", "a", "--recordings", str(small)) as run:
        code = run.wait()
        r = run.result()["a"]
        size = Path(r["recording"]).stat().st_size
    assert code == 1, run.output
    recorder = r["nodes"]["recorder"]
    assert recorder["state"] == "FAILED" and recorder["counters"]["write_errors"] == 1
    assert recorder["counters"]["unwritten"] > 0 and r["exit_codes"]["recorder"] == 1
    assert r["failures"] == [f"the recording is incomplete: {recorder['counters']['unwritten']} messages not written "
                             f"(cannot write the recording {r['recording']}: No space left on device; it ends at its "
                             "last complete chunk, later messages are counted as unwritten)"], run.output
    assert "Traceback" not in run.log("recorder") and size <= 64 * 1024
    # The run itself went right, and its result is the lockstep one.
    np.testing.assert_allclose(r["final_state"], run_experiment(scenario("a"))["final_state"], atol=1e-9, rtol=0)
    assert r["peak_torque_nm"] is None and "peak |u| per axis: unknown (the recording is incomplete)" in run.output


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


_UNDISTURBED: dict[str, dict] = {}


def _undisturbed(params, name: str) -> dict:
    if name not in _UNDISTURBED:
        _UNDISTURBED[name] = run_experiment(scenario(name))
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
