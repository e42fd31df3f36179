"""Read a tloc MCAP recording into numpy arrays.

    rec = load("recordings/run.mcap")     # RecordingError if missing or not MCAP
    rec.x[:, 0:3]                          # joint angles q [rad] at every State tick
    for o in goal_outcomes(rec): print(o.goal.id, o.position_error_m)

The file is what ``nodes.recorder`` writes: one channel per Zenoh key
(``tloc/<robot>/state``, ``…/status/<node>``), protobuf messages whose bytes
are ``protocol.messages.<Type>.encode()``, log time = receive wall time [ns],
publish time = sim time [ns], and a metadata record ``tloc.run``. Channels
``<key>/rejected`` carry payloads the recorder could not decode: they are
counted, never decoded.

The file is read front to back without seeking, so a recording cut short
(the recorder was killed: no summary, maybe half a chunk) still loads: what
is there is used and :attr:`Recording.truncated` and a warning say so.
"""

from __future__ import annotations

import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC

from protocol import keys
from protocol import messages as msg
from protocol.messages import ProtocolError
from tloc_core.params import default_parameters

__all__ = [
    "RecordingError",
    "ChannelCount",
    "GoalOutcome",
    "Recording",
    "TIMING_FIELDS",
    "RUN_METADATA",
    "load",
    "disturbance_torque",
    "goal_outcomes",
]

RUN_METADATA: Final = "tloc.run"
"""Name of the metadata record describing the run (scenario, robot, …)."""

REJECTED_SUFFIX: Final = "/rejected"

TIMING_FIELDS: Final = ("forecast_ms", "linearise_ms", "discretise_ms", "dp_ms", "total_ms")
"""Columns of :attr:`Recording.timing_ms`, in OptimiserTiming's order."""

TICK_NS: Final = default_parameters().timing.firmware_period_ns
"""One firmware tick [ns]: converts Command and GainSchedule ticks to sim time."""

class RecordingError(Exception):
    """The file cannot be read as a tloc recording: missing, unreadable or not MCAP."""


@dataclass(frozen=True)
class ChannelCount:
    """Messages seen on one channel: all of them, and those that failed to decode or validate."""

    topic: str
    messages: int = 0
    invalid: int = 0

    @property
    def rejected_channel(self) -> bool:
        """Whether this is a ``<key>/rejected`` channel (garbage the recorder kept as evidence)."""
        return self.topic.endswith(REJECTED_SUFFIX)


@dataclass(frozen=True)
class GoalOutcome:
    """Desired against reached bat motion at one goal's time T.

    Attributes:
        goal: the goal (latest version of its id).
        tick: tick of the State at T, None when the recording has no State at T.
        reached_position_m: bat centre at T, (3,) [m], or None.
        reached_velocity_mps: bat velocity at T, (3,) [m/s], or None.
    """

    goal: msg.Goal
    tick: int | None = None
    reached_position_m: np.ndarray | None = None
    reached_velocity_mps: np.ndarray | None = None

    @property
    def reached(self) -> bool:
        return self.reached_position_m is not None

    @property
    def position_error_m(self) -> float | None:
        """|p(T) − p_desired| [m]."""
        if self.reached_position_m is None:
            return None
        return float(np.linalg.norm(self.reached_position_m - self.goal.position))

    @property
    def velocity_error_mps(self) -> float | None:
        """|v(T) − v_desired| [m/s]."""
        if self.reached_velocity_mps is None:
            return None
        return float(np.linalg.norm(self.reached_velocity_mps - self.goal.velocity))


def _empty(*shape: int) -> np.ndarray:
    return np.zeros((0, *shape))


