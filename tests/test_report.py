"""nodes.recording and nodes.report on MCAP files written here from a real in-process run.

The run: the plant, firmware and optimiser nodes' own step functions on a
MemoryBus, lockstep, scenario c (the paper's disturbance experiment). A
"recorder" endpoint on the bus sees every payload; the files follow the
recording spec (one channel per Zenoh key, protobuf schema = the message's
FileDescriptorSet, log time = wall ns, publish time = sim ns, metadata
"tloc.run"). ``write_recording`` is also used by tests/test_viewer.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg
from mcap.writer import CompressionType, Writer

from nodes import firmware, goal, optimiser, plant
from nodes.recording import TICK_NS, RecordingError, goal_outcomes, load
from nodes.scenarios import plant_for, scenario
from nodes.transport import MemoryBus, MemoryTransport, PeerAlive
from protocol import keys
from protocol import messages as msg
from tloc_core.optimiser import Optimiser, warm_up

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "doggy"


@dataclass(frozen=True)
class Recorded:
    """One payload as the recorder saw it: channel topic (the Zenoh key), bytes, publish (sim) time [ns]."""

    key: str
    payload: bytes
    sim_time_ns: int


def _pump(nodes: list[tuple[MemoryTransport, object, object]]) -> None:
    """Step every node on every event until the bus is quiet (lockstep needs no clock: the chain drives itself)."""
    busy = True
    while busy:
        busy = False
        for i, (transport, step, state) in enumerate(nodes):
            while (event := transport.receive(0)) is not None:
                busy = True
                state, outputs = step(state, event)
                nodes[i] = (transport, step, state)
                for topic, message in outputs:
                    transport.publish(topic, message)


def _key(topic: str, payload: bytes) -> str:
    if topic == "status":
        return keys.status(ROBOT, msg.Status.decode(payload).node)
    return f"{keys.PREFIX}/{ROBOT}/{topic}"


@cache
def run_scenario(name: str = "c") -> tuple[Recorded, ...]:
    """Every payload of one lockstep run of scenario ``name``, in the order the recorder received them."""
    sc = scenario(name)
    bus = MemoryBus(ROBOT)
    recorder = bus.endpoint("recorder", tuple(keys.TOPIC_MESSAGES))
    pt = bus.endpoint("plant", ("command", "disturbance", "clock"))
    ft = bus.endpoint("firmware", ("state", "gains"))
    ot = bus.endpoint("optimiser", ("state", "goal"))
    gt = bus.endpoint("goal", ())
    robot, plant_model = plant_for(sc)
    warm_up(robot, sc.params.timing)  # as the optimiser node does before it announces itself
    nodes = [
        (pt, plant.step, plant.PlantState(robot=robot, plant=plant_model, dt_ns=TICK_NS, end_tick=sc.end_tick,
                                          header=pt.header)),
        (ft, firmware.step, firmware.FirmwareState(lockstep=True, latency_ticks=0, update_period_ticks=50,
                                                   header=ft.header)),
        (ot, optimiser.step, optimiser.OptimiserNodeState(optimiser=Optimiser(robot, sc.params.timing),
                                                          timing=sc.params.timing, latency_ticks=0, lockstep=True,
                                                          header=ot.header)),
    ]
    # On Zenoh the firmware learns from the optimiser's liveliness token that it must wait for its answers.
    nodes[1] = (ft, firmware.step, firmware.step(nodes[1][2], PeerAlive("optimiser"))[0])
    for m in goal.goal_messages(sc, gt.header):
        gt.publish("goal", m)
    for m in goal.disturbance_messages(sc, gt.header):
        gt.publish("disturbance", m)
    _pump(nodes)
    gt.publish("clock", msg.Clock(header=gt.header("clock"), tick=0, sim_time_ns=0))
    _pump(nodes)
    out, now_ns = [], 0
    for topic, payload in recorder.inbox:
        if topic == "state":
            now_ns = msg.State.decode(payload).sim_time_ns
        out.append(Recorded(_key(topic, payload), payload, now_ns))
    return tuple(out)


WALL_START_NS = 1_797_000_000_000_000_000  # receive wall time of the first message [ns]
RUN_METADATA = {"scenario": "c", "robot": ROBOT, "mode": "lockstep"}


def write_recording(path: Path, records: tuple[Recorded, ...] | None = None, *, garbage: int = 0,
                    chunk_size: int = 64 * 1024) -> Path:
    """An MCAP file of ``records`` (default: the scenario c run) as the recorder writes it.

    ``garbage`` adds that many undecodable payloads on ``tloc/<robot>/state/rejected``
    and one on ``tloc/<robot>/command`` (a recorder that passes bytes through).
    """
    records = run_scenario() if records is None else records
    with path.open("wb") as stream:
        writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile="", library="tloc tests")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}

        def channel(key: str) -> int:
            if key not in channels:
                if key.endswith("/rejected"):
                    channels[key] = writer.register_channel(key, "application/octet-stream", 0)
                else:
                    cls = keys.parse_key(key).message_class
                    name = cls.protobuf_type()
                    if name not in schemas:
                        schemas[name] = writer.register_schema(name, msg.SCHEMA_ENCODING, cls.file_descriptor_set())
                    channels[key] = writer.register_channel(key, msg.MESSAGE_ENCODING, schemas[name])
            return channels[key]

        extra = [Recorded(f"{keys.PREFIX}/{ROBOT}/state/rejected", b"\x07garbage", 0)] * garbage
        extra += [Recorded(f"{keys.PREFIX}/{ROBOT}/command", b"\x0a\x03abc", 0)] if garbage else []
        for i, r in enumerate((*records, *extra)):
            writer.add_message(channel(r.key), log_time=WALL_START_NS + 1000 * i, data=r.payload,
                               publish_time=r.sim_time_ns, sequence=i % 2**32)
        writer.add_metadata("tloc.run", RUN_METADATA)
        writer.finish()
    return path


def decoded(cls: type[msg.Message]) -> list:
    """The run's messages of one type, decoded here (independently of nodes.recording)."""
    return [cls.decode(r.payload) for r in run_scenario() if keys.parse_key(r.key).message_class is cls]


