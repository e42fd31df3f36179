"""The recorder: MCAP layout, time-bounded chunks, crash safety, and nothing lost from a live lockstep stack."""

from __future__ import annotations

import dataclasses
import datetime as dt
import errno
import io
import queue
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory

from nodes.bus.transport import MemoryBus
from nodes.logs.mcap_file import RUN_METADATA, RecordingFile, topic_suffix
from nodes.recorder import McapRecorder, create_file, default_path, run_metadata, shut_down
from protocol import keys
from protocol.messages import NodeState, State, header_tail

from recordings import (
    RUN_ID,
    FakeClock,
    command,
    gains,
    goal,
    record_lockstep_run,
    recorder_status,
    running_recorder,
    state,
    status,
    stop,
    wait_for,
)
from stack import ROOT, unique_robot

pytestmark = pytest.mark.timeout(300)

# ------------------------------------------------------------------ without the bus

def test_layout_bytes_sequences_and_times(tmp_path):
    """Channels per key, protobuf schemas, raw bytes, 32-bit sequence, sim-time publish_time, rejected payloads."""
    path = tmp_path / "layout.mcap"
    big = 2**40 + 7
    samples = [("tloc/doggy/state", state(3, sequence=big)), ("tloc/doggy/command", command(3)),
               ("tloc/doggy/gains", gains(50, 10, 2)), ("tloc/doggy/status/plant", status("plant", 42_000_000)),
               ("tloc/doggy/goal", goal())]
    with path.open("wb") as f:
        recorder = McapRecorder(f, metadata={"scenario": "unit"})
        for i, (key, message) in enumerate(samples):
            recorder.record(key, message.encode(), 1_000 + i)
        recorder.record("tloc/doggy/state", b"\x08\x01garbage", 2_000)
        recorder.record("tloc/doggy/nonsense", b"x", 2_001)
        recorder.finish()
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        decoded = [(channel.topic, message, proto) for _, channel, message, proto in reader.iter_decoded_messages(
            topics=[key for key, _ in samples], log_time_order=False)]
        rejected = [(channel.topic, channel.schema_id, message.data)
                    for _, channel, message in reader.iter_messages(log_time_order=False)
                    if channel.topic.endswith("/rejected")]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert summary is not None and summary.statistics.message_count == 7
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {m.protobuf_type() for _, m in samples}
    assert all(s.encoding == "protobuf" and s.data == State.file_descriptor_set() for s in schemas.values())
    assert sorted(c.topic for c in summary.channels.values()) == sorted(
        [key for key, _ in samples] + ["tloc/doggy/state/rejected", "tloc/doggy/nonsense/rejected"])
    assert len(decoded) == len(samples)
    expected_publish = {"state": 3_000_000, "command": 3_000_000, "gains": 50_000_000, "status/plant": 42_000_000,
                        "goal": 1_004}  # a goal has no sim time: its log time
    for (key, message), (topic, record, proto) in zip(samples, decoded, strict=True):
        assert topic == key
        assert record.data == message.encode(), f"{key}: expected the bytes as published"
        assert record.publish_time == expected_publish[topic_suffix(key)], f"{key}: publish_time {record.publish_time}"
        assert record.sequence == message.header.sequence % 2**32
        assert proto.header.sequence == message.header.sequence  # the full 64-bit value, from the payload
    assert rejected == [("tloc/doggy/state/rejected", 0, b"\x08\x01garbage"), ("tloc/doggy/nonsense/rejected", 0, b"x")]
    assert metadata[RUN_METADATA] == {"scenario": "unit"}
    c = recorder.health.counters
    assert (c["messages"], c["rejected"], c["state.messages"], c["state.rejected"], c["nonsense.rejected"]) == (5, 2, 1, 1, 1)
    assert c["state.bytes"] == len(samples[0][1].encode())


def test_shutdown_drain_that_gives_up_counts_logs_and_reports_what_it_did_not_write(tmp_path, caplog):
    bus = MemoryBus("doggy")
    launch = bus.endpoint("launch", ("status",))
    with (tmp_path / "drain.mcap").open("wb") as f:
        recorder = McapRecorder(f)
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        payload = state(1).encode()
        for _ in range(100_000):  # a backlog the recorder cannot write in 2 x 20 ms (~10 µs a message)
            inbox.put(("tloc/doggy/state", payload, time.time_ns()))
        shut_down(recorder, inbox, bus.endpoint("recorder"), None, limit_s=0.02)
    c = recorder.health.counters
    assert c["unwritten"] > 50_000 and c["messages"] + c["unwritten"] == 100_000 and c["drain_timeouts"] == 1
    assert f"{c['unwritten']} messages still arrived when the shutdown drain gave up after 0.02 s + 0.02 s" in caplog.text
    statuses = [event.message for event in iter(lambda: launch.receive(0), None)]
    assert statuses[-1].counters["unwritten"] == c["unwritten"] and statuses[-1].state == NodeState.STOPPED
    written = RecordingFile(tmp_path / "drain.mcap")
    assert len(list(written.messages())) == c["messages"] and written.complete  # what was written is a finished file


