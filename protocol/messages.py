"""Validated, immutable Python views of the tloc wire messages.

One frozen dataclass per message of ``tloc.proto``, in the style of
mcap-python's ``records.py``: ``encode() -> bytes`` and
``classmethod decode(data) -> Self``. Vectors are read-only float64 numpy
arrays, ticks and times are Python ints (times in integer ns, never floats).

Construction validates (types, shapes, finiteness, ranges) and ``decode``
reuses the same checks, so every instance in the system is well formed.
Every failure raises :class:`ProtocolError` naming the field, what was
expected and what came.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import functools
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Final, Self

import numpy as np
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.message import DecodeError
from google.protobuf.message import Message as PbMessage

from . import tloc_pb2 as pb

SCHEMA_VERSION: Final = 1
"""Version of tloc.proto's message layout; decode rejects any other."""

SCHEMA_ENCODING: Final = "protobuf"
"""MCAP schema encoding of ``Message.file_descriptor_set()`` data."""

MESSAGE_ENCODING: Final = "protobuf"
"""MCAP channel message encoding of ``encode()`` output."""

N_JOINTS: Final = 3
STATE_DIM: Final = 12  # x = (q, q_dot, theta, theta_dot), 3 joints each
GAIN_COLUMNS: Final = STATE_DIM + 1  # gains act on the homogeneous state (x, 1)
CARTESIAN_DIM: Final = 3

UINT32_MAX: Final = 2**32 - 1
UINT64_MAX: Final = 2**64 - 1
INT64_MAX: Final = 2**63 - 1

TICK_NS: Final = 1_000_000
"""A tick is one 1 ms firmware period."""
MAX_RUN_NS: Final = 3_600 * 10**9
"""The longest run the protocol carries: 1 h of sim time. Times above it and ticks above
:data:`MAX_TICK` are rejected, so that no well-formed message can make a node compute a time
beyond int64 (tick 2**64 - 1 did, building its Status) or plan a horizon it cannot hold."""
MAX_TICK: Final = MAX_RUN_NS // TICK_NS

_RUN_ID_TAG: Final = b"\x31"  # Header.run_id: field 6, wire type 1 (fixed64)

_NAME_FORBIDDEN: Final = "/*$?#"  # key-expression separators and wildcards


class ProtocolError(ValueError):
    """A message failed validation, on construction or when decoding a payload."""


class NodeState(enum.IntEnum):
    """Lifecycle state of a node, as in ``tloc.v1.NodeState`` (0 = unset is not a state)."""

    STARTING = pb.NODE_STATE_STARTING
    WAITING = pb.NODE_STATE_WAITING  # up, waiting for its inputs
    RUNNING = pb.NODE_STATE_RUNNING
    STOPPING = pb.NODE_STATE_STOPPING
    STOPPED = pb.NODE_STATE_STOPPED
    FAILED = pb.NODE_STATE_FAILED


# ---------------------------------------------------------------- validation


def validate_name(name: object, what: str = "robot name") -> str:
    """Return ``name`` if it can be one chunk of a key expression, else raise.

    Robot and node names end up in keys like ``tloc/<robot>/status/<node>``,
    so they must be non-empty, printable and free of ``/ * $ ? #`` and whitespace.
    """
    if type(name) is str and name in _VALID_NAMES:
        return name  # every message carries two names, the same ones all run long: check each once
    if not isinstance(name, str):
        raise ProtocolError(f"{what}: expected a str, got {type(name).__name__} {name!r}")
    if not name:
        raise ProtocolError(f"{what}: expected a non-empty name, got ''")
    for char in name:
        if char in _NAME_FORBIDDEN or char.isspace() or not char.isprintable():
            raise ProtocolError(
                f"{what}: {name!r} contains {char!r}; names must be non-empty, printable "
                f"and contain no '/', '*', '$', '?', '#' or whitespace"
            )
    if len(_VALID_NAMES) < 4096:  # bounded: garbage with ever-new names cannot grow it without end
        _VALID_NAMES.add(name)
    return name


_VALID_NAMES: set[str] = set()


def _integer(field: str, value: object, low: int, high: int, unit: str = "") -> int:
    """Return ``value`` as an int in [low, high]; floats are rejected, not truncated."""
    if type(value) is int and low <= value <= high:
        return value  # the common case, first: ten of these per 1 kHz tick
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ProtocolError(f"{field}: expected an integer{unit}, got {type(value).__name__} {value!r}")
    number = int(value)
    if not low <= number <= high:
        raise ProtocolError(f"{field}: expected {low} <= value <= {high}, got {number}")
    return number


def _uint64(field: str, value: object, low: int = 0) -> int:
    return _integer(field, value, low, UINT64_MAX)


def _tick(field: str, value: object) -> int:
    """A tick of a run: 0 <= tick <= MAX_TICK."""
    return _integer(field, value, 0, MAX_TICK)


def _time_ns(field: str, value: object) -> int:
    """Sim time: integer ns from the start of the simulation, so >= 0, and at most MAX_RUN_NS."""
    return _integer(field, value, 0, MAX_RUN_NS, unit=" number of ns")


def header_tail(run_id: int) -> bytes:
    """The last bytes of every canonical payload of run ``run_id`` (b"" for 0, no run).

    The header is a message's last field and the run id its header's last (fixed64),
    so ``payload.endswith(header_tail(run))`` tells a run's messages from every other
    run's without parsing: a test of a few ns, where parsing takes µs.
    """
    run_id = _uint64("run_id", run_id)
    return _RUN_ID_TAG + run_id.to_bytes(8, "little") if run_id else b""


def _real(field: str, value: object, low: float = -math.inf) -> float:
    """Return ``value`` as a finite float >= low."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ProtocolError(f"{field}: expected a float, got {type(value).__name__} {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ProtocolError(f"{field}: expected a finite float, got {number}")
    if number < low:
        raise ProtocolError(f"{field}: expected a float >= {low}, got {number}")
    return number


def _float_array(field: str, value: object) -> np.ndarray:
    """Return a float64 copy of ``value``: a copy, so the message cannot change when the caller's array does."""
    try:
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ProtocolError(f"{field}: expected an array of floats, got {type(value).__name__}") from error