@dataclass(frozen=True)
class Recording:
    """A tloc run as arrays, time along axis 0, sorted by tick (one row per tick).

    Attributes:
        path: the file read.
        metadata: metadata records by name (``metadata[RUN_METADATA]``: scenario, robot, …).
        counts: per channel topic, how many messages and how many failed to decode.
        warnings: what was wrong with the file (truncation, undecodable messages, …).
        truncated: the file ended before its footer (recorder killed).
        tick: State ticks, (T,).
        sim_time_ns: State sim times, (T,) [ns].
        x: plant state (q, q̇, θ, θ̇), (T, 12) [rad, rad/s].
        bat_position_m: (T, 3) [m].
        bat_velocity_mps: (T, 3) [m/s].
        command_tick: Command ticks, (C,).
        u: commanded joint torque, (C, 3) [N m].
        command_schedule_id: the schedule that produced each command (0 = none), (C,).
        schedules: every GainSchedule in order of first tick, acknowledgements (N = 0) included.
        goals: the latest version of each goal id, ordered by hit time T.
        disturbances: each disturbance once (re-sends dropped), in order of start.
        statuses: every Status, per node, in file order.
    """

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    counts: dict[str, ChannelCount] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    truncated: bool = False
    tick: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    sim_time_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    x: np.ndarray = field(default_factory=lambda: _empty(msg.STATE_DIM))
    bat_position_m: np.ndarray = field(default_factory=lambda: _empty(3))
    bat_velocity_mps: np.ndarray = field(default_factory=lambda: _empty(3))
    command_tick: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    u: np.ndarray = field(default_factory=lambda: _empty(3))
    command_schedule_id: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    schedules: tuple[msg.GainSchedule, ...] = ()
    goals: tuple[msg.Goal, ...] = ()
    disturbances: tuple[msg.Disturbance, ...] = ()
    statuses: dict[str, tuple[msg.Status, ...]] = field(default_factory=dict)

    @property
    def sim_time_s(self) -> np.ndarray:
        """State sim times [s], (T,)."""
        return self.sim_time_ns * 1e-9

    @property
    def command_sim_time_ns(self) -> np.ndarray:
        """Start of each command's tick [ns], (C,): u is held over [t_k, t_k+1)."""
        return self.command_tick * TICK_NS

    @property
    def policies(self) -> tuple[msg.GainSchedule, ...]:
        """The schedules that carry a policy (N > 0): one per optimiser update that planned."""
        return tuple(s for s in self.schedules if s.horizon > 0)

    @property
    def update_ticks(self) -> np.ndarray:
        """First tick of each policy: where the firmware switches to a new one, (S,)."""
        return np.array([s.first_tick for s in self.policies], dtype=np.int64)

    @property
    def forecasts(self) -> tuple[np.ndarray, ...]:
        """Each policy's forecast x*, (N + 1, 12) from its first tick."""
        return tuple(s.forecast for s in self.policies)

    @property
    def timing_ms(self) -> np.ndarray:
        """Optimiser wall time per policy, (S, 5) [ms], columns :data:`TIMING_FIELDS`."""
        rows = [[getattr(s.timing, name) for name in TIMING_FIELDS] for s in self.policies]
        return np.array(rows, dtype=float).reshape(-1, len(TIMING_FIELDS))

    @property
    def overruns(self) -> dict[str, int]:
        """The ``overruns`` counter of each node that reports one, from its latest Status."""
        out = {}
        for node, statuses in self.statuses.items():
            values = [s.counters["overruns"] for s in statuses if "overruns" in s.counters]
            if values or node == "optimiser":
                out[node] = values[-1] if values else 0  # a Counter omits a count still at 0
        return out

    @property
    def run(self) -> dict[str, str]:
        """The ``tloc.run`` metadata (empty if the recorder wrote none)."""
        return self.metadata.get(RUN_METADATA, {})

    def disturbance_at(self, sim_time_ns: np.ndarray) -> np.ndarray:
        """Total disturbance torque acting at each sim time, (n, 3) [N m]."""
        return disturbance_torque(self.disturbances, sim_time_ns)


def disturbance_torque(disturbances: tuple[msg.Disturbance, ...] | list[msg.Disturbance],
                       sim_time_ns: np.ndarray) -> np.ndarray:
    """Sum of the disturbances active at each sim time [ns], (n, 3) [N m].

    Active means start <= t < end, as the plant applies them (at the start of each tick).
    """
    t = np.asarray(sim_time_ns, dtype=np.int64)
    torque = np.zeros((t.size, msg.N_JOINTS))
    for d in disturbances:
        active = t >= d.start_ns
        if d.end_ns is not None:
            active &= t < d.end_ns
        torque[active] += d.torque
    return torque


def goal_outcomes(rec: Recording) -> list[GoalOutcome]:
    """Desired and reached p and v for every goal, from the State recorded at exactly T."""
    index = {int(t): i for i, t in enumerate(rec.sim_time_ns)}
    out = []
    for goal in rec.goals:
        i = index.get(goal.hit_time_ns)
        if i is None:
            out.append(GoalOutcome(goal))
        else:
            out.append(GoalOutcome(goal, int(rec.tick[i]), rec.bat_position_m[i], rec.bat_velocity_mps[i]))
    return out


# ------------------------------------------------------------------ reading


