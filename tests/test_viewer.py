"""nodes.view (MCAP file -> .rrd) and nodes.viewer (live bus -> .rrd), checked with Rerun's own reader.

Real components throughout: MCAP files written by the recorder's McapRecorder (tests/test_report.py's
``write_recording``) from an in-process run, the CLIs as subprocesses, a
real Zenoh session on a loopback port for the live viewer, and the .rrd
files read back with ``rerun.chunk.RrdReader`` (rerun-sdk 0.41 has no
``rerun.dataframe``; its reader streams the file's chunks).
"""

from __future__ import annotations

import itertools
import os
import re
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
import rerun as rr
from rerun.chunk import RrdReader
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from nodes.bus.transport import BusConfig, PeerAlive, Received, ZenohTransport
from nodes.logs.recording import TICK_NS, GoalOutcome
from nodes.run.catch import TOPICS as CATCH_TOPICS
from nodes.run.catch import CatchLog, throw_results
from nodes.run.scenarios import catch_scenario
from nodes.views import rerun_log as rl
from protocol import keys
from protocol import messages as msg
from tloc_core.ball import default_ball_world
from tloc_core.kinematics import f_kin
from tloc_core.urdf import JOINT_NAMES

from recordings import (  # the shared in-process runs
    CATCH,
    as_robot,
    catch_metadata,
    decoded,
    run_catch,
    run_scenario,
    write_foreign_mcap,
    write_recording,
)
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
        pairs += zip(batch.column("sim_time").cast(pa.int64()).to_pylist(), values.to_pylist(), strict=True)
    return [value for _, value in sorted(pairs, key=lambda pair: pair[0])]


@pytest.fixture(scope="module")
def mcap_file(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("rec") / "run.mcap")


def static_components(path: Path) -> dict[str, dict[str, list]]:
    """Entity -> component column -> values, of the static chunks of an .rrd file."""
    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            batch = chunk.to_record_batch()
            columns = out.setdefault(chunk.entity_path, {})
            for name in batch.schema.names:
                columns.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


# ------------------------------------------------------------- robot (URDF)


def _pose(translation, quaternion_xyzw) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_quat(quaternion_xyzw).as_matrix(), translation
    return T