def _all_finite(flat: np.ndarray) -> bool:
    """Whether every value of ``flat`` is finite: ``np.isfinite(flat).all()`` at half the cost (``all``
    is a Python wrapper; count_nonzero is not), for the checks that run every 1 ms tick."""
    return np.count_nonzero(np.isfinite(flat)) == flat.size


def _frozen(field: str, array: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Return ``array`` made read-only after checking it has exactly ``shape`` and only finite values."""
    if array.shape != shape:
        raise ProtocolError(f"{field}: expected shape {shape}, got {array.shape}")
    if not _all_finite(array):
        bad = np.flatnonzero(~np.isfinite(array))
        index = np.unravel_index(bad[0], shape)
        raise ProtocolError(f"{field}: expected finite values, got {array[index]} at index {[int(i) for i in index]}")
    array.flags.writeable = False
    return array


def _array(field: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """Return a read-only float64 copy of ``value`` with exactly ``shape``, all finite."""
    return _frozen(field, _float_array(field, value), shape)


def _unpack(field: str, values: Sequence[float], shape: tuple[int, ...], expected: str = "") -> np.ndarray:
    """Check a decoded repeated field's length before reshaping it to ``shape``.

    ``expected`` explains the count, e.g. "N*3*13 = 19500 values for N=500".
    """
    count = math.prod(shape)
    if len(values) != count:
        raise ProtocolError(f"{field}: expected {expected or f'{count} values'}, got {len(values)}")
    return np.asarray(values, dtype=np.float64).reshape(shape)


def _set(instance: object, name: str, value: object) -> None:
    """Store a normalised value on a frozen dataclass from its __post_init__."""
    object.__setattr__(instance, name, value)


def _decoded(cls: type, **fields: object) -> Any:
    """An instance of ``cls`` from decoded fields that the caller has already checked.

    Decoding State, Command (1 kHz), GainSchedule (100 kB at N = 300) and the
    Header skips __post_init__: their checks (lengths, finiteness, ranges)
    are done once on the protobuf fields, where they cost a third of the
    generic path and copy nothing twice. Same checks, same errors.
    """
    instance = object.__new__(cls)
    instance.__dict__.update(fields)  # one dict update: a third of six object.__setattr__ calls
    return instance


def _packed(message_name: str, fields: tuple[tuple[str, Sequence[float], int], ...]) -> list[np.ndarray]:
    """Read-only float64 arrays of decoded repeated fields (name, values, expected length), all finite.

    One array holds them all (one allocation, one finiteness check); each
    field is a view of it.
    """
    for name, values, count in fields:
        if len(values) != count:
            raise ProtocolError(f"{message_name}.{name}: expected {count} values, got {len(values)}")
    flat = np.fromiter(itertools.chain.from_iterable([values for _, values, _ in fields]), np.float64)
    return _finite_views(message_name, fields, flat)


def _vectors(message_name: str, fields: tuple[tuple[str, object, int], ...]) -> list[np.ndarray]:
    """Read-only float64 copies of vector fields (name, value, expected length), all finite.

    As :func:`_packed`, for construction: one copy holds them all, so the
    message never changes with the caller's arrays, and each field is a view
    of it. State and Command are built every 1 ms tick; three separate
    copies and checks cost three times as much.
    """
    parts = []
    for name, value, count in fields:
        try:
            part = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ProtocolError(f"{message_name}.{name}: expected an array of floats, got {type(value).__name__}") from error
        if part.shape != (count,):
            raise ProtocolError(f"{message_name}.{name}: expected shape {(count,)}, got {part.shape}")
        parts.append(part)
    return _finite_views(message_name, fields, np.concatenate(parts) if len(parts) > 1 else parts[0].copy())


def _finite_views(message_name: str, fields: tuple[tuple[str, Any, int], ...], flat: np.ndarray) -> list[np.ndarray]:
    """``flat`` made read-only and split into one view per field, after checking it is all finite
    (the error names the first field with a NaN or inf, and its index)."""
    if not _all_finite(flat):
        start = 0
        for name, _, count in fields:
            _frozen(f"{message_name}.{name}", flat[start:start + count], (count,))  # raises at the first bad field
            start += count
    flat.flags.writeable = False
    if len(fields) == 1:
        return [flat]
    out, start = [], 0
    for _, _, count in fields:
        out.append(flat[start:start + count])
        start += count
    return out


# ------------------------------------------------------------------ messages


@dataclass(frozen=True, kw_only=True)
class Header:
    """Carried by every message.

    The schema version is not stored: ``encode`` always writes
    :data:`SCHEMA_VERSION` and ``decode`` rejects any other.
    """

    robot: str  # robot name, as in the key tloc/<robot>/...
    publisher: str  # publishing node, e.g. "plant"
    sequence: int  # per publisher, +1 per message, so gaps reveal loss
    run_id: int = 0  # the run (launch draws one per run); 0 = no run, for tools only

    def __post_init__(self) -> None:
        validate_name(self.robot, "Header.robot")
        validate_name(self.publisher, "Header.publisher")
        _set(self, "sequence", _uint64("Header.sequence", self.sequence))
        _set(self, "run_id", _uint64("Header.run_id", self.run_id))


class Message(abc.ABC):
    """Base of the tloc messages: protobuf encoding, decoding and schema access."""

    _PB: ClassVar[type[PbMessage]]  # generated protobuf class
    _TYPE: ClassVar[int]  # tloc.v1.MessageType value written into the header
    header: Header

    def __post_init__(self) -> None:
        if not isinstance(self.header, Header):
            raise ProtocolError(f"{type(self).__name__}.header: expected a Header, got {type(self.header).__name__}")
        self._validate()

    def encode(self) -> bytes:
        """Serialize to protobuf bytes; deterministic (map keys sorted)."""
        message = self._PB()
        self._fill(message)
        _fill_header(message.header, self.header, self._TYPE)
        return message.SerializeToString(deterministic=True)

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Self:
        """Parse and validate protobuf bytes; raise :class:`ProtocolError` if they are not one of ours."""
        if not isinstance(data, bytes):
            data = bytes(data)  # protobuf < 6 parses only bytes
        message = cls._PB()
        try:
            message.ParseFromString(data)
        except DecodeError as error:
            raise ProtocolError(
                f"{cls.__name__}: cannot parse {len(data)} bytes as {cls.protobuf_type()} "
                f"(truncated or not protobuf): {error}"
            ) from error
        return cls._from_pb(_header_from_pb(cls, message), message)

    @classmethod
    def parse_ours(cls, data: bytes) -> Any | None:
        """The parsed protobuf message, unvalidated, if ``data`` parses as this type with our schema
        version and message type in its header; else None (decode then says what is wrong).

        For a quick look (a tick) at a message a node may not need: a few µs where ``decode`` costs ten times that.
        """
        message = cls._PB()
        try:
            message.ParseFromString(data)
        except DecodeError:
            return None
        return None if _header_problem(cls, message) else message

    @classmethod
    def protobuf_type(cls) -> str:
        """Full protobuf type name, e.g. "tloc.v1.State" (the MCAP schema name)."""
        return cls._PB.DESCRIPTOR.full_name

    @classmethod
    def file_descriptor_set(cls) -> bytes:
        """Serialized FileDescriptorSet of tloc.proto and its dependencies (the MCAP schema data)."""
        return _file_descriptor_set(cls._PB.DESCRIPTOR.file)

    @abc.abstractmethod
    def _validate(self) -> None:
        """Check and normalise the fields other than the header (called on construction)."""

    @abc.abstractmethod
    def _fill(self, message: Any) -> None:
        """Copy the fields other than the header into the protobuf ``message``."""

    @classmethod
    @abc.abstractmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        """Build the dataclass from a parsed protobuf ``message`` (validating via __init__)."""

    def __eq__(self, other: object) -> bool:
        """Field-wise equality; arrays compare element-wise (the default would fail on them)."""
        if type(other) is not type(self):
            return NotImplemented
        return all(
            _field_equal(getattr(self, field.name), getattr(other, field.name))
            for field in dataclasses.fields(self)  # type: ignore[arg-type]
        )

    __hash__ = None  # type: ignore[assignment]  # equal by value but holds arrays


def _field_equal(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)  # type: ignore[arg-type]
    return a == b


def _fill_header(target: Any, header: Header, message_type: int) -> None:
    target.schema_version = SCHEMA_VERSION
    target.type = message_type
    target.sequence = header.sequence
    target.robot = header.robot
    target.publisher = header.publisher
    target.run_id = header.run_id


def _type_name(message_type: int) -> str:
    try:
        return pb.MessageType.Name(message_type)
    except ValueError:
        return f"unknown MessageType {message_type}"


def _header_problem(cls: type[Message], message: Any) -> str | None:
    """What makes a parsed message's header not one of ``cls``'s (missing, another schema version, another
    message type), or None. Checked before anything else: later errors would mislead."""
    name = cls.__name__
    if not message.HasField("header"):
        return f"{name}.header: missing; the payload is empty, truncated or not a tloc message"
    header = message.header
    if header.schema_version != SCHEMA_VERSION:
        return f"{name}.header.schema_version: expected {SCHEMA_VERSION}, got {header.schema_version}"
    if header.type != cls._TYPE:
        return f"{name}.header.type: expected {_type_name(cls._TYPE)}, got {_type_name(header.type)}"
    return None


def _header_from_pb(cls: type[Message], message: Any) -> Header:
    if (problem := _header_problem(cls, message)) is not None:
        raise ProtocolError(problem)
    header = message.header
    # A decoded uint64 is always a valid sequence and run id; only the names need checking (and are cached).
    return _decoded(Header, robot=validate_name(header.robot, "Header.robot"),
                    publisher=validate_name(header.publisher, "Header.publisher"), sequence=header.sequence,
                    run_id=header.run_id)


@functools.cache
def _file_descriptor_set(file: FileDescriptor) -> bytes:
    """Dependencies first, as protobuf pools need them added in that order."""
    files = FileDescriptorSet()
    seen: set[str] = set()

    def add(descriptor: FileDescriptor) -> None:
        if descriptor.name in seen:
            return
        seen.add(descriptor.name)
        for dependency in descriptor.dependencies:
            add(dependency)
        descriptor.CopyToProto(files.file.add())

    add(file)
    return files.SerializeToString()


@dataclass(frozen=True, kw_only=True, eq=False)
class State(Message):
    """Plant state at one tick.

    x = (q, q_dot, theta, theta_dot): link angles [rad], link rates [rad/s],
    motor angles [rad], motor rates [rad/s]; bat position [m] and velocity
    [m/s] in the world frame.
    """

    _PB: ClassVar = pb.State
    _TYPE: ClassVar = pb.MESSAGE_TYPE_STATE

    header: Header
    tick: int
    sim_time_ns: int
    x: np.ndarray  # (12,)
    bat_position: np.ndarray  # (3,) [m]
    bat_velocity: np.ndarray  # (3,) [m/s]
    impacts: int = 0  # ball-bat impacts in the world so far

    def _validate(self) -> None:
        tick, sim_time_ns = _tick("State.tick", self.tick), _time_ns("State.sim_time_ns", self.sim_time_ns)
        x, p, v = _vectors("State", (("x", self.x, STATE_DIM), ("bat_position", self.bat_position, CARTESIAN_DIM),
                                     ("bat_velocity", self.bat_velocity, CARTESIAN_DIM)))
        # As _set, in one call: a State is built every 1 ms.
        impacts = self.impacts if type(self.impacts) is int and self.impacts >= 0 else _uint64("State.impacts", self.impacts)
        self.__dict__.update(tick=tick, sim_time_ns=sim_time_ns, x=x, bat_position=p, bat_velocity=v, impacts=impacts)

    def _fill(self, message: Any) -> None:
        message.tick = self.tick
        message.sim_time_ns = self.sim_time_ns
        message.x.extend(self.x.tolist())  # tolist: ~2x faster than extending from numpy
        message.bat_position.extend(self.bat_position.tolist())
        message.bat_velocity.extend(self.bat_velocity.tolist())
        message.impacts = self.impacts

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        x, p, v = _packed("State", (("x", message.x, STATE_DIM), ("bat_position", message.bat_position, CARTESIAN_DIM),
                                    ("bat_velocity", message.bat_velocity, CARTESIAN_DIM)))
        return _decoded(cls, header=header, tick=_tick("State.tick", message.tick),
                        sim_time_ns=_time_ns("State.sim_time_ns", message.sim_time_ns),
                        x=x, bat_position=p, bat_velocity=v, impacts=message.impacts)


@dataclass(frozen=True, kw_only=True, eq=False)
class Command(Message):
    """Joint-side torque u [N·m] for one tick, and the gain schedule that produced it (0 = none yet)."""

    _PB: ClassVar = pb.Command
    _TYPE: ClassVar = pb.MESSAGE_TYPE_COMMAND

    header: Header
    tick: int
    torque: np.ndarray  # (3,) [N·m]
    gain_schedule_id: int

    def _validate(self) -> None:
        tick = _tick("Command.tick", self.tick)
        (torque,) = _vectors("Command", (("torque", self.torque, N_JOINTS),))
        # As _set, in one call: a Command is built every 1 ms.
        self.__dict__.update(tick=tick, torque=torque, gain_schedule_id=_uint64("Command.gain_schedule_id", self.gain_schedule_id))

    def _fill(self, message: Any) -> None:
        message.tick = self.tick
        message.torque.extend(self.torque.tolist())
        message.gain_schedule_id = self.gain_schedule_id

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        (torque,) = _packed("Command", (("torque", message.torque, N_JOINTS),))
        return _decoded(cls, header=header, tick=_tick("Command.tick", message.tick), torque=torque,
                        gain_schedule_id=message.gain_schedule_id)


@dataclass(frozen=True, kw_only=True)
class OptimiserTiming:
    """Wall-clock time [ms] the optimiser spent on each part of one gain schedule."""

    forecast_ms: float
    linearise_ms: float
    discretise_ms: float
    dp_ms: float
    total_ms: float

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            _set(self, field.name, _real(f"OptimiserTiming.{field.name}", getattr(self, field.name), low=0.0))


@dataclass(frozen=True, kw_only=True, eq=False)
class GainSchedule(Message):
    """Time-varying feedback gains for N firmware ticks from ``first_tick``.

    ``gains[k]`` (3×13) applies at tick ``first_tick + k`` to the homogeneous
    state (x, 1), giving torque [N·m]; ``forecast[k]`` is the state x* the
    optimiser predicted for that tick (``forecast[N]`` is the end state).

    N = 0 is an acknowledgement: the optimiser ran the update for
    ``first_tick`` and has no new policy (no goal, or its time has come), so
    the firmware keeps what it has. In lockstep the firmware waits for the
    answer to every update, so every update publishes exactly one schedule.
    """

    _PB: ClassVar = pb.GainSchedule
    _TYPE: ClassVar = pb.MESSAGE_TYPE_GAIN_SCHEDULE

    header: Header
    id: int  # >= 1; 0 means "no schedule" in Command
    first_tick: int
    gains: np.ndarray  # (N, 3, 13)
    forecast: np.ndarray  # (N + 1, 12), units as State.x
    goal_id: int  # Goal.id aimed at; 0 = none
    timing: OptimiserTiming
    ends_at_impact: bool = False  # a hit's schedule: dropped by the firmware when the ball is hit

    def _validate(self) -> None:
        _set(self, "id", _uint64("GainSchedule.id", self.id, low=1))
        _set(self, "first_tick", _tick("GainSchedule.first_tick", self.first_tick))
        gains = _float_array("GainSchedule.gains", self.gains)
        if gains.ndim != 3:
            raise ProtocolError(f"GainSchedule.gains: expected shape (N, 3, 13) with N >= 0, got {gains.shape}")
        horizon = _schedule_horizon(self.first_tick, gains.shape[0])
        _set(self, "gains", _frozen("GainSchedule.gains", gains, (horizon, N_JOINTS, GAIN_COLUMNS)))
        _set(self, "forecast", _array("GainSchedule.forecast", self.forecast, (horizon + 1, STATE_DIM)))
        _set(self, "goal_id", _uint64("GainSchedule.goal_id", self.goal_id))
        if not isinstance(self.timing, OptimiserTiming):
            raise ProtocolError(f"GainSchedule.timing: expected OptimiserTiming, got {type(self.timing).__name__}")
        if not isinstance(self.ends_at_impact, bool):
            raise ProtocolError(f"GainSchedule.ends_at_impact: expected a bool, got {type(self.ends_at_impact).__name__}")

    @property
    def horizon(self) -> int:
        """N, the number of ticks the schedule covers."""
        return self.gains.shape[0]

    def encode(self) -> bytes:
        """Message.encode, byte for byte, with the two arrays written from memory.

        Filled through protobuf, the arrays of a 300-tick schedule (15 000
        floats) took 0.3 ms of every update's critical path. A packed
        ``repeated double`` on the wire is its tag, its byte length and the
        little-endian values; serialisers write fields in number order, so
        the fields before the arrays (1-3), the arrays (4, 5) and the rest
        (6, 7 and the header, 15, still last) joined are what protobuf
        would write (a test compares the bytes).
        """
        head = self._PB(id=self.id, first_tick=self.first_tick, horizon=self.horizon).SerializeToString(deterministic=True)
        return head + _packed_doubles(_GAINS_FIELD, self.gains) + _packed_doubles(_FORECAST_FIELD, self.forecast) + super().encode()

    def _fill(self, message: Any) -> None:
        """The fields after the arrays; encode writes those before them and the arrays themselves."""
        message.goal_id = self.goal_id
        for field in dataclasses.fields(self.timing):
            setattr(message.timing, field.name, getattr(self.timing, field.name))
        message.ends_at_impact = self.ends_at_impact

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        schedule_id = _uint64("GainSchedule.id", message.id, low=1)
        n = _schedule_horizon(_tick("GainSchedule.first_tick", message.first_tick), message.horizon)
        gains_shape = (n, N_JOINTS, GAIN_COLUMNS)
        forecast_shape = (n + 1, STATE_DIM)
        # The checks of _validate, done once on the fresh arrays: through __init__ the 100 kB of a
        # 300-tick schedule would be copied and checked a second time, on the firmware's tick CPU.
        gains = _frozen("GainSchedule.gains", _unpack(
            "GainSchedule.gains", message.gains, gains_shape,
            f"N*{N_JOINTS}*{GAIN_COLUMNS} = {math.prod(gains_shape)} values for N={n}"), gains_shape)
        forecast = _frozen("GainSchedule.forecast", _unpack(
            "GainSchedule.forecast", message.forecast, forecast_shape,
            f"(N+1)*{STATE_DIM} = {math.prod(forecast_shape)} values for N={n}"), forecast_shape)
        timing = OptimiserTiming(**{field.name: getattr(message.timing, field.name) for field in dataclasses.fields(OptimiserTiming)})
        return _decoded(cls, header=header, id=schedule_id, first_tick=message.first_tick,
                        gains=gains, forecast=forecast, goal_id=message.goal_id, timing=timing,
                        ends_at_impact=message.ends_at_impact)


def _schedule_horizon(first_tick: int, horizon: int) -> int:
    """N, if the schedule ends within the run (first_tick + N <= MAX_TICK)."""
    return _integer("GainSchedule.horizon", horizon, 0, MAX_TICK - first_tick)


_GAINS_FIELD: Final = pb.GainSchedule.DESCRIPTOR.fields_by_name["gains"].number
_FORECAST_FIELD: Final = pb.GainSchedule.DESCRIPTOR.fields_by_name["forecast"].number


def _packed_doubles(number: int, values: np.ndarray) -> bytes:
    """Field ``number`` as a packed ``repeated double`` on the wire; nothing for no values, as proto3 writes it."""
    if values.size == 0:
        return b""
    data = np.ascontiguousarray(values, dtype="<f8").tobytes()
    return _varint(number << 3 | 2) + _varint(len(data)) + data  # wire type 2: length-delimited


def _varint(value: int) -> bytes:
    """Protobuf's base-128 varint of a non-negative integer: 7 bits per byte, low first, high bit = more."""
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


@dataclass(frozen=True, kw_only=True, eq=False)
class Goal(Message):
    """Batting goal: bat at ``position`` [m] with ``velocity`` [m/s] at sim time ``hit_time_ns``.

    The weights (all >= 0) scale the optimiser's cost terms: q_p the squared
    position error [m²], q_v the squared velocity error [(m/s)²], q_vib the
    joint vibration, r_tau the squared torque. ``revision`` counts the
    refinements of this id (a tracker's newer predictions of the same hit):
    a higher one replaces a lower one.
    """

    _PB: ClassVar = pb.Goal
    _TYPE: ClassVar = pb.MESSAGE_TYPE_GOAL

    header: Header
    id: int  # >= 1; 0 means "no goal" in GainSchedule
    position: np.ndarray  # (3,) [m], world frame
    velocity: np.ndarray  # (3,) [m/s], world frame
    hit_time_ns: int  # T, absolute sim time [ns]
    q_p: float
    q_v: float
    q_vib: float
    r_tau: float
    revision: int = 0  # >= 0; 0 is the first
    ends_at_impact: bool = False  # a hit: the goal is over when the ball is hit

    def _validate(self) -> None:
        _set(self, "id", _uint64("Goal.id", self.id, low=1))
        if not isinstance(self.ends_at_impact, bool):
            raise ProtocolError(f"Goal.ends_at_impact: expected a bool, got {type(self.ends_at_impact).__name__}")
        _set(self, "revision", _integer("Goal.revision", self.revision, 0, UINT32_MAX))
        _set(self, "position", _array("Goal.position", self.position, (CARTESIAN_DIM,)))
        _set(self, "velocity", _array("Goal.velocity", self.velocity, (CARTESIAN_DIM,)))
        _set(self, "hit_time_ns", _time_ns("Goal.hit_time_ns", self.hit_time_ns))
        for name in ("q_p", "q_v", "q_vib", "r_tau"):
            _set(self, name, _real(f"Goal.{name}", getattr(self, name), low=0.0))

    def _fill(self, message: Any) -> None:
        message.id = self.id
        message.position.extend(self.position.tolist())
        message.velocity.extend(self.velocity.tolist())
        message.hit_time_ns = self.hit_time_ns
        message.q_p = self.q_p
        message.q_v = self.q_v
        message.q_vib = self.q_vib
        message.r_tau = self.r_tau
        message.revision = self.revision
        message.ends_at_impact = self.ends_at_impact

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        return cls(
            header=header,
            id=message.id,
            revision=message.revision,
            position=_unpack("Goal.position", message.position, (CARTESIAN_DIM,)),
            velocity=_unpack("Goal.velocity", message.velocity, (CARTESIAN_DIM,)),
            hit_time_ns=message.hit_time_ns,
            q_p=message.q_p,
            q_v=message.q_v,
            q_vib=message.q_vib,
            r_tau=message.r_tau,
            ends_at_impact=message.ends_at_impact,
        )


@dataclass(frozen=True, kw_only=True, eq=False)
class Disturbance(Message):
    """External torque [N·m] per joint, acting over sim time [start_ns, end_ns); end_ns None = open."""

    _PB: ClassVar = pb.Disturbance
    _TYPE: ClassVar = pb.MESSAGE_TYPE_DISTURBANCE

    header: Header
    torque: np.ndarray  # (3,) [N·m]
    start_ns: int
    end_ns: int | None = None

    def _validate(self) -> None:
        _set(self, "torque", _array("Disturbance.torque", self.torque, (N_JOINTS,)))
        _set(self, "start_ns", _time_ns("Disturbance.start_ns", self.start_ns))
        if self.end_ns is not None:
            end_ns = _time_ns("Disturbance.end_ns", self.end_ns)
            if end_ns <= self.start_ns:
                raise ProtocolError(
                    f"Disturbance.end_ns: expected > start_ns = {self.start_ns} or None (open), got {end_ns}"
                )
            _set(self, "end_ns", end_ns)

    def is_active(self, sim_time_ns: int) -> bool:
        """Whether the torque acts at ``sim_time_ns`` [ns]: start inclusive, end exclusive."""
        return self.start_ns <= sim_time_ns and (self.end_ns is None or sim_time_ns < self.end_ns)

    def _fill(self, message: Any) -> None:
        message.torque.extend(self.torque.tolist())
        message.start_ns = self.start_ns
        if self.end_ns is not None:
            message.end_ns = self.end_ns

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        return cls(
            header=header,
            torque=_unpack("Disturbance.torque", message.torque, (N_JOINTS,)),
            start_ns=message.start_ns,
            end_ns=message.end_ns if message.HasField("end_ns") else None,
        )


@dataclass(frozen=True, kw_only=True, eq=False)
class Clock(Message):
    """Simulation clock: firmware tick and sim time [ns]."""

    _PB: ClassVar = pb.Clock
    _TYPE: ClassVar = pb.MESSAGE_TYPE_CLOCK

    header: Header
    tick: int
    sim_time_ns: int

    def _validate(self) -> None:
        _set(self, "tick", _tick("Clock.tick", self.tick))
        _set(self, "sim_time_ns", _time_ns("Clock.sim_time_ns", self.sim_time_ns))

    def _fill(self, message: Any) -> None:
        message.tick = self.tick
        message.sim_time_ns = self.sim_time_ns

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        return cls(header=header, tick=message.tick, sim_time_ns=message.sim_time_ns)


@dataclass(frozen=True, kw_only=True, eq=False)
class Status(Message):
    """Health report of one node: lifecycle state, counters, last error ("" = none), sim time [ns]."""

    _PB: ClassVar = pb.Status
    _TYPE: ClassVar = pb.MESSAGE_TYPE_STATUS

    header: Header
    node: str
    state: NodeState
    sim_time_ns: int
    counters: Mapping[str, int] = dataclasses.field(default_factory=dict)
    last_error: str = ""

    def _validate(self) -> None:
        validate_name(self.node, "Status.node")
        _set(self, "state", _node_state(self.state))
        _set(self, "sim_time_ns", _time_ns("Status.sim_time_ns", self.sim_time_ns))
        _set(self, "counters", _counters(self.counters))
        if not isinstance(self.last_error, str):
            raise ProtocolError(f"Status.last_error: expected a str, got {type(self.last_error).__name__}")

    def _fill(self, message: Any) -> None:
        message.node = self.node
        message.state = self.state
        message.sim_time_ns = self.sim_time_ns
        message.counters.update(self.counters)
        message.last_error = self.last_error

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        return cls(
            header=header,
            node=message.node,
            state=message.state,
            sim_time_ns=message.sim_time_ns,
            counters=dict(message.counters),
            last_error=message.last_error,
        )


def _node_state(value: object) -> NodeState:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"Status.state: expected a NodeState, got {type(value).__name__} {value!r}")
    try:
        return NodeState(value)
    except ValueError:
        names = ", ".join(state.name for state in NodeState)
        raise ProtocolError(f"Status.state: expected one of {names}, got {value}") from None


