"""nodes.view (MCAP file -> .rrd) and nodes.viewer (live bus -> .rrd), checked with Rerun's own reader.

Real components throughout: MCAP files written by the recorder's McapRecorder (tests/test_report.py's
``write_recording``) from an in-process run, the CLIs as subprocesses, a
real Zenoh session on a loopback port for the live viewer, and the .rrd
files read back with ``rerun.chunk.RrdReader`` (rerun-sdk 0.41 has no
``rerun.dataframe``; its reader streams the file's chunks).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from rerun.chunk import RrdReader

from nodes.bus.transport import BusConfig, PeerAlive, Received, ZenohTransport
from protocol import keys

from recordings import as_robot, decoded, run_scenario, write_recording  # the shared in-process run
from stack import ROOT, free_port

POLICIES = 6  # scenario c: one policy per 50 ms update before T = 0.3 s


def _sizes() -> tuple[int, int]:
    """(States, Commands) of the run, counted from its payloads."""
    return len(decoded("state")), len(decoded("command"))


def _env() -> dict[str, str]:
    """The children's environment: the project importable, and no display, as on CI."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = str(ROOT)
    return env


def run_module(module: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, env=_env(), capture_output=True,
                          text=True, timeout=timeout)


def rrd_contents(path: Path) -> tuple[Counter, dict[str, list], int]:
    """(temporal rows per entity, chunks per entity, number of blueprints) of an .rrd file."""
    reader = RrdReader(path)
    rows: Counter = Counter()
    chunks: dict[str, list] = {}
    for chunk in reader.stream():
        if not chunk.is_static:
            rows[chunk.entity_path] += chunk.num_rows
            chunks.setdefault(chunk.entity_path, []).append(chunk)
    return rows, chunks, len(reader.blueprints())


def column(chunks: list, name: str) -> list:
    """All values of one column over an entity's chunks, in time order of the sim_time timeline."""
    pairs = []
    for chunk in chunks:
        batch = chunk.to_record_batch()
        values = batch.column(name)
        if pa.types.is_duration(values.type):
            values = values.cast(pa.int64())  # exact ns, as in the messages
        pairs += zip(batch.column("sim_time").cast(pa.int64()).to_pylist(), values.to_pylist())
    return [value for _, value in sorted(pairs, key=lambda pair: pair[0])]


@pytest.fixture(scope="module")
def mcap_file(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("rec") / "run.mcap")


# ---------------------------------------------------------------------- view


def test_view_cli_help():
    result = run_module("nodes.view", "--help")
    assert result.returncode == 0 and "--save" in result.stdout and "--spawn" in result.stdout


def test_view_saves_next_to_the_input_without_display(mcap_file):
    result = run_module("nodes.view", str(mcap_file))
    assert result.returncode == 0, result.stderr
    rrd = mcap_file.with_suffix(".rrd")
    assert f"rerun {rrd}" in result.stdout
    rows, chunks, blueprints = rrd_contents(rrd)
    states, commands = _sizes()
    assert states == 301 and blueprints == 1
    for entity in ("/plots/q", "/plots/qd", "/plots/theta", "/plots/thetad", "/world/robot/arm",
                   "/world/robot/joint_axes"):
        assert rows[entity] == states, entity
    assert rows["/plots/u"] == rows["/plots/u/disturbance"] == commands
    assert rows["/world/forecast"] == rows["/plots/optimiser"] == POLICIES
    assert rows["/plots/q/updates"] == 3 * POLICIES  # one spike (3 points) per update
    assert rows["/world/goal"] == rows["/world/goal/velocity"] == 1
    assert rows["/status/optimiser"] == len([s for s in decoded("status") if s.node == "optimiser"])
    sent = decoded("state")
    assert column(chunks["/plots/q"], "sim_time") == [s.sim_time_ns for s in sent]  # exact ns
    q = np.array(column(chunks["/plots/q"], "Scalars:scalars"))
    np.testing.assert_allclose(q, [s.x[0:3] for s in sent])


def test_view_save_option(mcap_file, tmp_path):
    out = tmp_path / "elsewhere" / "out.rrd"
    result = run_module("nodes.view", str(mcap_file), "--save", str(out))
    assert result.returncode == 0, result.stderr
    assert rrd_contents(out)[0]["/plots/u"] == _sizes()[1]


