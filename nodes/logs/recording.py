"""Read a tloc MCAP recording into numpy arrays.

    rec = load("recordings/run.mcap")     # RecordingError if missing or not MCAP
    rec.x[:, 0:3]                          # joint angles q [rad] at every State tick
    for o in goal_outcomes(rec): print(o.goal.id, o.position_error_m)
    for row in catch_rows(rec): print(row.throw.ball_id, row.hit, row.landing_error_m)   # a ball game

The file is what ``nodes.recorder`` writes (layout in ``nodes.logs.mcap_file``):
one channel per Zenoh key (``tloc/<robot>/state``, ``…/status/<node>``),
the payloads as they were on the bus, and a metadata record ``tloc.run``.
Channels ``<key>/rejected`` carry payloads the recorder could not decode:
they are counted, never decoded.

``nodes.logs.mcap_file.RecordingFile`` reads the file front to back without its
summary, so a recording cut short (the recorder was killed) still loads:
what is there is used, and :attr:`Recording.truncated` and a warning say so.
"""

from __future__ import annotations

import dataclasses
import sys
import tomllib
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from nodes.logs.mcap_file import REJECTED_SUFFIX, RUN_METADATA, TICK_NS, NotMcapError, RecordedMessage, RecordingFile
from nodes.tracker import GOAL_IDS_PER_BALL
from protocol import keys
from protocol import messages as msg
from protocol.messages import ProtocolError
from tloc_core.ball import Ball, default_ball_world, flight_path
from tloc_core.game import closest_approach_m
from tloc_core.params import Robot, default_parameters, parameters_from_dict
from tloc_core.scenario import BALL_GAME_SLOT_S

__all__ = [
    "RecordingError",
    "ChannelCount",
    "GoalOutcome",
    "Recording",
    "TIMING_FIELDS",
    "TICK_NS",
    "RUN_METADATA",
    "load",
    "load_printing_warnings",
    "disturbance_torque",
    "goal_outcomes",
    "CatchRow",
    "catch_rows",
    "flight_after_impact",
    "error_text",
    "outcome_text",
]

TIMING_FIELDS: Final = tuple(f.name for f in dataclasses.fields(msg.OptimiserTiming))
"""Columns of :attr:`Recording.timing_ms`: forecast_ms, linearise_ms, discretise_ms, dp_ms, total_ms."""

class RecordingError(Exception):
    """The file cannot be read as a tloc recording: missing, a directory, unreadable, not MCAP, or no tloc message in it."""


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
        goal_revisions: every goal sent, each (id, revision) once, ordered by (id, revision).
        throws: the ball game's throws, one per ball id, in order of ball id.
        observations: every camera frame (BallObservation), in tick order.
        estimates: every tracker answer (BallEstimate), in tick order.
        impacts: every ball-bat Impact, in order of contact time.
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
    goal_revisions: tuple[msg.Goal, ...] = ()
    throws: tuple[msg.Throw, ...] = ()
    observations: tuple[msg.BallObservation, ...] = ()
    estimates: tuple[msg.BallEstimate, ...] = ()
    impacts: tuple[msg.Impact, ...] = ()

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

    @property
    def robot(self) -> Robot:
        """The robot of the run: from the parameters the recorder stored, else the packaged reference robot."""
        text = self.run.get("parameters")
        return parameters_from_dict(tomllib.loads(text)).robot if text else default_parameters().robot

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


def error_text(outcome: GoalOutcome) -> str:
    """The errors reached at T in words: |Δp| and |Δv| in mm and mm/s (they are small); a reached outcome."""
    return f"|Δp| {outcome.position_error_m * 1e3:.2f} mm, |Δv| {outcome.velocity_error_mps * 1e3:.2f} mm/s"


def outcome_text(outcome: GoalOutcome) -> str:
    """One goal's result at T in words, as the views show it."""
    if not outcome.reached:
        return f"goal {outcome.goal.id} at T: no State at T"
    return f"goal {outcome.goal.id} at T: {error_text(outcome)}"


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


# ---------------------------------------------------------------- ball game

FLIGHT_SAMPLE_S: Final = 1e-3
FLIGHT_HORIZON_S: Final = 5.0  # a ball played back to a player lands well within this


