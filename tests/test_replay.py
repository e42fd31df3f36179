"""Replay: selection, timing and re-rooting, files cut short or not MCAP, and --verify against a live firmware."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from nodes.logs.mcap_file import RecordingFile
from nodes.recorder import McapRecorder
from nodes.replay import ClockTick, Payload, Selection, paced, replay_items, verify_plan
from nodes.run.supervise import free_port
from protocol import keys
from protocol.messages import Clock, Command, Header, Message, State

from recordings import FakeClock, bus_session, command, gains, goal, record_lockstep_run, state, status
from stack import ROOT, processes, run_config_file, unique_robot

pytestmark = pytest.mark.timeout(300)

MS = 1_000_000  # ns
GARBAGE = b"\x08\x01garbage"  # recorded on tloc/doggy/state/rejected


def synthetic_run() -> list[tuple[str, bytes, int]]:
    """(key, payload, log time [ns]) of a tiny run: goal and Clock(0), then ticks 0..9 with schedules at 0 and 5."""
    clock = Clock(header=Header(robot="doggy", publisher="goal", sequence=0), tick=0, sim_time_ns=0)
    out: list[tuple[str, Message | bytes]] = [("tloc/doggy/goal", goal()), ("tloc/doggy/clock", clock)]
    for k in range(10):
        out.append(("tloc/doggy/state", state(k)))
        if k in (0, 5):
            out.append(("tloc/doggy/gains", gains(k, 10 - k, schedule=1 + k // 5, sequence=k // 5)))
        if k == 3:
            out += [("tloc/doggy/status/plant", status("plant", 3 * MS)), ("tloc/doggy/state", GARBAGE)]
        out.append(("tloc/doggy/command", command(k, schedule=1 + k // 5)))
    return [(key, m if isinstance(m, bytes) else m.encode(), i * MS) for i, (key, m) in enumerate(out)]


def write_recording(path: Path, run: list[tuple[str, bytes, int]], flush_after: int | None = None) -> int:
    """Record ``run`` into ``path``; with ``flush_after``, close a chunk after that many messages.

    Returns the file size right after that flush (the part a crash then would leave), else the final size.
    """
    clock = FakeClock()
    size = 0
    with path.open("wb") as f:
        recorder = McapRecorder(f, metadata={"robot": "doggy"}, clock=clock)
        for i, (key, data, log_time) in enumerate(run):
            recorder.record(key, data, log_time)
            if i + 1 == flush_after:
                clock.now += 1.0
                recorder.maybe_flush()
                size = f.tell()
        recorder.finish()
        return size or f.tell()


@contextmanager
def listening(robot: str) -> Iterator[tuple[str, list[tuple[str, bytes]]]]:
    """A session on its own port that keeps every (key, payload) of ``robot``: its endpoint and that list."""
    port = free_port()
    bus = bus_session(robot, subscribe=(), port=port)
    received: list[tuple[str, bytes]] = []
    subscriber = bus.session.declare_subscriber(
        keys.all_topics(robot), lambda sample: received.append((str(sample.key_expr), sample.payload.to_bytes())))
    try:
        yield f"tcp/127.0.0.1:{port}", received
    finally:
        subscriber.undeclare()
        bus.close()


REPLAY_RUN = 4242


def body(key: str, data: bytes) -> bytes:
    """A payload without its header: what replay publishes as recorded (it re-stamps the header)."""
    message = keys.parse_key(key).message_class._PB.FromString(data)
    message.ClearField("header")
    return message.SerializeToString(deterministic=True)


def assert_replay_headers(received: list[tuple[str, bytes]], robot: str) -> None:
    """Every replayed message is replay's: the key's robot, publisher "replay", its run id, 0, 1, … per key."""
    sequences: dict[str, list[int]] = {}
    for key, data in received:
        header = keys.parse_key(key).message_class.decode(data).header
        assert (header.robot, header.publisher, header.run_id) == (robot, "replay", REPLAY_RUN), (key, header)
        sequences.setdefault(key, []).append(header.sequence)
    assert all(sorted(s) == list(range(len(s))) for s in sequences.values()), sequences


def replay_cli(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "nodes.replay", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout_s)


def wait_until(condition, timeout_s: float = 10.0) -> None:
    """Delivery takes a moment after the publisher is done; no timing is asserted."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.05)


# ------------------------------------------------------------------ without the bus