def _counters(value: object) -> dict[str, int]:
    """A copy with non-empty str keys and uint64 values.

    A plain dict rather than a read-only proxy so that dataclasses.asdict and
    copy.deepcopy keep working on Status; treat it as read-only.
    """
    if not isinstance(value, Mapping):
        raise ProtocolError(f"Status.counters: expected a mapping str -> int, got {type(value).__name__}")
    for key in value:
        if not isinstance(key, str) or not key:
            raise ProtocolError(f"Status.counters: expected non-empty str keys, got {key!r}")
    return {key: _uint64(f"Status.counters[{key!r}]", count) for key, count in value.items()}


# ------------------------------------------------------------------ the ball game


BALL_STATE_DIM: Final = 6  # (b, b_dot): ball centre [m] and velocity [m/s]


def _optional(message_name: str, name: str, value: object, count: int, present: bool, why: str) -> np.ndarray | None:
    """A read-only (count,) vector when ``present``, else None; ``why`` says when it must be there."""
    if not present:
        if value is not None:
            raise ProtocolError(f"{message_name}.{name}: expected None {why}, got {type(value).__name__}")
        return None
    if value is None:
        raise ProtocolError(f"{message_name}.{name}: expected {count} values {why}, got None")
    return _array(f"{message_name}.{name}", value, (count,))