def test_robot_is_drawn_from_its_urdf_and_moves_with_q(robot, rng, tmp_path):
    """The .rrd holds the URDF loader's geometry and, per State, one joint transform per joint; chaining the
    bridge, the joint transforms and the loader's static bat-centre joint puts the bat centre at f_kin(q)."""
    robot = robot.replace(pivot_m=[0.1, -0.2, 1.0], bat_offset_m=[0.1, 0.05, 0.8])  # not the cached default
    rrd = tmp_path / "robot.rrd"
    rec = rr.RecordingStream(rl.APPLICATION_ID)
    rec.set_sinks(rr.FileSink(rrd))
    tick = np.arange(0, 60, 3, dtype=np.int64)
    q = rng.uniform(-4.0, 4.0, (tick.size, 3))
    rl.log_static_scene(rec, robot)
    rl.log_states(rec, robot, tick, tick * TICK_NS, np.concatenate([q, np.zeros((tick.size, 9))], axis=1))
    rec.flush()
    rec.disconnect()

    static = static_components(rrd)
    geometry = "/world/robot/doggy/visual_geometries"
    assert static[f"{geometry}/base/visual_0"]["Cylinders3D:lengths"] == [[pytest.approx(robot.pivot_m[2])]]
    assert static[f"{geometry}/bat/visual_0"]["Cylinders3D:radii"] == [[pytest.approx(0.015)]]  # the rod
    sphere = static[f"{geometry}/bat_centre/visual_0"]
    assert sphere["Ellipsoids3D:half_sizes"] == [[[pytest.approx(robot.bat_radius_m)] * 3]]
    assert sphere["Ellipsoids3D:fill_mode"] == [[rr.components.FillMode.TransparentFillMajorWireframe.value]]
    assert "/world/robot/doggy/collision_geometries/sphere/bat_centre/collision_0" in static
    bridge = static["/world/robot/doggy"]
    assert (bridge["Transform3D:parent_frame"], bridge["Transform3D:child_frame"]) == (
        [["tf#/world/robot"]], [["doggy/base"]])
    joints = static["/world/robot/tf_static"]
    [centre] = [i for i, child in enumerate(joints["Transform3D:child_frame"]) if child == ["doggy/bat_centre"]]
    bat_centre = _pose(joints["Transform3D:translation"][centre][0], joints["Transform3D:quaternion"][centre][0])

    moving = {}  # child frame -> (tick, parent frame, 4x4 pose)
    chunks = rrd_contents(rrd)[1]
    for row in (r for joint in JOINT_NAMES for c in chunks[f"/world/robot/joints/{joint}"]
                for r in c.to_record_batch().to_pylist()):
        [child], [parent] = row["Transform3D:child_frame"], row["Transform3D:parent_frame"]
        moving.setdefault(child, []).append(
            (row["tick"], parent, _pose(row["Transform3D:translation"][0], row["Transform3D:quaternion"][0])))
    assert sorted(moving) == ["doggy/bat", "doggy/hip", "doggy/yoke"]
    for rows in moving.values():
        rows.sort(key=lambda r: r[0])
        assert [r[0] for r in rows] == tick.tolist()
    assert {rows[0][1] for rows in moving.values()} == {"doggy/base", "doggy/hip", "doggy/yoke"}
    chained = np.array([a[2] @ b[2] @ c[2] @ bat_centre for a, b, c in zip(
        moving["doggy/hip"], moving["doggy/yoke"], moving["doggy/bat"], strict=True)])
    # The .rrd holds float32: measured at most 9e-8 m off over a lever arm of about 1 m.
    np.testing.assert_allclose(chained[:, :3, 3], f_kin(robot, q), rtol=0, atol=3e-7)


# ------------------------------------------------------------------ bat path


def _visited(segments: list[np.ndarray]) -> set[tuple[float, ...]]:
    return {tuple(p) for segment in segments for p in segment}


@pytest.mark.parametrize("cut", [1, 7, 10, 55, 136])
def test_bat_path_cut_into_flushes_is_the_file_views_path(rng, cut):
    """The live viewer logs each flush's segments on from the last flush's end: split anywhere, the segments
    join without a gap and pass through the same points as the file view's, plus the flush's last point."""
    tick = np.arange(3, 140)  # not from 0: a viewer may join late
    ns, position = tick * TICK_NS, rng.standard_normal((tick.size, 3))
    whole = rl.path_segments(tick, ns, position)[2]
    first = rl.path_segments(tick[:cut], ns[:cut], position[:cut])
    second = rl.path_segments(tick[cut:], ns[cut:], position[cut:], start_m=position[cut - 1])
    for segments in (whole, first[2] + second[2]):
        for before, after in itertools.pairwise(segments):
            np.testing.assert_array_equal(after[0], before[-1])
        np.testing.assert_array_equal(segments[0][0], position[0])
        np.testing.assert_array_equal(segments[-1][-1], position[-1])
    assert _visited(first[2] + second[2]) == _visited(whole) | {tuple(position[cut - 1])}
    assert {tuple(p) for p in position[tick % rl.PATH_SAMPLE_TICKS == 0]} <= _visited(whole)
    rows = [*first[0], *second[0]]
    assert rows == sorted(set(rows)) and set(rl.path_segments(tick, ns, position)[0]) <= set(rows)


# --------------------------------------------------------------- goal lanes