@pytest.fixture(scope="module")
def mcap_file(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("rec") / "run.mcap")


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """python -m nodes.report ..., from the project root, killed after ``timeout`` seconds."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "nodes.report", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


# ----------------------------------------------------------------- recording


def test_load_gives_every_state_command_and_schedule(mcap_file):
    rec = load(mcap_file)
    states, commands = decoded(msg.State), decoded(msg.Command)
    assert rec.tick.tolist() == [s.tick for s in states] == list(range(301))
    np.testing.assert_array_equal(rec.x, [s.x for s in states])
    np.testing.assert_array_equal(rec.sim_time_ns, [s.sim_time_ns for s in states])
    np.testing.assert_array_equal(rec.bat_position_m, [s.bat_position for s in states])
    np.testing.assert_array_equal(rec.u, [c.torque for c in commands])
    assert rec.update_ticks.tolist() == [0, 50, 100, 150, 200, 250]  # policies; the ack at T = 300 is no update
    assert [f.shape for f in rec.forecasts] == [(301 - k, 12) for k in rec.update_ticks]
    assert rec.run == RUN_METADATA and not rec.truncated and not rec.warnings
    [disturbance] = rec.disturbances
    assert disturbance.start_ns == 54_000_000
    assert rec.disturbance_at(np.array([53_000_000, 54_000_000])).tolist() == [[0, 0, 0], [10, 0, 2]]
    expected = {r.key for r in run_scenario()}
    assert set(rec.counts) == expected
    assert sum(c.messages for c in rec.counts.values()) == len(run_scenario())


def test_goal_outcome_is_the_state_at_T(mcap_file):
    [outcome] = goal_outcomes(load(mcap_file))
    [state] = [s for s in decoded(msg.State) if s.sim_time_ns == 300_000_000]
    assert outcome.tick == 300
    np.testing.assert_array_equal(outcome.reached_position_m, state.bat_position)
    assert outcome.position_error_m == pytest.approx(np.linalg.norm(state.bat_position - [0.0, 0.0, 1.9]))
    assert outcome.position_error_m < 1e-3 and outcome.velocity_error_mps < 1e-2  # the controller works


def test_rejected_channels_are_counted_not_decoded(tmp_path):
    path = write_recording(tmp_path / "garbage.mcap", garbage=3)
    with pytest.warns(UserWarning, match="failed to decode"):
        rec = load(path)
    rejected = rec.counts[f"tloc/{ROBOT}/state/rejected"]
    assert rejected.rejected_channel and rejected.messages == 3 and rejected.invalid == 0
    assert rec.counts[f"tloc/{ROBOT}/command"].invalid == 1
    assert rec.command_tick.size == 301  # the bad one is dropped, the others kept


def test_truncated_file_loads_what_is_there(tmp_path):
    whole = write_recording(tmp_path / "whole.mcap", chunk_size=4096).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    with pytest.warns(UserWarning, match="ends early"):
        rec = load(cut)
    assert rec.truncated
    assert 0 < rec.tick.size < 301
    assert rec.tick.tolist() == list(range(rec.tick.size))  # a prefix of the run, in order


def test_not_mcap_and_missing_files_are_clear_errors(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("hello, not an MCAP file\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        load(text)
    with pytest.raises(RecordingError, match="no such file"):
        load(tmp_path / "absent.mcap")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        load(empty)


# -------------------------------------------------------------------- report


def _row(markdown: str, first_cell: str) -> str:
    """The table row of ``markdown`` whose first cell is ``first_cell``."""
    [row] = [line for line in markdown.splitlines() if line.startswith(f"| {first_cell} |")]
    return row


def test_report_cli_help():
    result = run_cli("--help")
    assert result.returncode == 0 and "--out" in result.stdout


def test_report_figures_and_summary(mcap_file, tmp_path):
    out = tmp_path / "report"
    result = run_cli(str(mcap_file), "--out", str(out))
    assert result.returncode == 0, result.stderr
    for name in ("states_and_torque.png", "joints_and_torque.png"):
        image = mpimg.imread(out / name)
        assert image.shape[0] > 400 and image.shape[1] > 600
        colours = np.unique((image[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
        assert len(colours) > 50  # lines in three colours, antialiased: not a blank canvas
    summary = (out / "summary.md").read_text(encoding="utf-8")

    # Expected numbers computed here from the decoded messages, not from nodes.recording.
    [state_T] = [s for s in decoded(msg.State) if s.sim_time_ns == 300_000_000]
    dp_mm = np.linalg.norm(state_T.bat_position - [0.0, 0.0, 1.9]) * 1e3
    dv = np.linalg.norm(state_T.bat_velocity - [5.0, 0.0, 0.0])
    goal_row = _row(summary, "1")
    assert f"| {dp_mm:.3f} |" in goal_row and f"| {dv:.5f} |" in goal_row
    assert "(" + ", ".join(f"{p * 1e3:.2f}" for p in state_T.bat_position) + ")" in goal_row

    peak = np.max(np.abs([c.torque for c in decoded(msg.Command)]), axis=0)
    assert "| " + " | ".join(f"{p:.2f}" for p in peak) + " |" in summary

    timing = np.array([[s.timing.total_ms, s.timing.dp_ms] for s in decoded(msg.GainSchedule) if s.horizon > 0])
    assert _row(summary, "total") == f"| total | {np.median(timing[:, 0]):.3f} | {timing[:, 0].max():.3f} |"
    assert _row(summary, "dp") == f"| dp | {np.median(timing[:, 1]):.3f} | {timing[:, 1].max():.3f} |"
    assert "6 updates with a policy" in summary

    optimiser_status = [s for s in decoded(msg.Status) if s.node == "optimiser"]
    assert f"optimiser {optimiser_status[-1].counters.get('overruns', 0)}" in summary

    for key in {r.key for r in run_scenario()}:
        n = sum(r.key == key for r in run_scenario())
        assert f"| `{key}` | {n} | 0 |" in summary


def test_report_cli_bad_input_exits_2(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not a recording")
    result = run_cli(str(text), "--out", str(tmp_path / "out"))
    assert result.returncode == 2 and "not an MCAP file" in result.stderr
    result = run_cli(str(tmp_path / "absent.mcap"))
    assert result.returncode == 2 and "no such file" in result.stderr
    assert not (tmp_path / "out").exists()