def _optional_pb(message_name: str, name: str, values: Sequence[float], count: int, present: bool,
                 why: str) -> np.ndarray | None:
    """A decoded optional vector: ``count`` values when ``present``, none otherwise."""
    expected = count if present else 0
    if len(values) != expected:
        raise ProtocolError(f"{message_name}.{name}: expected {expected} values {why}, got {len(values)}")
    return np.asarray(values, dtype=np.float64) if present else None


def _fill_optional(target: Any, value: np.ndarray | None) -> None:
    if value is not None:
        target.extend(value.reshape(-1).tolist())


@dataclass(frozen=True, kw_only=True, eq=False)
class Throw(Message):
    """A ball released by the thrower at ``release_time_ns`` from ``release_position`` [m] with
    ``release_velocity`` [m/s], to be played back to ``target`` [m] (world frame)."""

    _PB: ClassVar = pb.Throw
    _TYPE: ClassVar = pb.MESSAGE_TYPE_THROW

    header: Header
    ball_id: int  # >= 1, a new one per throw
    release_time_ns: int
    release_position: np.ndarray  # (3,) [m]
    release_velocity: np.ndarray  # (3,) [m/s]
    target: np.ndarray  # (3,) [m]

    def _validate(self) -> None:
        _set(self, "ball_id", _uint64("Throw.ball_id", self.ball_id, low=1))
        _set(self, "release_time_ns", _time_ns("Throw.release_time_ns", self.release_time_ns))
        for name in ("release_position", "release_velocity", "target"):
            _set(self, name, _array(f"Throw.{name}", getattr(self, name), (CARTESIAN_DIM,)))

    def _fill(self, message: Any) -> None:
        message.ball_id = self.ball_id
        message.release_time_ns = self.release_time_ns
        message.release_position.extend(self.release_position.tolist())
        message.release_velocity.extend(self.release_velocity.tolist())
        message.target.extend(self.target.tolist())

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        return cls(header=header, ball_id=message.ball_id, release_time_ns=message.release_time_ns,
                   **{name: _unpack(f"Throw.{name}", getattr(message, name), (CARTESIAN_DIM,))
                      for name in ("release_position", "release_velocity", "target")})