def test_goal_lanes_mark_every_T_when_goals_arrive_one_by_one(tmp_path):
    """As the live viewer logs them (all goals again as each arrives): the aim lane changes at every T and ends
    at the last; the errors lane starts at each T with the errors of that goal (chosen here: 1, 2, 3 mm and
    4, 5, 6 mm/s off)."""
    times_ns = [400_000_000, 900_000_000, 1_300_000_000]
    goals = [msg.Goal(header=msg.Header(robot="doggy", publisher="goal", sequence=i), id=i + 1,
                      position=np.array([0.1 * i, 0.0, 1.9]), velocity=np.array([0.0, 2.0 * i, 0.0]), hit_time_ns=t,
                      q_p=1.0, q_v=1.0, q_vib=0.0, r_tau=0.0) for i, t in enumerate(times_ns)]
    rrd = tmp_path / "goals.rrd"
    rec = rr.RecordingStream(rl.APPLICATION_ID)
    rec.set_sinks(rr.FileSink(rrd))
    for k in range(1, len(goals) + 1):
        rl.log_goals(rec, goals[:k])
    rl.log_outcomes(rec, [GoalOutcome(g, g.hit_time_ns // TICK_NS, g.position + [0.0, 0.0, 1e-3 * (i + 1)],
                                      g.velocity + [4e-3 + 1e-3 * i, 0.0, 0.0]) for i, g in enumerate(goals)])
    rec.flush()
    rec.disconnect()

    chunks = rrd_contents(rrd)[1]
    latest: dict[int, object] = {}  # the lane's state at each time: the row logged last there
    for chunk in chunks["/events/aim"]:
        batch = chunk.to_record_batch()
        rows = zip(batch.column("rerun.controls.RowId").to_pylist(),
                   batch.column("sim_time").cast(pa.int64()).to_pylist(), batch.column("StateChange:state").to_pylist(), strict=True)
        for _, t, state in sorted(rows):  # row ids grow in logging order
            latest[t] = state
    assert latest == {0: ["goal 1, T = 0.400 s"], times_ns[0]: ["goal 2, T = 0.900 s"],
                      times_ns[1]: ["goal 3, T = 1.300 s"], times_ns[2]: [None]}
    assert _rows(chunks["/events/reached"], "StateChange:state") == [
        (t, [f"|Δp| {i + 1}.00 mm, |Δv| {i + 4}.00 mm/s, goal {i + 1}"]) for i, t in enumerate(times_ns)]
    desired = [(t, np.linalg.norm(g.velocity)) for t, g in zip(times_ns, goals, strict=True)]
    assert _rows(chunks["/plots/bat_speed/goal"], "Scalars:scalars") == [(t, [v]) for t, v in desired]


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
    for entity in ("/plots/q", "/plots/qd", "/plots/theta", "/plots/thetad", "/world/robot/joint_axes"):
        assert rows[entity] == states, entity
    for joint in JOINT_NAMES:
        assert rows[f"/world/robot/joints/{joint}"] == states, joint
    assert rows["/plots/u"] == rows["/plots/u/disturbance"] == commands
    assert rows["/world/forecast"] == rows["/plots/optimiser"] == rows["/events/updates"] == POLICIES
    assert rows["/plots/bat_speed"] == states
    assert rows["/world/goal"] == rows["/world/goal/velocity"] == rows["/world/goal/label"] == 1
    assert rows["/status/optimiser"] == len([s for s in decoded("status") if s.node == "optimiser"])
    sent = decoded("state")
    assert column(chunks["/plots/q"], "sim_time") == [s.sim_time_ns for s in sent]  # exact ns
    q = np.array(column(chunks["/plots/q"], "Scalars:scalars"))
    np.testing.assert_allclose(q, [s.x[0:3] for s in sent])