def flight_after_impact(ball: Ball, impact: msg.Impact) -> np.ndarray:
    """The ball's path after a hit, (K, 3) [m]: free flight from the Impact's ball position and outgoing
    velocity, sampled every 1 ms, its last point on the ground (where the centre reaches
    ``ball.landing_height_m``, interpolated linearly), or after 5 s if it never lands."""
    s = np.concatenate([impact.ball_position, impact.ball_velocity_after])
    path = flight_path(ball, s, FLIGHT_SAMPLE_S, round(FLIGHT_HORIZON_S / FLIGHT_SAMPLE_S))[:, :3]
    below = np.flatnonzero(path[:, 2] < ball.landing_height_m)
    if not below.size:
        return path
    i, h = int(below[0]), ball.landing_height_m
    z0, z1 = path[i - 1, 2], path[i, 2]
    return np.vstack([path[:i], path[i - 1] + (path[i] - path[i - 1]) * (z0 - h) / (z0 - z1)])


@dataclass(frozen=True)
class CatchRow:
    """One throw of a ball game as the recording tells it (SI units).

    Attributes:
        throw: the Throw message.
        impact: the ball's Impact, None if it was not hit.
        revisions: the BallEstimates that sent a revision of the ball's hit goal, in tick order.
        peak_torque_nm: max |u| per axis over the commands of the throw's slot up to its rest goal's T, (3,).
        path_after_m: the ball's path after the hit, (K, 3) [m] (:func:`flight_after_impact`); (0, 3) unhit.
    """

    throw: msg.Throw
    impact: msg.Impact | None
    revisions: tuple[msg.BallEstimate, ...]
    peak_torque_nm: np.ndarray
    path_after_m: np.ndarray

    @property
    def hit(self) -> bool:
        return self.impact is not None

    @property
    def contact_time_s(self) -> float | None:
        return None if self.impact is None else self.impact.contact_time_ns * 1e-9

    @property
    def planned_T_s(self) -> float | None:
        """The last revision's T [s]."""
        return self.revisions[-1].hit_time_ns * 1e-9 if self.revisions else None

    @property
    def landing_point_m(self) -> np.ndarray | None:
        """Where the ball after the hit reaches the ground, (3,) [m]; None unhit or if it never lands."""
        return self.path_after_m[-1] if self.hit else None

    @property
    def landing_error_m(self) -> float | None:
        """Smallest distance of the path after the hit to the target [m] (the game's landing error)."""
        return closest_approach_m(self.path_after_m, self.throw.target) if self.hit else None


def catch_rows(rec: Recording, ball: Ball | None = None) -> list[CatchRow]:
    """One row per recorded Throw; ``ball`` defaults to the packaged ball world's ball.

    The throw of ball index i (0-based, in ball id order) plays in the slot that starts at
    i · BALL_GAME_SLOT_S and ends at its rest goal's T (the latest revision), or at the slot's end.
    """
    ball = ball or default_ball_world().ball
    impacts = {m.ball_id: m for m in rec.impacts}
    rest_goals = {g.id: g for g in rec.goal_revisions}  # the latest revision last
    rows = []
    for i, throw in enumerate(rec.throws):
        start_ns = round(i * BALL_GAME_SLOT_S * 1e9)
        rest = rest_goals.get(GOAL_IDS_PER_BALL * throw.ball_id + 2)  # the rest after the hit
        end_ns = start_ns + round(BALL_GAME_SLOT_S * 1e9) if rest is None else rest.hit_time_ns
        t = rec.command_sim_time_ns
        u = rec.u[(t >= start_ns) & (t < end_ns)]
        impact = impacts.get(throw.ball_id)
        rows.append(CatchRow(
            throw=throw, impact=impact,
            revisions=tuple(e for e in rec.estimates if e.ball_id == throw.ball_id and e.goal_id),
            peak_torque_nm=np.max(np.abs(u), axis=0, initial=0.0),
            path_after_m=_empty(3) if impact is None else flight_after_impact(ball, impact)))
    return rows


# ------------------------------------------------------------------ reading


@dataclass
class _Collector:
    """Decoded messages and counts while the file is read."""

    decoders: dict[str, tuple[str, type[msg.Message] | None]] = field(default_factory=dict)  # key -> suffix, class
    messages: Counter = field(default_factory=Counter)
    invalid: Counter = field(default_factory=Counter)
    first_error: dict[str, str] = field(default_factory=dict)
    decoded: dict[str, list[Any]] = field(default_factory=lambda: {topic: [] for topic in keys.TOPIC_MESSAGES})
    warnings: list[str] = field(default_factory=list)

    def _decoder(self, item: RecordedMessage) -> tuple[str, type[msg.Message] | None]:
        """(topic suffix, class that decodes the channel); class None for a channel to count but not decode."""
        if item.rejected:
            return "", None
        try:
            topic = keys.parse_key(item.key)
        except ProtocolError as error:
            self.warnings.append(f"channel {item.key!r} skipped: not a tloc key ({error})")
            return "", None
        expected = topic.message_class.protobuf_type()
        if item.schema_name != expected:
            self.warnings.append(f"channel {item.key!r} skipped: expected schema {expected}, got {item.schema_name!r}")
            return "", None
        return topic.topic, topic.message_class

    def add(self, item: RecordedMessage) -> None:
        """Count one message and keep it decoded, if its channel is one of ours and it decodes."""
        if item.key not in self.decoders:
            self.decoders[item.key] = self._decoder(item)
        suffix, cls = self.decoders[item.key]
        self.messages[item.key] += 1
        if cls is None:
            return
        try:
            decoded = cls.decode(item.data)
        except ProtocolError as error:
            self.invalid[item.key] += 1
            self.first_error.setdefault(item.key, str(error))
            return
        self.decoded[suffix].append(decoded)