@dataclass
class _Collector:
    """Decoded messages and counts while the file is read."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, tuple[str, type[msg.Message] | None]] = field(default_factory=dict)
    messages: Counter = field(default_factory=Counter)
    invalid: Counter = field(default_factory=Counter)
    first_error: dict[str, str] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    decoded: dict[str, list[Any]] = field(default_factory=lambda: {topic: [] for topic in keys.TOPIC_MESSAGES})
    warnings: list[str] = field(default_factory=list)

    def channel(self, record: Channel) -> None:
        self.channels[record.id] = (record.topic, self._message_class(record))

    def _message_class(self, channel: Channel) -> type[msg.Message] | None:
        """The class that decodes this channel, or None for a channel to count but not decode."""
        if channel.topic.endswith(REJECTED_SUFFIX):
            return None
        try:
            cls = keys.parse_key(channel.topic).message_class
        except ProtocolError as error:
            self.warnings.append(f"channel {channel.topic!r} skipped: not a tloc key ({error})")
            return None
        schema = self.schemas.get(channel.schema_id)
        if schema is not None and schema.name != cls.protobuf_type():
            self.warnings.append(
                f"channel {channel.topic!r} skipped: expected schema {cls.protobuf_type()}, got {schema.name!r}")
            return None
        return cls

    def message(self, record: Message) -> None:
        topic, cls = self.channels.get(record.channel_id, (f"<channel {record.channel_id}>", None))
        self.messages[topic] += 1
        if cls is None:
            return
        try:
            decoded = cls.decode(record.data)
        except ProtocolError as error:
            self.invalid[topic] += 1
            self.first_error.setdefault(topic, str(error))
            return
        self.decoded[keys.parse_key(topic).topic].append(decoded)


def _read(path: Path) -> tuple[_Collector, str | None]:
    """Every record of the file, front to back: (what was read, why it ended early or None)."""
    collected = _Collector()
    try:
        stream = path.open("rb")
    except OSError as error:
        raise RecordingError(f"{path}: cannot open: {error.strerror or error}") from error
    with stream:
        if stream.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
        stream.seek(0)
        records = StreamReader(stream, validate_crcs=False).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return collected, None
            except Exception as error:  # noqa: BLE001
                # A record cut off by the end of the file makes the parser or a
                # chunk's decompressor raise whatever it raises (EndOfFile,
                # struct.error, ZstdError, ...): everything before it is good.
                return collected, f"{type(error).__name__}: {error}"
            _dispatch(collected, record)


def _dispatch(collected: _Collector, record: Any) -> None:
    if isinstance(record, Schema):
        collected.schemas[record.id] = record
    elif isinstance(record, Channel):
        collected.channel(record)
    elif isinstance(record, Message):
        collected.message(record)
    elif isinstance(record, Metadata):
        collected.metadata[record.name] = dict(record.metadata)


def load(path: str | Path) -> Recording:
    """Read a tloc MCAP file; RecordingError if it is missing or not MCAP, a warning if it is truncated."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    collected, cut_short = _read(path)
    notes = list(collected.warnings)
    if cut_short:
        notes.append(f"{path}: the file ends early ({cut_short}); using what is there")
    for topic, n in sorted(collected.invalid.items()):
        notes.append(f"{topic}: {n} message(s) failed to decode, e.g. {collected.first_error[topic]}")
    for note in notes:
        warnings.warn(note, stacklevel=2)
    counts = {topic: ChannelCount(topic, n, collected.invalid[topic]) for topic, n in sorted(collected.messages.items())}
    for topic, _ in collected.channels.values():
        counts.setdefault(topic, ChannelCount(topic))
    d = collected.decoded
    return Recording(
        path=path, metadata=collected.metadata, counts=dict(sorted(counts.items())), warnings=tuple(notes),
        truncated=cut_short is not None, **_state_arrays(d["state"]), **_command_arrays(d["command"]),
        schedules=tuple(sorted(d["gains"], key=lambda s: (s.first_tick, s.id))),
        goals=_latest_goals(d["goal"]), disturbances=_unique_disturbances(d["disturbance"]),
        statuses=_statuses(d["status"]),
    )


def _by_tick(items: list[Any]) -> list[Any]:
    """One message per tick, in tick order (the first if a tick was recorded twice)."""
    seen: dict[int, Any] = {}
    for item in items:
        seen.setdefault(item.tick, item)
    return [seen[t] for t in sorted(seen)]


def _state_arrays(states: list[msg.State]) -> dict[str, np.ndarray]:
    states = _by_tick(states)
    if not states:
        return {}
    return {
        "tick": np.array([s.tick for s in states], dtype=np.int64),
        "sim_time_ns": np.array([s.sim_time_ns for s in states], dtype=np.int64),
        "x": np.array([s.x for s in states]),
        "bat_position_m": np.array([s.bat_position for s in states]),
        "bat_velocity_mps": np.array([s.bat_velocity for s in states]),
    }


def _command_arrays(commands: list[msg.Command]) -> dict[str, np.ndarray]:
    commands = _by_tick(commands)
    if not commands:
        return {}
    return {
        "command_tick": np.array([c.tick for c in commands], dtype=np.int64),
        "u": np.array([c.torque for c in commands]),
        "command_schedule_id": np.array([c.gain_schedule_id for c in commands], dtype=np.int64),
    }


def _latest_goals(goals: list[msg.Goal]) -> tuple[msg.Goal, ...]:
    """A re-sent or refined goal replaces the one with its id, as in the optimiser."""
    latest = {g.id: g for g in goals}
    return tuple(sorted(latest.values(), key=lambda g: (g.hit_time_ns, g.id)))


def _unique_disturbances(disturbances: list[msg.Disturbance]) -> tuple[msg.Disturbance, ...]:
    """Re-sends carry the same publisher and sequence number: keep each once, as the plant does."""
    unique = {(d.header.publisher, d.header.sequence): d for d in disturbances}
    return tuple(sorted(unique.values(), key=lambda d: d.start_ns))


def _statuses(statuses: list[msg.Status]) -> dict[str, tuple[msg.Status, ...]]:
    nodes: dict[str, list[msg.Status]] = {}
    for s in statuses:
        nodes.setdefault(s.node, []).append(s)
    return {node: tuple(items) for node, items in sorted(nodes.items())}