def assert_a_user_sees_the_run(rrd: Path, status_nodes: tuple[str, ...]) -> None:
    """What the views must show, checked in the .rrd against the run's decoded messages.

    The extremes of u, kept at any zoom (MinMax aggregation); a lane marking each goal's T, and
    the errors at T computed here from the State at T; the forecast at every update; the bat path
    as segments that join without a gap and pass through the bat centre every 5 ms; at the end, the
    status board with the last Status of each of ``status_nodes``.
    """
    _, chunks, _ = rrd_contents(rrd)
    static = static_components(rrd)
    minmax = rr.components.AggregationPolicy.MinMax.value
    for entity in ("/plots/q", "/plots/qd", "/plots/theta", "/plots/thetad", "/plots/u", "/plots/bat_speed"):
        assert static[entity]["SeriesLines:aggregation_policy"] == [[minmax]], entity
    u = np.array(column(chunks["/plots/u"], "Scalars:scalars"))
    torque = np.array([c.torque for c in decoded("command")])
    np.testing.assert_array_equal(u.min(axis=0), torque.min(axis=0))  # float64 throughout: exact
    np.testing.assert_array_equal(u.max(axis=0), torque.max(axis=0))

    goals = {g.id: g for g in decoded("goal")}
    states = {s.sim_time_ns: s for s in decoded("state")}
    aim = _rows(chunks["/events/aim"], "StateChange:state")
    assert aim[0] == (0, [f"goal 1, T = {goals[1].hit_time_ns * 1e-9:.3f} s"])
    assert aim[-1] == (goals[1].hit_time_ns, [None])  # the lane ends at T
    at_T = states[goals[1].hit_time_ns]
    errors = (f"|Δp| {np.linalg.norm(at_T.bat_position - goals[1].position) * 1e3:.2f} mm, "
              f"|Δv| {np.linalg.norm(at_T.bat_velocity - goals[1].velocity) * 1e3:.2f} mm/s")
    [(t, [lane])] = _rows(chunks["/events/reached"], "StateChange:state")
    [(t_label, [label])] = _rows(chunks["/world/reached/label"], "Points3D:labels")
    assert t == t_label == goals[1].hit_time_ns
    assert lane == f"{errors}, goal 1" and label == f"goal 1 at T: {errors}"

    updates = [g.first_tick * TICK_NS for g in decoded("gains") if g.horizon > 0]
    assert [t for t, _ in _rows(chunks["/world/forecast"], "LineStrips3D:strips")] == updates
    assert [t for t, _ in _rows(chunks["/world/forecast/beads"], "Points3D:positions")] == updates

    segments = [np.array(strip) for _, [strip] in _rows(chunks["/world/bat_path"], "LineStrips3D:strips")]
    for before, after in itertools.pairwise(segments):
        np.testing.assert_array_equal(after[0], before[-1])  # joined: no gap between segments
    path = np.concatenate(segments)
    every_5ms = np.array([s.bat_position for s in decoded("state") if s.tick % 5 == 0])
    distance = np.linalg.norm(path[None, :, :] - every_5ms[:, None, :], axis=2).min(axis=1)
    assert distance.max() < 1e-6  # float32 in the .rrd: about 1e-7 m at 2 m
    np.testing.assert_allclose(path[-1], decoded("state")[-1].bat_position, atol=1e-6)  # up to the last State

    [board] = _rows(chunks["/status_board"], "TextDocument:text")[-1][1]
    for node in status_nodes:
        last = [st for st in decoded("status") if st.node == node][-1]
        counters = ", ".join(f"{k} {v}" for k, v in sorted(last.counters.items()))
        assert f"**{node} {last.state.name}**: {counters}" in board, board


def _rows(chunks: list, name: str) -> list[tuple[int, object]]:
    """(sim time [ns], value) of one component over an entity's chunks, in time order."""
    pairs = []
    for chunk in chunks:
        batch = chunk.to_record_batch()
        pairs += zip(batch.column("sim_time").cast(pa.int64()).to_pylist(), batch.column(name).to_pylist(), strict=True)
    return sorted(pairs, key=lambda pair: pair[0])


def _latest(rows: list[tuple[int, object]]) -> list[tuple[int, object]]:
    """The rows a viewer shows: at each time the last logged (an entity logged again at a time replaces it)."""
    return sorted(dict(rows).items(), key=lambda pair: pair[0])