@dataclass(frozen=True, kw_only=True, eq=False)
class BallObservation(Message):
    """One camera frame at an update tick: the measured ball centre [m], or None (a miss, or no ball:
    ``ball_id`` 0, a frame that only keeps the lockstep order)."""

    _PB: ClassVar = pb.BallObservation
    _TYPE: ClassVar = pb.MESSAGE_TYPE_BALL_OBSERVATION

    header: Header
    tick: int
    sim_time_ns: int
    ball_id: int  # 0 = no ball in flight
    position: np.ndarray | None = None  # (3,) [m] when the frame saw the ball
    impacts: int = 0  # ball-bat impacts in the world so far

    def _validate(self) -> None:
        _set(self, "tick", _tick("BallObservation.tick", self.tick))
        _set(self, "sim_time_ns", _time_ns("BallObservation.sim_time_ns", self.sim_time_ns))
        _set(self, "ball_id", _uint64("BallObservation.ball_id", self.ball_id))
        if self.ball_id == 0 and self.position is not None:
            raise ProtocolError("BallObservation.position: expected None without a ball (ball_id 0)")
        _set(self, "position", None if self.position is None else
             _array("BallObservation.position", self.position, (CARTESIAN_DIM,)))
        _set(self, "impacts", _uint64("BallObservation.impacts", self.impacts))

    @property
    def seen(self) -> bool:
        return self.position is not None

    def _fill(self, message: Any) -> None:
        message.tick = self.tick
        message.sim_time_ns = self.sim_time_ns
        message.ball_id = self.ball_id
        message.seen = self.seen
        _fill_optional(message.position, self.position)
        message.impacts = self.impacts

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        position = _optional_pb("BallObservation", "position", message.position, CARTESIAN_DIM, message.seen,
                                "when seen" if message.seen else "when not seen")
        return cls(header=header, tick=message.tick, sim_time_ns=message.sim_time_ns, ball_id=message.ball_id,
                   position=position, impacts=message.impacts)