def test_view_bad_input_exits_2(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording")
    result = run_module("nodes.view", str(text))
    assert result.returncode == 2 and "not an MCAP file" in result.stderr
    assert not text.with_suffix(".rrd").exists()
    result = run_module("nodes.view", str(tmp_path / "absent.mcap"))
    assert result.returncode == 2 and "no such file" in result.stderr


def test_spawn_without_display_is_refused(mcap_file):
    for module, args in (("nodes.view", [str(mcap_file)]), ("nodes.viewer", [])):
        result = run_module(module, *args, "--spawn")
        assert result.returncode == 2 and "needs a display" in result.stderr, module


# -------------------------------------------------------------------- viewer


def test_viewer_cli_help():
    result = run_module("nodes.viewer", "--help")
    assert result.returncode == 0 and "--connect" in result.stdout and "--save" in result.stdout


@pytest.fixture
def bus():
    """A publisher's Zenoh session on its own loopback port, for a robot name no other test uses."""
    config = BusConfig(robot=f"viewertest{uuid.uuid4().hex[:8]}", listen=(f"tcp/127.0.0.1:{free_port()}",))
    transport = ZenohTransport(config, "testpub", subscribe=("status",), watch=True)
    try:
        yield transport
    finally:
        transport.close()


@pytest.fixture
def processes():
    """Start subprocesses; each is stopped by PID when the test ends, however it ends."""
    started: list[subprocess.Popen] = []

    def start(*argv: str, log: Path) -> subprocess.Popen:
        with log.open("w") as out:
            p = subprocess.Popen([sys.executable, *argv], cwd=ROOT, env=_env(), stdout=out, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL)
        started.append(p)
        return p

    yield start
    for p in started:
        if p.poll() is None:
            p.kill()
            p.wait(10)


def _wait_for(transport: ZenohTransport, seen: Callable[[object], bool], timeout_s: float) -> bool:
    """Whether an event for which ``seen`` holds arrives within ``timeout_s`` [s] (generous: the machine is noisy)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        event = transport.receive(0.1)
        if event is not None and seen(event):
            return True
    return False


def _viewer_counted(sent: Counter, rejected: int) -> Callable[[object], bool]:
    """A viewer Status whose per-topic message counters have reached ``sent``, and its rejections ``rejected``."""
    def seen(event: object) -> bool:
        if not (isinstance(event, Received) and event.topic == "status" and event.message.node == "viewer"):
            return False
        counters = event.message.counters
        return (counters.get("rejected", 0) >= rejected
                and all(counters.get(f"{t}.messages", 0) >= n for t, n in sent.items()))
    return seen


def _publishers(transport: ZenohTransport, topics: tuple[str, ...], timeout_s: float) -> dict:
    """A publisher per topic, once each sees the viewer's subscriber (so that nothing is sent into the void)."""
    pubs = {t: transport.session.declare_publisher(transport.key(t) if t != "status" else keys.status(
        transport.robot, "optimiser"), **keys.publisher_options(t)) for t in topics}
    deadline = time.monotonic() + timeout_s
    while not all(p.matching_status.matching for p in pubs.values()):
        assert time.monotonic() < deadline, "the viewer's subscribers never matched"
        time.sleep(0.05)
    return pubs


def test_viewer_records_a_live_run(bus, processes, tmp_path):
    rrd = tmp_path / "live.rrd"
    viewer = processes("-m", "nodes.viewer", "--robot", bus.robot, "--connect", bus.config.listen[0],
                       "--save", str(rrd), "--flush-ms", "50", log=tmp_path / "viewer.log")
    assert _wait_for(bus, lambda e: e == PeerAlive("viewer"), 60), (tmp_path / "viewer.log").read_text()
    pubs = _publishers(bus, ("goal", "disturbance", "gains", "state", "command", "status"), 30)
    records = run_scenario()
    sent: Counter = Counter()
    for r in records:
        topic = keys.parse_key(r.key)
        if topic.topic in pubs and (topic.topic != "status" or topic.node == "optimiser"):
            pubs[topic.topic].put(as_robot(r, bus.robot))
            sent[topic.topic] += 1
    pubs["state"].put(b"\x07garbage")  # counted as rejected, and logged nowhere
    # The viewer's Status says when it has everything: no sleep that a slow machine could outlast.
    assert _wait_for(bus, _viewer_counted(sent, rejected=1), 60), (tmp_path / "viewer.log").read_text()
    viewer.send_signal(signal.SIGTERM)
    assert viewer.wait(30) == 0, (tmp_path / "viewer.log").read_text()

    rows, chunks, blueprints = rrd_contents(rrd)
    states, commands = _sizes()
    assert blueprints == 1
    assert sent["state"] == states and sent["command"] == commands
    assert rows["/plots/q"] == rows["/world/robot/arm"] == states
    assert rows["/plots/u"] == rows["/plots/u/disturbance"] == commands
    assert rows["/world/forecast"] == POLICIES and rows["/plots/q/updates"] == 3 * POLICIES
    assert rows["/world/goal"] >= 1 and rows["/status/optimiser"] == sent["status"]
    assert rows["/world/bat_path"] >= 1
    q = np.array(column(chunks["/plots/q"], "Scalars:scalars"))
    np.testing.assert_allclose(q, [s.x[0:3] for s in decoded("state")])
