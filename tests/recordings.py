"""What the tests of recordings share: message samples, a recorder process, a recorded lockstep run
(tests/test_recorder.py, tests/test_replay.py), and an in-process run of scenario c written by the
real recorder (tests/test_report.py, tests/test_viewer.py), and a two-throw ball game recorded the same way.

The in-process run: the plant, firmware, optimiser and goal nodes' own step
functions on a MemoryBus (tests/memory_stack.py), lockstep, scenario c (the
paper's disturbance experiment). A "recorder" endpoint on the bus sees every
payload, and nodes.recorder.McapRecorder writes them as the recorder node does.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from nodes.bus.transport import BusConfig, Event, MemoryBus, PeerAlive, Received, ZenohTransport
from nodes.recorder import McapRecorder, run_metadata
from nodes.run.scenarios import Scenario, catch_scenario, scenario
from nodes.run.supervise import free_port
from protocol import keys
from protocol import messages as msg
from protocol.messages import Command, GainSchedule, Goal, Header, NodeState, OptimiserTiming, State, Status
from tloc_core.optimiser import warm_up

from memory_stack import MemoryStack
from stack import launched, processes, unique_robot

ROBOT = "doggy"
RUN_ID = MemoryBus.run_id
"""The run of every sample and of the in-process run; the recorder processes started here record it."""


# ------------------------------------------------------------------ samples

def state(k: int, sequence: int | None = None, robot: str = ROBOT) -> State:
    """State(k) from "plant" with recognisable numbers."""
    return State(header=Header(robot=robot, publisher="plant", sequence=k if sequence is None else sequence, run_id=RUN_ID), tick=k,
                 sim_time_ns=k * 1_000_000, x=np.arange(12) * 0.1 + k, bat_position=np.full(3, 0.5 * k),
                 bat_velocity=np.full(3, -1.0 * k))


def command(k: int, torque: tuple[float, float, float] = (1.0, -2.0, 0.25), schedule: int = 1) -> Command:
    return Command(header=Header(robot=ROBOT, publisher="firmware", sequence=k, run_id=RUN_ID), tick=k, torque=np.array(torque),
                   gain_schedule_id=schedule)


def gains(first_tick: int, horizon: int, schedule: int, sequence: int = 0) -> GainSchedule:
    rng = np.random.default_rng(schedule)
    return GainSchedule(header=Header(robot=ROBOT, publisher="optimiser", sequence=sequence, run_id=RUN_ID), id=schedule,
                        first_tick=first_tick, gains=rng.standard_normal((horizon, 3, 13)),
                        forecast=rng.standard_normal((horizon + 1, 12)), goal_id=1,
                        timing=OptimiserTiming(forecast_ms=1, linearise_ms=1, discretise_ms=1, dp_ms=1, total_ms=4))


def status(node: str, sim_time_ns: int, sequence: int = 0) -> Status:
    return Status(header=Header(robot=ROBOT, publisher=node, sequence=sequence, run_id=RUN_ID), node=node, state=NodeState.RUNNING,
                  sim_time_ns=sim_time_ns, counters={"ticks": 3})


def goal() -> Goal:
    return Goal(header=Header(robot=ROBOT, publisher="goal", sequence=0, run_id=RUN_ID), id=1, position=np.array([0.0, 0.0, 1.9]),
                velocity=np.array([5.0, 0.0, 0.0]), hit_time_ns=300_000_000, q_p=1.0, q_v=1.0, q_vib=0.0, r_tau=0.0)


class FakeClock:
    """A monotonic clock [s] the test moves by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


# ------------------------------------------------------------------ bus helpers (also used by test_replay)

def bus_session(robot: str, connect: tuple[str, ...] = (), subscribe: tuple[str, ...] = ("status",),
           port: int | None = None) -> ZenohTransport:
    """A test-side Zenoh session on loopback that watches liveliness."""
    config = BusConfig(robot=robot, listen=(f"tcp/127.0.0.1:{port or free_port()}",), connect=connect, run_id=RUN_ID)
    return ZenohTransport(config, "tester", subscribe=subscribe, watch=True)


def wait_for(bus: ZenohTransport, predicate: Callable[[Event], bool], what: str, *,
             watch: tuple[subprocess.Popen, ...] = (), timeout_s: float = 120.0) -> Event:
    """The first event that satisfies ``predicate``; fail early if a watched process exits."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        event = bus.receive(0.05)
        if event is not None and predicate(event):
            return event
        for process in watch:
            if process.poll() is not None:
                output = process.communicate()[0]
                raise AssertionError(f"waiting for {what}: expected {process.args[2]} to run, it exited "
                                     f"with {process.returncode}:\n{output}")
    raise AssertionError(f"expected {what} within {timeout_s} s, it did not come")


def recorder_status(counter: str, at_least: int) -> Callable[[Event], bool]:
    """Predicate: a recorder Status whose ``counter`` reached ``at_least``."""
    return lambda e: (isinstance(e, Received) and e.topic == "status" and e.message.node == "recorder"
                      and e.message.counters.get(counter, 0) >= at_least)


@contextmanager
def running_recorder(robot: str, path: Path, *extra: str) -> Iterator[tuple[subprocess.Popen, str, ZenohTransport]]:
    """A recorder process listening on its own port, alive (token seen); its process, endpoint and a tester session."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = [sys.executable, "-m", "nodes.recorder", "--robot", robot, "--listen", endpoint, "--file", str(path),
            "--run-id", str(RUN_ID), *extra]
    with processes(argv) as (recorder,):
        bus = bus_session(robot, connect=(endpoint,))
        try:
            wait_for(bus, lambda e: isinstance(e, PeerAlive) and e.node == "recorder", "the recorder's liveliness token",
                     watch=(recorder,))
            yield recorder, endpoint, bus
        finally:
            bus.close()