def test_view_shows_what_a_user_must_see(mcap_file, tmp_path):
    out = tmp_path / "view.rrd"
    result = run_module("nodes.view", str(mcap_file), "--save", str(out))
    assert result.returncode == 0, result.stderr
    assert_a_user_sees_the_run(out, status_nodes=("plant", "firmware", "optimiser"))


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
    result = run_module("nodes.view", str(tmp_path))
    assert result.returncode == 2 and "a directory; expected an MCAP file" in result.stderr
    foreign = write_foreign_mcap(tmp_path / "camera.mcap")
    result = run_module("nodes.view", str(foreign))
    assert result.returncode == 2 and "without a tloc message" in result.stderr and result.stderr.count("\n") == 1
    assert not foreign.with_suffix(".rrd").exists()


def test_screenshot_script_cli():
    """docs/screenshots.py (rendering needs Xvfb and Vulkan, not run here): help, and a missing file is exit 2."""
    script = [sys.executable, str(ROOT / "docs" / "screenshots.py")]
    result = subprocess.run([*script, "--help"], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "--size" in result.stdout
    result = subprocess.run([*script, "absent.mcap"], cwd=ROOT, env=_env(), capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2 and "no such file" in result.stderr and "Traceback" not in result.stderr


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
    assert rows["/plots/q"] == rows["/world/robot/joints/joint_3"] == states
    assert rows["/plots/u"] == rows["/plots/u/disturbance"] == commands
    assert rows["/world/forecast"] == rows["/events/updates"] == POLICIES
    assert rows["/world/goal"] >= 1 and rows["/status/optimiser"] == sent["status"]
    q = np.array(column(chunks["/plots/q"], "Scalars:scalars"))
    np.testing.assert_allclose(q, [s.x[0:3] for s in decoded("state")])
    assert_a_user_sees_the_run(rrd, status_nodes=("optimiser",))  # the only Status the test publishes


# ----------------------------------------------------------------- ball game


@pytest.fixture(scope="module")
def catch_file(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("catch") / "catch.mcap", run_catch(), metadata=catch_metadata())


def _flown(state: np.ndarray, span_s: float, *, until_ground: bool = False) -> np.ndarray:
    """An independent twin of the ball's flight: scipy's RK45 at tight tolerance on b̈ = g − k‖ḃ‖ḃ
    (reference-ball.md), from ``state`` (6,) for ``span_s`` [s] or, ``until_ground``, to the landing height."""
    ball = default_ball_world().ball
    k = 0.5 * ball.air_density_kgpm3 * ball.drag_coefficient * np.pi * ball.radius_m**2 / ball.mass_kg

    def rhs(_, s):
        return np.concatenate([s[3:], ball.gravity_mps2 - k * np.linalg.norm(s[3:]) * s[3:]])

    def ground(_, s):
        return s[2] - (ball.ground_height_m + ball.radius_m)
    ground.terminal = True
    done = solve_ivp(rhs, (0.0, span_s), state, rtol=1e-11, atol=1e-12,
                     events=ground if until_ground else None)
    return done.y[:3, -1]


def assert_a_user_sees_the_ball_game(rrd: Path, records) -> None:
    """The ball game's entities, checked against the run's decoded messages: every measured centre at its
    frame time; per tracked frame the predicted flight from the estimate to its T (its end against scipy's
    flight); each intercept; each hit goal revision from the frame that sent it, with its arrow; each target
    from its release; each hit's flight to the ground and the landing point (against scipy's) labelled with
    launch's landing error."""
    _, chunks, _ = rrd_contents(rrd)
    frames = [f for f in decoded("camera", records) if f.seen]
    measured = _rows(chunks["/world/ball/measured"], "Points3D:positions")
    assert [t for t, _ in measured] == [f.sim_time_ns for f in frames] and len(frames) > 20
    np.testing.assert_allclose([p for _, [p] in measured], [f.position for f in frames], atol=1e-6)

    estimates = decoded("ball", records)
    tracked = [e for e in estimates if e.state is not None]
    predicted = _rows(chunks["/world/ball/prediction"], "LineStrips3D:strips")
    assert [t for t, _ in predicted] == [e.tick * TICK_NS for e in tracked]
    ends = []
    for (_, [strip]), e in zip(predicted, tracked, strict=True):
        np.testing.assert_allclose(strip[0], e.state[:3], atol=1e-6)
        if e.playable:
            ends.append(np.linalg.norm(np.array(strip[-1]) - _flown(e.state, (e.hit_time_ns - e.tick * TICK_NS) * 1e-9)))
    # The flight is 1.4e-10 m off scipy's (float64); the .rrd's float32 of ~3 m coordinates adds up to 4e-7 m.
    assert len(ends) > 20 and max(ends) < 1.2e-6, max(ends)
    playable = [e for e in tracked if e.playable]
    intercepts = _rows(chunks["/world/ball/intercept"], "Points3D:positions")
    assert [t for t, _ in intercepts] == [e.tick * TICK_NS for e in playable]
    np.testing.assert_allclose([p for _, [p] in intercepts], [e.hit_position for e in playable], atol=1e-6)

    goals = {(g.id, g.revision): g for g in decoded("goal", records)}
    sent = [(e.tick * TICK_NS, goals[(e.goal_id, e.revision)]) for e in estimates if e.goal_id]
    assert len(sent) == len({(g.id, g.revision) for _, g in sent}) > 20  # each revision once
    revisions = _rows(chunks["/world/hit_goal"], "Points3D:positions")
    assert [t for t, _ in revisions] == [t for t, _ in sent]
    np.testing.assert_allclose([p for _, [p] in revisions], [g.position for _, g in sent], atol=1e-6)
    arrows = _rows(chunks["/world/hit_goal/velocity"], "Arrows3D:vectors")
    np.testing.assert_allclose([a for _, [a] in arrows], [rl.VELOCITY_ARROW_S * g.velocity for _, g in sent],
                               atol=1e-6)
    labels = [label for _, [label] in _rows(chunks["/world/hit_goal"], "Points3D:labels")]
    assert labels == [f"goal {g.id} rev {g.revision}, T = {g.hit_time_ns * 1e-9:.3f} s" for _, g in sent]

    throws = decoded("throw", records)
    targets = _rows(chunks["/world/target"], "Points3D:positions")
    assert [t for t, _ in targets] == [m.release_time_ns for m in throws]
    np.testing.assert_allclose([p for _, [p] in targets], [m.target for m in throws], atol=1e-6)

    impacts = decoded("impact", records)
    expected = throw_results(catch_scenario(*CATCH), _catch_log(records))
    flights = _latest(_rows(chunks["/world/ball/after_hit"], "LineStrips3D:strips"))
    landings = _latest(_rows(chunks["/world/ball/landing"], "Points3D:positions"))
    landing_labels = _latest(_rows(chunks["/world/ball/landing"], "Points3D:labels"))
    assert [t for t, _ in flights] == [t for t, _ in landings] == [m.contact_time_ns for m in impacts]
    assert len(impacts) == len(throws) == 2
    for m, (_, [flight]), (_, [landing]), (_, [label]), result in zip(impacts, flights, landings, landing_labels,
                                                                       expected, strict=True):
        np.testing.assert_allclose(flight[0], m.ball_position, atol=1e-6)
        twin = _flown(np.concatenate([m.ball_position, m.ball_velocity_after]), 5.0, until_ground=True)
        # Linear interpolation between 1 ms samples: measured 3.4e-7 and 6.8e-7 m (float64), and float32.
        np.testing.assert_allclose(landing, twin, rtol=0, atol=2e-6)
        assert label == f"ball {m.ball_id} lands {result.landing_error_m * 100:.1f} cm from its target"


def _catch_log(records) -> CatchLog:
    """Launch's per-throw log of the run (nodes.run.catch), from the decoded messages."""
    log = CatchLog(dt_ns=TICK_NS)
    for topic in ("state", "command", *CATCH_TOPICS):
        for m in decoded(topic, records):
            log.take(topic, m)
    return log


def test_view_shows_the_ball_game(catch_file, tmp_path):
    out = tmp_path / "catch.rrd"
    result = run_module("nodes.view", str(catch_file), "--save", str(out), timeout=120)
    assert result.returncode == 0, result.stderr
    assert_a_user_sees_the_ball_game(out, run_catch())


def test_viewer_shows_a_live_ball_game(bus, processes, tmp_path):
    """The ball game's messages published live (the 1 kHz topics left out: they are scenario c's test), the
    same entities as the file view."""
    rrd = tmp_path / "live-catch.rrd"
    viewer = processes("-m", "nodes.viewer", "--robot", bus.robot, "--connect", bus.config.listen[0],
                       "--save", str(rrd), "--flush-ms", "50", log=tmp_path / "viewer.log")
    assert _wait_for(bus, lambda e: e == PeerAlive("viewer"), 60), (tmp_path / "viewer.log").read_text()
    topics = ("throw", "camera", "ball", "impact", "goal")
    pubs = _publishers(bus, topics, 30)
    sent: Counter = Counter()
    for r in run_catch():
        topic = keys.parse_key(r.key).topic
        if topic in pubs:
            pubs[topic].put(as_robot(r, bus.robot))
            sent[topic] += 1
    assert _wait_for(bus, _viewer_counted(sent, rejected=0), 60), (tmp_path / "viewer.log").read_text()
    viewer.send_signal(signal.SIGTERM)
    assert viewer.wait(30) == 0, (tmp_path / "viewer.log").read_text()
    assert_a_user_sees_the_ball_game(rrd, run_catch())


def test_live_viewer_draws_a_revision_whichever_half_comes_first(tmp_path):
    """On two keys the tracker's answer may overtake the goal revision it names: the revision is drawn once
    both are in, at the answer's frame tick, in either order."""
    from nodes.viewer import LiveScene
    from tloc_core.params import default_parameters

    estimates = [e for e in decoded("ball", run_catch()) if e.goal_id][:2]
    goals = {(g.id, g.revision): g for g in decoded("goal", run_catch())}
    rrd = tmp_path / "order.rrd"
    rec = rr.RecordingStream(rl.APPLICATION_ID)
    rec.set_sinks(rr.FileSink(rrd))
    scene = LiveScene(rec, default_parameters().robot)
    first, second = estimates
    scene.handle(Received("ball", first))  # the answer first
    scene.handle(Received("goal", goals[(first.goal_id, first.revision)]))
    scene.handle(Received("goal", goals[(second.goal_id, second.revision)]))  # the goal first
    scene.handle(Received("ball", second))
    rec.flush()
    rec.disconnect()
    rows = _rows(rrd_contents(rrd)[1]["/world/hit_goal"], "Points3D:positions")
    assert [t for t, _ in rows] == [first.tick * TICK_NS, second.tick * TICK_NS]
    np.testing.assert_allclose([p for _, [p] in rows], [goals[(e.goal_id, e.revision)].position for e in estimates],
                               atol=1e-6)
    assert not scene.revisions  # nothing left waiting


def test_live_viewer_labels_a_landing_whose_throw_came_after_its_impact(tmp_path):
    """On two keys of other priorities an Impact may overtake its Throw (a replay at --fast publishes a run in a
    burst): the landing is labelled with its distance to the target once the Throw is in."""
    from nodes.viewer import LiveScene
    from tloc_core.params import default_parameters

    impact, throw = decoded("impact", run_catch())[0], decoded("throw", run_catch())[0]
    assert impact.ball_id == throw.ball_id
    rrd = tmp_path / "order.rrd"
    rec = rr.RecordingStream(rl.APPLICATION_ID)
    rec.set_sinks(rr.FileSink(rrd))
    scene = LiveScene(rec, default_parameters().robot)
    scene.handle(Received("impact", impact))
    scene.handle(Received("throw", throw))
    rec.flush()
    rec.disconnect()
    [(t, [label])] = _latest(_rows(rrd_contents(rrd)[1]["/world/ball/landing"], "Points3D:labels"))
    assert t == impact.contact_time_ns and re.fullmatch(rf"ball {impact.ball_id} lands \d+\.\d cm from its target", label)