def test_selection_by_topic_and_sim_time_with_clock_and_new_robot(tmp_path):
    run = synthetic_run()
    write_recording(tmp_path / "run.mcap", run)
    selection = Selection(topics=("state", "status"), start_ns=2 * MS, end_ns=5 * MS)
    items = [item for _, item in replay_items(RecordingFile(tmp_path / "run.mcap").messages(), selection, "other")]
    by_tick = {State.decode(data).tick: data for key, data, _ in run if key == "tloc/doggy/state" and data != GARBAGE}
    status_bytes = next(data for key, data, _ in run if key == "tloc/doggy/status/plant")
    expected = []
    for k in (2, 3, 4):
        expected += [ClockTick(k, k * MS), Payload("tloc/other/state", by_tick[k])]
        if k == 3:
            expected.append(Payload("tloc/other/status/plant", status_bytes))  # not the garbage logged after it
    assert items == expected


def test_everything_by_default_but_the_recorded_clock(tmp_path):
    run = synthetic_run()
    write_recording(tmp_path / "run.mcap", run)
    items = [item for _, item in replay_items(RecordingFile(tmp_path / "run.mcap").messages(), Selection(), "doggy")]
    payloads = [(p.key, p.data) for p in items if isinstance(p, Payload)]
    assert payloads == [(key, data) for key, data, _ in run if key != "tloc/doggy/clock" and data != GARBAGE]
    assert [c.tick for c in items if isinstance(c, ClockTick)] == list(range(10))


def test_pacing_follows_log_time_divided_by_rate():
    clock = FakeClock()
    sleeps: list[float] = []

    def sleep(seconds: float) -> None:
        sleeps.append(seconds)
        clock.now += seconds

    items = [(1_000 * MS, "a"), (1_010 * MS, "b"), (1_030 * MS, "c")]
    assert list(paced(items, 2.0, clock=clock, sleep=sleep)) == ["a", "b", "c"]
    assert np.allclose(sleeps, [0.005, 0.010])
    sleeps.clear()
    assert list(paced(items, None, clock=clock, sleep=sleep)) == ["a", "b", "c"] and sleeps == []


def test_verify_plan_puts_each_schedule_before_the_first_tick_that_used_it(tmp_path):
    """Schedule 1 is logged after Command(0) that used it (different connections race): still due before State(0)."""
    s1, s2, ack = gains(0, 10, 1), gains(5, 5, 2, sequence=1), gains(8, 0, 3, sequence=2)
    order = [("state", state(0)), ("command", command(0, schedule=1)), ("gains", s1)]
    for k in range(1, 10):
        order.append(("state", state(k)))
        order += [("gains", s2)] if k == 5 else [("gains", ack)] if k == 8 else []
        order.append(("command", command(k, schedule=1 if k < 5 else 2)))
    write_recording(tmp_path / "race.mcap", [(f"tloc/doggy/{t}", m.encode(), i) for i, (t, m) in enumerate(order)])
    plans = verify_plan(RecordingFile(tmp_path / "race.mcap").messages())
    assert [p.tick for p in plans] == list(range(10))
    due = {p.tick: p.gains for p in plans if p.gains}
    assert due == {0: [s1.encode()], 5: [s2.encode()], 8: [ack.encode()]}


# ------------------------------------------------------------------ the command line

def test_help():
    done = replay_cli("--help", timeout_s=60)
    assert done.returncode == 0, done.stderr
    for option in ("--rate", "--fast", "--topics", "--start", "--end", "--loop", "--verify", "--robot", "--connect"):
        assert option in done.stdout, f"expected {option} in --help, got:\n{done.stdout}"