def test_a_failed_write_is_counted_and_said_and_the_recorder_goes_on(tmp_path):
    class FullDisk(io.BytesIO):
        name = "/full/run.mcap"

        def __init__(self) -> None:
            super().__init__()
            self.full = False

        def write(self, data) -> int:
            if self.full:
                raise OSError(errno.ENOSPC, "No space left on device")
            return super().write(data)

    stream = FullDisk()
    recorder = McapRecorder(stream, chunk_bytes=1)  # every message closes a chunk: each one is a write
    recorder.record("tloc/doggy/state", state(1).encode(), 1)
    stream.full = True
    for tick in (2, 3, 4):
        recorder.record("tloc/doggy/state", state(tick).encode(), tick)
    recorder.finish()
    c = recorder.health.counters
    assert (c["messages"], c["unwritten"], c["write_errors"]) == (1, 3, 1)
    assert recorder.health.state == NodeState.FAILED
    assert recorder.failed == "cannot write the recording /full/run.mcap: No space left on device"


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_chunks_are_closed_within_the_flush_interval_and_read_back_without_summary(tmp_path, compression):
    """After maybe_flush, everything so far is on disk in complete chunks: a copy of the file reads back."""
    from nodes.recorder import COMPRESSION

    clock = FakeClock()
    path = tmp_path / "chunks.mcap"
    with path.open("wb") as f:
        recorder = McapRecorder(f, compression=COMPRESSION[compression], clock=clock, flush_interval_s=0.5)
        sent = [state(k).encode() for k in range(20)]
        for k, data in enumerate(sent[:10]):
            recorder.record("tloc/doggy/state", data, k)
        clock.now = 0.49
        assert not recorder.maybe_flush(), "expected no flush before the chunk's first message is 0.5 s old"
        clock.now = 0.5
        assert recorder.maybe_flush(), "expected a flush once the chunk's first message is 0.5 s old"
        for k, data in enumerate(sent[10:], start=10):
            recorder.record("tloc/doggy/state", data, k)  # in the open chunk: lost if the process died now
        crashed = path.read_bytes()
        recorder.finish()
    copy = tmp_path / "crashed.mcap"
    copy.write_bytes(crashed)
    recording = RecordingFile(copy)
    assert [m.data for m in recording.messages()] == sent[:10]
    assert not recording.complete and "cut short" in recording.problem
    assert [m.data for m in RecordingFile(path).messages()] == sent
    with path.open("rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert {c.compression for c in chunks} == {"" if compression == "none" else compression}


def test_file_names_never_overwrite(tmp_path):
    stamp = dt.datetime(2026, 12, 12, 8, 14, 32, tzinfo=dt.UTC)
    path = default_path(tmp_path / "recordings", "batting", stamp)
    assert path == tmp_path / "recordings" / "20261212T081432Z-batting.mcap"
    created = []
    for _ in range(3):
        created_path, stream = create_file(path)
        stream.close()
        created.append(created_path.name)
    assert created == ["20261212T081432Z-batting.mcap", "20261212T081432Z-batting-1.mcap",
                       "20261212T081432Z-batting-2.mcap"]


def test_run_metadata_says_what_ran():
    metadata = run_metadata("c", "doggy", "zstd")
    assert metadata["scenario"] == "c" and metadata["robot"] == "doggy"
    assert metadata["parameters"] == (ROOT / "tloc_core" / "data" / "doggy.toml").read_text()
    revision = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    assert metadata["git_revision"] == (revision or "unknown")
    for name in ("python", "numpy", "zenoh", "mcap", "protobuf", "start_time"):
        assert metadata[name] and metadata[name] != "unknown", f"{name}: expected a value, got {metadata[name]!r}"


# ------------------------------------------------------------------ the node

def test_help():
    done = subprocess.run([sys.executable, "-m", "nodes.recorder", "--help"], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    for option in ("--scenario", "--out", "--file", "--compression", "--connect", "--robot"):
        assert option in done.stdout, f"expected {option} in --help, got:\n{done.stdout}"


def test_records_the_bus_and_finishes_the_file_on_sigterm(tmp_path):
    robot = unique_robot()
    path = tmp_path / "short.mcap"
    sent = [state(k, robot=robot) for k in range(20)]
    with running_recorder(robot, path, "--scenario", "unit", "--compression", "lz4") as (recorder, _, bus):
        for message in sent:
            bus.publish("state", message)
        tail = header_tail(RUN_ID)
        bus.session.put(keys.state(robot), b"\x08\x01garbage" + tail)
        bus.session.put(f"tloc/{robot}/nonsense", b"x" + tail)
        bus.session.put(keys.state(robot), dataclasses.replace(sent[0], header=dataclasses.replace(
            sent[0].header, robot="evil")).encode())  # this run's, but another robot's header on this robot's key
        other_run = dataclasses.replace(sent[1], header=dataclasses.replace(sent[1].header, run_id=RUN_ID + 1))
        for _ in range(3):
            bus.session.put(keys.state(robot), other_run.encode())
            bus.session.put(keys.goal(robot), b"\x07junk")
        wait_for(bus, recorder_status("rejected", 3), "a recorder Status counting 3 rejected payloads", watch=(recorder,))
        wait_for(bus, recorder_status("foreign.state", 3), "a recorder Status counting 3 foreign states", watch=(recorder,))
        wait_for(bus, recorder_status("foreign.goal", 3), "a recorder Status counting 3 foreign goals", watch=(recorder,))
        wait_for(bus, recorder_status("state.messages", len(sent)), "a recorder Status counting 20 states",
                 watch=(recorder,))
        code, output = stop(recorder)
    assert code == 0, f"expected exit code 0 after SIGTERM, got {code}:\n{output}"
    assert f"recording to {path.resolve()}" in output
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        records = [(channel.topic, message.data) for _, channel, message in reader.iter_messages()]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert summary is not None and summary.chunk_indexes, "expected a finished file with summary and chunk index"
    assert [data for topic, data in records if topic == keys.state(robot)] == [m.encode() for m in sent]
    assert [data for topic, data in records if topic.endswith("/rejected")].count(b"x" + tail) == 1
    assert len([data for topic, data in records if topic == keys.state(robot) + "/rejected"]) == 2  # garbage, 'evil'
    assert other_run.encode() not in [data for _, data in records] and not any(data == b"\x07junk" for _, data in records)
    assert any(topic == keys.status(robot, "recorder") for topic, _ in records), "expected the recorder's own Status"
    run = metadata[RUN_METADATA]
    assert (run["scenario"], run["robot"], run["compression"], run["run_id"]) == ("unit", robot, "lz4", str(RUN_ID))


def test_sigkill_leaves_a_file_that_reads_up_to_the_last_flushed_chunk(tmp_path):
    robot = unique_robot()
    path = tmp_path / "killed.mcap"
    sent = [state(k, robot=robot) for k in range(50)]
    with running_recorder(robot, path) as (recorder, _, bus):
        for message in sent:
            bus.publish("state", message)
        # No more traffic: only the 0.5 s time bound can get the open chunk to disk.
        deadline = time.monotonic() + 60
        while _states_on_disk(path, robot) < len(sent) and time.monotonic() < deadline:
            time.sleep(0.1)
        recorder.kill()
        recorder.wait(10)
    recording = RecordingFile(path)
    states = [m.data for m in recording.messages() if m.key == keys.state(robot)]
    assert states == [m.encode() for m in sent], f"expected all 50 states after SIGKILL, got {len(states)}"
    assert not recording.complete and "cut short" in recording.problem
    with path.open("rb") as f:  # mcap's own streaming reader, too, reads what is there before the missing end
        streamed = []
        try:
            for _, _channel, message in NonSeekingReader(f).iter_messages(topics=[keys.state(robot)], log_time_order=False):
                streamed.append(message.data)
        except EndOfFile:
            pass
    assert streamed == states


def _states_on_disk(path: Path, robot: str) -> int:
    return sum(m.key == keys.state(robot) for m in RecordingFile(path).messages())


def test_nothing_lost_from_a_lockstep_run(tmp_path):
    """Per key and publisher the sequence numbers are 0..n-1, and n is what the nodes say they published."""
    path, result, robot = record_lockstep_run(tmp_path, "c")
    recording = RecordingFile(path)
    sequences: dict[tuple[str, str], list[int]] = defaultdict(list)
    for recorded in recording.messages():
        assert not recorded.rejected, f"expected no rejected payloads, got one on {recorded.key}"
        message = keys.parse_key(recorded.key).message_class.decode(recorded.data)
        sequences[(topic_suffix(recorded.key), message.header.publisher)].append(message.header.sequence)
    assert recording.complete, recording.problem
    for (topic, publisher), numbers in sequences.items():
        if topic in ("goal", "disturbance"):  # the goal node re-sends these with their original numbers
            numbers = sorted(set(numbers))
        assert sorted(numbers) == list(range(len(numbers))), f"{topic} from {publisher}: expected 0..n-1, got {numbers}"
    counters = {node: info["counters"] for node, info in result["nodes"].items()}
    expected = {("state", "plant"): counters["plant"]["ticks"] + 1,
                ("command", "firmware"): counters["firmware"]["commands"],
                ("gains", "optimiser"): counters["optimiser"]["schedules"],
                ("goal", "goal"): 1, ("disturbance", "goal"): 1}
    got = {k: len(set(sequences[k])) for k in expected}
    assert got == expected, f"expected per topic and publisher {expected}, got {got}"
    for node in ("plant", "firmware", "optimiser", "recorder"):
        assert sequences[(f"status/{node}", node)], f"expected Status of {node} in the recording"