@dataclass(frozen=True, kw_only=True, eq=False)
class BallEstimate(Message):
    """The tracker's answer to the camera frame of ``tick``: the ball estimate (b [m], ḃ [m/s]) and its
    6×6 covariance when tracked; the predicted intercept (T, bat p [m], v [m/s], m_eff [kg]) when
    playable; ``reason`` why no goal revision was sent ("" when one was: ``goal_id`` and ``rest_goal_id``
    at ``revision``); ``impacts``, the frame's impact count, passed on so that the optimiser learns of a
    hit in the same handshake."""

    _PB: ClassVar = pb.BallEstimate
    _TYPE: ClassVar = pb.MESSAGE_TYPE_BALL_ESTIMATE

    header: Header
    tick: int
    ball_id: int
    state: np.ndarray | None = None  # (6,)
    covariance: np.ndarray | None = None  # (6, 6)
    playable: bool = False
    hit_time_ns: int = 0
    hit_position: np.ndarray | None = None  # (3,) [m]
    hit_velocity: np.ndarray | None = None  # (3,) [m/s]
    effective_mass: float = 0.0  # [kg]
    reason: str = ""
    goal_id: int = 0
    revision: int = 0
    rest_goal_id: int = 0
    impacts: int = 0

    def _validate(self) -> None:
        name = "BallEstimate"
        _set(self, "tick", _tick(f"{name}.tick", self.tick))
        _set(self, "ball_id", _uint64(f"{name}.ball_id", self.ball_id))
        tracked = self.state is not None
        _set(self, "state", _optional(name, "state", self.state, BALL_STATE_DIM, tracked, "with a track"))
        covariance = None if self.covariance is None else _float_array(f"{name}.covariance", self.covariance)
        if tracked and covariance is None:
            raise ProtocolError(f"{name}.covariance: expected a (6, 6) covariance with a state, got None")
        if not tracked and covariance is not None:
            raise ProtocolError(f"{name}.covariance: expected None without a state")
        _set(self, "covariance", None if covariance is None else
             _frozen(f"{name}.covariance", covariance, (BALL_STATE_DIM, BALL_STATE_DIM)))
        if not isinstance(self.playable, bool):
            raise ProtocolError(f"{name}.playable: expected a bool, got {type(self.playable).__name__}")
        why = "when playable" if self.playable else "unless playable"
        _set(self, "hit_time_ns", _time_ns(f"{name}.hit_time_ns", self.hit_time_ns))
        _set(self, "hit_position", _optional(name, "hit_position", self.hit_position, CARTESIAN_DIM, self.playable, why))
        _set(self, "hit_velocity", _optional(name, "hit_velocity", self.hit_velocity, CARTESIAN_DIM, self.playable, why))
        _set(self, "effective_mass", _real(f"{name}.effective_mass", self.effective_mass, low=0.0))
        if not isinstance(self.reason, str):
            raise ProtocolError(f"{name}.reason: expected a str, got {type(self.reason).__name__}")
        _set(self, "goal_id", _uint64(f"{name}.goal_id", self.goal_id))
        _set(self, "revision", _integer(f"{name}.revision", self.revision, 0, UINT32_MAX))
        _set(self, "rest_goal_id", _uint64(f"{name}.rest_goal_id", self.rest_goal_id))
        _set(self, "impacts", _uint64(f"{name}.impacts", self.impacts))

    @property
    def goals(self) -> tuple[int, ...]:
        """The ids of the goals sent for this frame (at ``revision``)."""
        return tuple(i for i in (self.goal_id, self.rest_goal_id) if i)

    def _fill(self, message: Any) -> None:
        message.tick = self.tick
        message.ball_id = self.ball_id
        _fill_optional(message.state, self.state)
        _fill_optional(message.covariance, self.covariance)
        message.playable = self.playable
        message.hit_time_ns = self.hit_time_ns
        _fill_optional(message.hit_position, self.hit_position)
        _fill_optional(message.hit_velocity, self.hit_velocity)
        message.effective_mass = self.effective_mass
        message.reason = self.reason
        message.goal_id = self.goal_id
        message.revision = self.revision
        message.rest_goal_id = self.rest_goal_id
        message.impacts = self.impacts

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        name, tracked, playable = "BallEstimate", len(message.state) > 0, message.playable
        state = _optional_pb(name, "state", message.state, BALL_STATE_DIM, tracked, "with a track")
        covariance = _optional_pb(name, "covariance", message.covariance, BALL_STATE_DIM**2, tracked,
                                  "with a state" if tracked else "without a state")
        why = "when playable" if playable else "unless playable"
        return cls(header=header, tick=message.tick, ball_id=message.ball_id, state=state,
                   covariance=None if covariance is None else covariance.reshape(6, 6),
                   playable=playable, hit_time_ns=message.hit_time_ns,
                   hit_position=_optional_pb(name, "hit_position", message.hit_position, CARTESIAN_DIM, playable, why),
                   hit_velocity=_optional_pb(name, "hit_velocity", message.hit_velocity, CARTESIAN_DIM, playable, why),
                   effective_mass=message.effective_mass, reason=message.reason, goal_id=message.goal_id,
                   revision=message.revision, rest_goal_id=message.rest_goal_id, impacts=message.impacts)