def stop(process: subprocess.Popen, timeout_s: float = 30.0) -> tuple[int, str]:
    """SIGTERM, then its exit code and output."""
    process.send_signal(signal.SIGTERM)
    output, _ = process.communicate(timeout=timeout_s)
    return process.returncode, output


def record_lockstep_run(tmp: Path, scenario: str) -> tuple[Path, dict, str]:
    """Record a lockstep run of ``scenario`` (recorder alive before launch starts): file, launch's result, robot."""
    robot = unique_robot()
    path = tmp / f"{scenario}.mcap"
    with running_recorder(robot, path, "--scenario", scenario) as (recorder, endpoint, _):
        # Every node connects to the recorder directly: through gossip alone its first messages could miss it.
        with launched(tmp, "--scenario", scenario, "--no-record", "--connect", endpoint, "--run-id", str(RUN_ID),
                      robot=robot) as run:
            code = run.wait(timeout=300)
            assert code == 0, f"expected launch.py to exit 0, got {code}:\n{run.output}"
        code, output = stop(recorder)
        assert code == 0, f"expected the recorder to exit 0 on SIGTERM, got {code}:\n{output}"
    return path, run.result()[scenario], robot


# ------------------------------------------------------------------ an in-process run, recorded

WALL_START_NS = 1_797_000_000_000_000_000  # receive wall time of the first message [ns]


@dataclass(frozen=True)
class Recorded:
    """One payload as the recorder received it: the Zenoh key it came on, and its bytes."""

    key: str
    payload: bytes


def _key(topic: str, payload: bytes) -> str:
    """The Zenoh key of a MemoryBus topic (the bus has one "status" topic; Zenoh one key per node)."""
    if topic == "status":
        return keys.status(ROBOT, msg.Status.decode(payload).node)
    return f"{keys.PREFIX}/{ROBOT}/{topic}"


@cache
def recorder_metadata() -> dict[str, str]:
    """The "tloc.run" record as the recorder node writes it (scenario, robot, the parameter TOML, versions, …)."""
    return run_metadata("c", ROBOT, "zstd", RUN_ID)


@cache
def run_scenario(name: str = "c") -> tuple[Recorded, ...]:
    """Every payload of one lockstep run of scenario ``name``, in the order the recorder received them."""
    return _record(scenario(name))


CATCH = (2, 1, "default")
"""The recorded ball game: catch_scenario(throws, seed, camera) — two throws, both hit."""


@cache
def run_catch() -> tuple[Recorded, ...]:
    """Every payload of a lockstep ball game (:data:`CATCH`, about a minute here), as the recorder received them."""
    return _record(catch_scenario(*CATCH))


@cache
def catch_metadata() -> dict[str, str]:
    return run_metadata("catch", ROBOT, "zstd", RUN_ID)


def _record(sc: Scenario) -> tuple[Recorded, ...]:
    warm_up(sc.params.robot, sc.params.timing)  # as the optimiser node does before it announces itself
    bus = MemoryBus(ROBOT)
    recorder = bus.endpoint("recorder", tuple(keys.TOPIC_MESSAGES))  # before the stack: it sees the goals too
    MemoryStack(sc, bus=bus).run()
    return tuple(Recorded(_key(topic, payload), payload) for topic, payload in recorder.inbox)


def as_robot(recorded: Recorded, robot: str) -> bytes:
    """A recorded payload with ``robot`` in its header, for a key of that robot: nodes reject a header
    that names another robot than the key."""
    message = keys.parse_key(recorded.key).message_class._PB.FromString(recorded.payload)
    message.header.robot = robot
    return message.SerializeToString(deterministic=True)


def write_recording(path: Path, records: tuple[Recorded, ...] | None = None, *, garbage: int = 0,
                    chunk_bytes: int = 64 * 1024, metadata: dict[str, str] | None = None) -> Path:
    """An MCAP file of ``records`` (default: the scenario c run), written by the recorder's McapRecorder.

    ``garbage`` adds that many undecodable payloads on tloc/<robot>/state (the recorder files them
    under tloc/<robot>/state/rejected). ``metadata``: the "tloc.run" record, default scenario c's.
    """
    records = run_scenario() if records is None else records
    garbage_records = (Recorded(f"{keys.PREFIX}/{ROBOT}/state", b"\x07garbage"),) * garbage
    with path.open("wb") as stream:
        recorder = McapRecorder(stream, metadata=metadata or recorder_metadata(), chunk_bytes=chunk_bytes, run_id=RUN_ID)
        for i, r in enumerate((*records, *garbage_records)):
            recorder.record(r.key, r.payload, WALL_START_NS + 1000 * i)
        recorder.finish()
    return path


def decoded(topic: str, records: tuple[Recorded, ...] | None = None) -> list:
    """The messages of ``records`` (default: the scenario c run) on one topic ("state", "status": every node's),
    decoded here (independently of nodes.logs.recording)."""
    cls = keys.TOPIC_MESSAGES[topic]
    return [cls.decode(r.payload) for r in (run_scenario() if records is None else records)
            if keys.parse_key(r.key).topic == topic]


def write_foreign_mcap(path: Path) -> Path:
    """A valid MCAP file of someone else's: one JSON channel, no tloc key."""
    from mcap.writer import Writer

    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema("pose", "jsonschema", b"{}")
        channel = writer.register_channel("/camera/pose", "json", schema)
        for i in range(3):
            writer.add_message(channel, log_time=i, data=b'{"x": 1}', publish_time=i)
        writer.finish()
    return path