def test_a_file_that_is_not_mcap_exits_2(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("these are not the bytes you are looking for\n")
    done = replay_cli(str(text), "--fast")
    assert done.returncode == 2 and "not an MCAP file" in done.stderr, (done.returncode, done.stderr)
    done = replay_cli(str(tmp_path / "missing.mcap"), "--fast")
    assert done.returncode == 2 and "cannot read" in done.stderr, (done.returncode, done.stderr)
    done = replay_cli(str(text), "--topics", "stat")
    assert done.returncode == 2 and "--topics" in done.stderr, (done.returncode, done.stderr)


def test_replays_the_recorded_bytes_on_another_robot(tmp_path):
    run = synthetic_run()
    write_recording(tmp_path / "run.mcap", run)
    robot = unique_robot()
    expected = [(key.replace("doggy", robot), data) for key, data, _ in run
                if key in ("tloc/doggy/state", "tloc/doggy/gains") and data != GARBAGE]
    with listening(robot) as (endpoint, received):
        done = replay_cli(str(tmp_path / "run.mcap"), "--rate", "20", "--topics", "state,gains", "--robot", robot,
                          "--connect", endpoint, "--run-id", str(REPLAY_RUN))
        wait_until(lambda: len(received) >= len(expected) + 10)  # and 10 clock ticks
    assert done.returncode == 0, done.stderr
    replayed = [(key, data) for key, data in received if not key.endswith("/clock")]
    assert sorted((key, body(key, data)) for key, data in replayed) == sorted((key, body(key, data)) for key, data in expected), \
        "expected the recorded state and gains, unchanged but for the header"
    assert_replay_headers(received, robot)
    clocks = [Clock.decode(data) for key, data in received if key == keys.clock(robot)]
    assert sorted(c.tick for c in clocks) == list(range(10))
    assert all(c.sim_time_ns == c.tick * MS and c.header.publisher == "replay" for c in clocks)


def test_a_file_cut_short_replays_up_to_its_end_with_a_warning(tmp_path):
    run = synthetic_run()
    whole = tmp_path / "whole.mcap"
    flushed = write_recording(whole, run, flush_after=12)  # goal, clock, then ticks 0..3 (12 messages)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole.read_bytes()[:flushed + 40])  # and 40 bytes of the next chunk
    robot = unique_robot()
    with listening(robot) as (endpoint, received):
        done = replay_cli(str(cut), "--fast", "--topics", "state", "--robot", robot, "--connect", endpoint)
        wait_until(lambda: sum(key.endswith("/state") for key, _ in received) >= 4)
    assert done.returncode == 0, done.stderr
    assert "cut short" in done.stderr, f"expected a warning about the missing end, got:\n{done.stderr}"
    states = [body(key, data) for key, data in received if key == keys.state(robot)]
    assert states == [body(key, data) for key, data, _ in run[:12] if key == "tloc/doggy/state" and data != GARBAGE]


def test_loop_starts_again_until_stopped(tmp_path):
    run = synthetic_run()
    write_recording(tmp_path / "run.mcap", run)
    robot = unique_robot()
    states = [body(key, data) for key, data, _ in run if key == "tloc/doggy/state" and data != GARBAGE]
    with listening(robot) as (endpoint, received):
        argv = [sys.executable, "-m", "nodes.replay", str(tmp_path / "run.mcap"), "--loop", "--rate", "10",
                "--topics", "state", "--robot", robot, "--connect", endpoint]
        with processes(argv) as (replaying,):
            wait_until(lambda: sum(key == keys.state(robot) for key, _ in received) >= 3 * len(states), timeout_s=60)
            replaying.send_signal(signal.SIGTERM)
            output, _ = replaying.communicate(timeout=30)
    assert replaying.returncode == 0, f"expected exit 0 on SIGTERM, got {replaying.returncode}:\n{output}"
    replayed = [body(key, data) for key, data in received if key == keys.state(robot)]
    assert len(replayed) >= 3 * len(states), f"expected at least 3 passes of {len(states)} states, got {len(replayed)}"
    assert replayed[: 3 * len(states)] == 3 * states


# ------------------------------------------------------------------ --verify

def firmware_argv(config: Path, endpoint: str) -> list[str]:
    return [sys.executable, "-m", "nodes.firmware", "--config", str(config), "--listen", endpoint, "--run-id", str(REPLAY_RUN)]


def tamper(source: Path, target: Path, tick: int) -> None:
    """A copy of ``source`` in which Command(tick)'s first torque is one ulp off."""
    with target.open("wb") as f:
        recorder = McapRecorder(f)
        for m in RecordingFile(source).messages():
            data = m.data
            if m.key.endswith("/command") and not m.rejected:
                c = Command.decode(data)
                if c.tick == tick:
                    torque = c.torque.copy()
                    torque[0] = np.nextafter(torque[0], np.inf)
                    data = Command(header=c.header, tick=c.tick, torque=torque, gain_schedule_id=c.gain_schedule_id).encode()
            recorder.record(m.key.removesuffix("/rejected"), data, m.log_time)
        recorder.finish()


def verify_against_fresh_firmware(recording: Path) -> subprocess.CompletedProcess:
    robot = unique_robot()  # a new bus: its own robot name and port
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with processes(firmware_argv(run_config_file(recording.parent, robot, "c", run_id=REPLAY_RUN), endpoint)):
        return replay_cli(str(recording), "--verify", "--robot", robot, "--connect", endpoint, "--run-id", str(REPLAY_RUN),
                          timeout_s=180)


def test_verify_a_lockstep_recording_against_a_live_firmware(tmp_path):
    path, result, _ = record_lockstep_run(tmp_path, "c")
    ticks = result["nodes"]["plant"]["counters"]["ticks"] + 1
    done = verify_against_fresh_firmware(path)
    assert done.returncode == 0, f"expected every command equal, got exit {done.returncode}:\n{done.stdout}{done.stderr}"
    assert f"all {ticks} ticks equal" in done.stdout
    tampered = tmp_path / "tampered.mcap"
    tamper(path, tampered, tick=150)
    done = verify_against_fresh_firmware(tampered)
    assert done.returncode == 1, f"expected a mismatch, got exit {done.returncode}:\n{done.stdout}{done.stderr}"
    assert f"1 of {ticks} ticks differ; first: tick 150" in done.stdout, done.stdout