_IMPACT_VECTORS: Final = ("normal", "ball_position", "ball_velocity_before", "ball_velocity_after", "bat_position",
                          "bat_velocity_before", "bat_velocity_after")


@dataclass(frozen=True, kw_only=True, eq=False)
class Impact(Message):
    """A ball–bat impact at ``contact_time_ns``: normal n (bat point to ball centre), impulse j on the ball
    along n [N s], 1/m_eff [1/kg] (0 when n is along the rod: m_eff infinite), ball and bat position [m]
    and velocity before and after [m/s]."""

    _PB: ClassVar = pb.Impact
    _TYPE: ClassVar = pb.MESSAGE_TYPE_IMPACT

    header: Header
    ball_id: int
    contact_time_ns: int
    normal: np.ndarray
    impulse: float  # [N s]
    inverse_effective_mass: float  # [1/kg]
    ball_position: np.ndarray
    ball_velocity_before: np.ndarray
    ball_velocity_after: np.ndarray
    bat_position: np.ndarray
    bat_velocity_before: np.ndarray
    bat_velocity_after: np.ndarray

    def _validate(self) -> None:
        _set(self, "ball_id", _uint64("Impact.ball_id", self.ball_id, low=1))
        _set(self, "contact_time_ns", _time_ns("Impact.contact_time_ns", self.contact_time_ns))
        for name in _IMPACT_VECTORS:
            _set(self, name, _array(f"Impact.{name}", getattr(self, name), (CARTESIAN_DIM,)))
        _set(self, "impulse", _real("Impact.impulse", self.impulse, low=0.0))
        _set(self, "inverse_effective_mass", _real("Impact.inverse_effective_mass", self.inverse_effective_mass, low=0.0))

    @property
    def effective_mass_kg(self) -> float:
        return math.inf if self.inverse_effective_mass == 0.0 else 1.0 / self.inverse_effective_mass

    def _fill(self, message: Any) -> None:
        message.ball_id = self.ball_id
        message.contact_time_ns = self.contact_time_ns
        message.impulse = self.impulse
        message.inverse_effective_mass = self.inverse_effective_mass
        for name in _IMPACT_VECTORS:
            getattr(message, name).extend(getattr(self, name).tolist())

    @classmethod
    def _from_pb(cls, header: Header, message: Any) -> Self:
        return cls(header=header, ball_id=message.ball_id, contact_time_ns=message.contact_time_ns,
                   impulse=message.impulse, inverse_effective_mass=message.inverse_effective_mass,
                   **{name: _unpack(f"Impact.{name}", getattr(message, name), (CARTESIAN_DIM,))
                      for name in _IMPACT_VECTORS})


MESSAGE_TYPES: Final[tuple[type[Message], ...]] = (State, Command, GainSchedule, Goal, Disturbance, Clock, Status,
                                                    Throw, BallObservation, BallEstimate, Impact)
"""Every message class, in tloc.v1.MessageType order."""