def load(path: str | Path) -> Recording:
    """Read a tloc MCAP file; RecordingError if it is missing, a directory, not MCAP or holds no tloc
    message; a warning if it is cut short."""
    path = Path(path)
    if path.is_dir():
        raise RecordingError(f"{path}: a directory; expected an MCAP file (recordings/<UTC time>-<scenario>.mcap)")
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        source = RecordingFile(path)
    except NotMcapError as error:
        raise RecordingError(str(error)) from None
    collected = _Collector()
    for item in source.messages():
        collected.add(item)
    if not any(collected.decoded.values()):
        channels = ", ".join(sorted(collected.messages)[:5]) or "none"
        raise RecordingError(f"{path}: expected a tloc recording (channels tloc/<robot>/...), got an MCAP file "
                             f"without a tloc message (its channels: {channels})")
    cut_short = None if source.complete else source.problem or "no footer"
    notes = _notes(path, collected, cut_short)
    for note in notes:
        warnings.warn(note, stacklevel=2)
    d = collected.decoded
    return Recording(
        path=path, metadata=source.metadata, counts=_counts(collected), warnings=tuple(notes),
        truncated=cut_short is not None, **_state_arrays(d["state"]), **_command_arrays(d["command"]),
        schedules=tuple(sorted(d["gains"], key=lambda s: (s.first_tick, s.id))),
        goals=_latest_goals(d["goal"]), disturbances=_unique_disturbances(d["disturbance"]),
        statuses=_statuses(d["status"]), goal_revisions=_revisions(d["goal"]),
        throws=tuple(sorted({t.ball_id: t for t in d["throw"]}.values(), key=lambda t: t.ball_id)),
        observations=tuple(_by_tick(d["camera"])), estimates=tuple(_by_tick(d["ball"])),
        impacts=tuple(sorted(d["impact"], key=lambda m: m.contact_time_ns)),
    )


def load_printing_warnings(path: str | Path) -> Recording:
    """:func:`load` for the command lines: each warning goes to stderr as ``warning: …``."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        recording = load(path)
    for warning in caught:
        print(f"warning: {warning.message}", file=sys.stderr)
    return recording


def _notes(path: Path, collected: _Collector, cut_short: str | None) -> list[str]:
    """What the reader of the recording should know: skipped channels, truncation, undecodable messages."""
    notes = list(collected.warnings)
    if cut_short:
        notes.append(f"{path}: {cut_short}")
    for key, n in sorted(collected.invalid.items()):
        notes.append(f"{key}: {n} message(s) failed to decode, e.g. {collected.first_error[key]}")
    return notes


def _counts(collected: _Collector) -> dict[str, ChannelCount]:
    """Per channel topic, sorted."""
    return {key: ChannelCount(key, n, collected.invalid[key]) for key, n in sorted(collected.messages.items())}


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


def _revisions(goals: list[msg.Goal]) -> tuple[msg.Goal, ...]:
    """Each (id, revision) once (the last received), ordered by id, then revision."""
    unique = {(g.id, g.revision): g for g in goals}
    return tuple(unique[key] for key in sorted(unique))


def _unique_disturbances(disturbances: list[msg.Disturbance]) -> tuple[msg.Disturbance, ...]:
    """Re-sends carry the same publisher and sequence number: keep each once, as the plant does."""
    unique = {(d.header.publisher, d.header.sequence): d for d in disturbances}
    return tuple(sorted(unique.values(), key=lambda d: d.start_ns))


def _statuses(statuses: list[msg.Status]) -> dict[str, tuple[msg.Status, ...]]:
    nodes: dict[str, list[msg.Status]] = {}
    for s in statuses:
        nodes.setdefault(s.node, []).append(s)
    return {node: tuple(items) for node, items in sorted(nodes.items())}
