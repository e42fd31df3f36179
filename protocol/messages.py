"""Validated, immutable Python views of the tloc wire messages.

One frozen dataclass per message of ``tloc.proto``, in the style of
mcap-python's ``records.py``: ``encode() -> bytes`` and
``classmethod decode(data) -> Self``. Vectors are read-only float64 numpy
arrays, ticks and times are Python ints (times in integer ns, never floats).

Each dataclass field declares its *kind* beside its type hint
(``tick: int = wire(TICK)``): what it holds, its shape or range and its
unit. One generic engine (:class:`_Layout`), driven by these kinds and the
protobuf descriptor, validates on construction, fills the protobuf message
and reads it back; a message adds only its cross-field rules (``_shapes``:
which optional or N-long arrays the other fields call for; ``_rules``:
constraints between fields). At import every field of the .proto (but the
header) must have a kind that fits its wire type, and every kind a field,
so a field added to the .proto without one fails loudly.

Construction validates (types, shapes, finiteness, ranges) and ``decode``
applies the same checks to the parsed fields, so every instance in the
system is well formed. Every failure raises :class:`ProtocolError` naming
the field, what was expected and what came.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import functools
import itertools
import math
import operator
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Final, Self

import numpy as np
from google.protobuf.descriptor import Descriptor, FieldDescriptor, FileDescriptor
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
BALL_STATE_DIM: Final = 6  # (b, b_dot): ball centre [m] and velocity [m/s]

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


def header_tail(run_id: int) -> bytes:
    """The last bytes of every canonical payload of run ``run_id`` (b"" for 0, no run).

    The header is a message's last field and the run id its header's last (fixed64),
    so ``payload.endswith(header_tail(run))`` tells a run's messages from every other
    run's without parsing: a test of a few ns, where parsing takes µs.
    """
    run_id = _integer("run_id", run_id, 0, UINT64_MAX)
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


def _decoded(cls: type, **fields: object) -> Any:
    """An instance of ``cls`` from fields that the caller has already checked.

    Decoding skips __post_init__: the checks (lengths, finiteness, ranges) are
    done once on the protobuf fields, where they copy nothing twice. Same
    checks, same errors.
    """
    instance = object.__new__(cls)
    instance.__dict__.update(fields)  # one dict update: a third of six object.__setattr__ calls
    return instance


def _is_repeated(field: FieldDescriptor) -> bool:
    """``FieldDescriptor.is_repeated``; protobuf < 6 only has ``label`` (protobuf 7 dropped it)."""
    return field.is_repeated if hasattr(field, "is_repeated") else field.label == field.LABEL_REPEATED


# --------------------------------------------------------------- field kinds


class Kind(abc.ABC):
    """What one protobuf field holds in its dataclass: how it is checked, written and read back.

    ``where`` is "<Message>.<field>", the start of every error message.
    """

    @abc.abstractmethod
    def problem(self, field: FieldDescriptor) -> str | None:
        """Why this kind cannot describe the wire ``field`` (type, repetition, presence, range), or None."""

    @abc.abstractmethod
    def check(self, where: str, value: object) -> Any:
        """The normalised ``value`` of a constructor argument; raise ProtocolError if it is not one."""

    def read(self, where: str, message: Any, name: str) -> Any:
        """The field ``name`` of a parsed protobuf ``message``, checked as on construction."""
        return self.check(where, getattr(message, name))

    def write(self, message: Any, name: str, value: Any) -> None:
        """Set the field ``name`` of the protobuf ``message`` to ``value``."""
        setattr(message, name, value)


def _scalar_problem(field: FieldDescriptor, types: tuple[int, ...], presence: bool = False) -> str | None:
    if field.type not in types or _is_repeated(field):
        got = f"{'repeated ' if _is_repeated(field) else ''}{_TYPE_NAMES[field.type]}"
        return f"a singular {' or '.join(_TYPE_NAMES[t] for t in types)}, got {got}"
    if field.has_presence != presence:
        return "a field with presence (proto3 `optional`)" if presence else "a field without presence"
    return None


_TYPE_NAMES: Final = {getattr(FieldDescriptor, name): name.removeprefix("TYPE_").lower()
                      for name in dir(FieldDescriptor) if name.startswith("TYPE_")}

_INTEGER_TYPES: Final = {
    FieldDescriptor.TYPE_UINT32: (0, UINT32_MAX),
    FieldDescriptor.TYPE_UINT64: (0, UINT64_MAX),
    FieldDescriptor.TYPE_FIXED64: (0, UINT64_MAX),
    FieldDescriptor.TYPE_INT64: (-(2**63), INT64_MAX),
}


@dataclass(frozen=True)
class Integer(Kind):
    """An int in [low, high] (bools and floats are rejected, not truncated); ``optional``: None when absent."""

    low: int
    high: int
    unit: str = ""  # in the type error, e.g. " number of ns"
    optional: bool = False

    def problem(self, field: FieldDescriptor) -> str | None:
        if (problem := _scalar_problem(field, tuple(_INTEGER_TYPES), self.optional)) is not None:
            return problem
        low, high = _INTEGER_TYPES[field.type]
        return None if low <= self.low and self.high <= high else f"a range within [{low}, {high}]"

    def check(self, where: str, value: object) -> int | None:
        if type(value) is int and self.low <= value <= self.high:
            return value
        if value is None and self.optional:
            return None
        return _integer(where, value, self.low, self.high, self.unit)

    def read(self, where: str, message: Any, name: str) -> int | None:
        if self.optional and not message.HasField(name):
            return None
        value = getattr(message, name)
        return value if self.low <= value <= self.high else _integer(where, value, self.low, self.high)

    def write(self, message: Any, name: str, value: Any) -> None:
        if value is not None:
            setattr(message, name, value)


TICK: Final = Integer(0, MAX_TICK)
"""A tick of the run [1 ms firmware periods]: 0 <= tick <= MAX_TICK."""
TIME_NS: Final = Integer(0, MAX_RUN_NS, unit=" number of ns")
"""Sim time [ns] from the start of the simulation: 0 <= t <= MAX_RUN_NS."""
COUNT: Final = Integer(0, UINT64_MAX)
"""A uint64: a count, a sequence number, or an id where 0 means "none"."""
ID: Final = Integer(1, UINT64_MAX)
"""A uint64 id, >= 1."""
REVISION: Final = Integer(0, UINT32_MAX)
"""A uint32 revision, 0 the first."""


@dataclass(frozen=True)
class Real(Kind):
    """A finite float >= low (a double on the wire)."""

    low: float = -math.inf

    def problem(self, field: FieldDescriptor) -> str | None:
        return _scalar_problem(field, (FieldDescriptor.TYPE_DOUBLE,))

    def check(self, where: str, value: object) -> float:
        return _real(where, value, self.low)


@dataclass(frozen=True)
class Flag(Kind):
    """A bool (ints are rejected)."""

    def problem(self, field: FieldDescriptor) -> str | None:
        return _scalar_problem(field, (FieldDescriptor.TYPE_BOOL,))

    def check(self, where: str, value: object) -> bool:
        if not isinstance(value, bool):
            raise ProtocolError(f"{where}: expected a bool, got {type(value).__name__}")
        return value


@dataclass(frozen=True)
class Text(Kind):
    """Any str."""

    def problem(self, field: FieldDescriptor) -> str | None:
        return _scalar_problem(field, (FieldDescriptor.TYPE_STRING,))

    def check(self, where: str, value: object) -> str:
        if not isinstance(value, str):
            raise ProtocolError(f"{where}: expected a str, got {type(value).__name__}")
        return value


@dataclass(frozen=True)
class Name(Text):
    """A str that can be one chunk of a key expression (:func:`validate_name`)."""

    def check(self, where: str, value: object) -> str:
        return validate_name(value, where)


@dataclass(frozen=True)
class Choice(Kind):
    """A member of ``enum`` (an IntEnum mirroring the proto enum ``proto``, whose 0 is "unset", not a member)."""

    enum: type[enum.IntEnum]
    proto: str  # full name of the proto enum

    def problem(self, field: FieldDescriptor) -> str | None:
        return _scalar_problem(field, (FieldDescriptor.TYPE_ENUM,)) or (
            None if field.enum_type.full_name == self.proto else f"the enum {self.proto}")

    def check(self, where: str, value: object) -> enum.IntEnum:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProtocolError(f"{where}: expected a {self.enum.__name__}, got {type(value).__name__} {value!r}")
        try:
            return self.enum(value)
        except ValueError:
            names = ", ".join(member.name for member in self.enum)
            raise ProtocolError(f"{where}: expected one of {names}, got {value}") from None


@dataclass(frozen=True)
class Counts(Kind):
    """A map of non-empty str keys to uint64 counts (``map<string, uint64>``).

    Held as a plain dict copy rather than a read-only proxy so that
    dataclasses.asdict and copy.deepcopy keep working; treat it as read-only.
    """

    def problem(self, field: FieldDescriptor) -> str | None:
        entry = field.message_type
        if entry is None or not entry.GetOptions().map_entry:
            return "a map<string, uint64>"
        key, value = entry.fields_by_name["key"], entry.fields_by_name["value"]
        ok = key.type == FieldDescriptor.TYPE_STRING and value.type == FieldDescriptor.TYPE_UINT64
        return None if ok else "a map<string, uint64>"

    def check(self, where: str, value: object) -> dict[str, int]:
        if not isinstance(value, Mapping):
            raise ProtocolError(f"{where}: expected a mapping str -> int, got {type(value).__name__}")
        for key in value:
            if not isinstance(key, str) or not key:
                raise ProtocolError(f"{where}: expected non-empty str keys, got {key!r}")
        return {key: _integer(f"{where}[{key!r}]", count, 0, UINT64_MAX) for key, count in value.items()}

    def read(self, where: str, message: Any, name: str) -> dict[str, int]:
        return self.check(where, dict(getattr(message, name)))

    def write(self, message: Any, name: str, value: Any) -> None:
        getattr(message, name).update(value)


@dataclass(frozen=True)
class Part(Kind):
    """A nested message (not the header): an instance of ``cls``, a dataclass with a layout of its own."""

    cls: type

    def problem(self, field: FieldDescriptor) -> str | None:
        if field.message_type is None or _is_repeated(field):
            return f"a singular {self.cls._PB.DESCRIPTOR.full_name}"
        return None if field.message_type.full_name == self.cls._PB.DESCRIPTOR.full_name else \
            f"a {self.cls._PB.DESCRIPTOR.full_name}"

    def check(self, where: str, value: object) -> object:
        if not isinstance(value, self.cls):
            raise ProtocolError(f"{where}: expected {self.cls.__name__}, got {type(value).__name__}")
        return value

    def read(self, where: str, message: Any, name: str) -> object:
        return _decoded(self.cls, **self.cls._LAYOUT.read(getattr(message, name)))

    def write(self, message: Any, name: str, value: Any) -> None:
        self.cls._LAYOUT.fill(getattr(message, name), value)


@dataclass(frozen=True)
class Floats(Kind):
    """A read-only float64 array, all finite; a packed ``repeated double`` on the wire, row-major.

    ``shape`` holds ints, or names of sizes that other fields give (e.g.
    ``("N", 3, 13)``, ``("N+1", 12)``); ``optional``: None when absent (no
    values on the wire). Such arrays are *variable*: the message's
    ``_shapes`` says which shape (or None) its other fields call for.
    """

    shape: tuple[int | str, ...]
    optional: bool = False

    @property
    def variable(self) -> bool:
        return self.optional or not all(isinstance(size, int) for size in self.shape)

    def problem(self, field: FieldDescriptor) -> str | None:
        ok = field.type == FieldDescriptor.TYPE_DOUBLE and _is_repeated(field)
        return None if ok else "a repeated double"

    def check(self, where: str, value: object) -> np.ndarray:
        """A float64 copy of ``value``, of any shape: the layout checks it against the shape it expects."""
        return _float_array(where, value)

    def count_text(self, shape: tuple[int, ...]) -> str:
        """How many values ``shape`` takes on the wire, e.g. "N*3*13 = 78 values" (names from the spec)."""
        count = math.prod(shape)
        if all(isinstance(size, int) for size in self.shape):
            return f"{count} values"
        formula = "*".join(f"({size})" if isinstance(size, str) and "+" in size else str(size) for size in self.shape)
        return f"{formula} = {count} values"

    def write(self, message: Any, name: str, value: Any) -> None:
        if value is not None:
            getattr(message, name).extend(value.reshape(-1).tolist())  # tolist: ~2x faster than from numpy


def wire(kind: Kind, **field_options: Any) -> Any:
    """A dataclass field with its wire kind (``dataclasses.field`` options such as ``default`` pass on)."""
    return dataclasses.field(metadata={"kind": kind}, **field_options)


Expected = tuple[tuple[int, ...] | None, str]
"""A variable array's shape (None: absent) and why, e.g. ``((3,), "when playable")``, ``((4, 3, 13), "for N=4")``."""


# -------------------------------------------------------------------- engine


class _Layout:
    """The kinds of one message's fields, checked against its protobuf descriptor, and the generic
    code that validates, fills and reads them.

    Derived fields are on the wire but not constructor arguments: the class
    has a property of the same name that ``fill`` writes (``seen``,
    ``horizon``), and decoding reads them only for ``_shapes``.
    """

    def __init__(self, cls: type, descriptor: Descriptor, derived: Mapping[str, Kind]) -> None:
        self.owner = cls.__name__
        self.kinds = {f.name: f.metadata.get("kind") for f in dataclasses.fields(cls) if f.name != "header"}
        self.derived = dict(derived)
        if problems := _layout_problems(cls, descriptor, self.kinds, self.derived):
            raise TypeError(f"{self.owner} does not match {descriptor.full_name}: " + "; ".join(problems))
        every = self.kinds | self.derived
        by_number = sorted(every, key=lambda name: descriptor.fields_by_name[name].number)
        self.numbers = {name: descriptor.fields_by_name[name].number for name in by_number}
        self.written = tuple((name, every[name]) for name in by_number)
        self.fixed = tuple((name, kind.shape, math.prod(kind.shape)) for name, kind in self.kinds.items()
                           if isinstance(kind, Floats) and not kind.variable)
        self.fixed_names = tuple(name for name, *_ in self.fixed)
        self.fixed_counts = [count for *_, count in self.fixed]
        self._get_fixed = operator.attrgetter(*self.fixed_names) if len(self.fixed) > 1 else \
            lambda message: tuple(getattr(message, name) for name in self.fixed_names)
        ends = list(itertools.accumulate(self.fixed_counts))
        self.fixed_slices = tuple((end - count, end, shape if len(shape) > 1 else None)
                                  for (_, shape, count), end in zip(self.fixed, ends, strict=True))
        self.variable = tuple((name, kind) for name, kind in self.kinds.items() if isinstance(kind, Floats) and kind.variable)
        floats = {name for name, *_ in self.fixed} | {name for name, _ in self.variable}
        self.others = tuple((name, f"{self.owner}.{name}", kind) for name, kind in self.kinds.items() if name not in floats)
        self.read_others = tuple((name, f"{self.owner}.{name}", kind) for name, kind in (self.kinds | self.derived).items()
                                 if name not in floats)
        self.shapes: Callable[[dict[str, Any], bool], Mapping[str, Expected]] = getattr(cls, "_shapes", _no_shapes)
        self.rules: Callable[[dict[str, Any]], None] = getattr(cls, "_rules", _no_rules)

    def checked(self, instance: object) -> dict[str, Any]:
        """The normalised fields (but the header) of a dataclass being constructed."""
        values = {name: kind.check(where, getattr(instance, name)) for name, where, kind in self.others}
        if self.fixed:
            values.update(zip(self.fixed_names, self._vectors(instance), strict=True))
        if self.variable:
            for name, kind in self.variable:
                value = getattr(instance, name)
                values[name] = None if value is None else kind.check(f"{self.owner}.{name}", value)
            expected = self.shapes(values, False)
            for name, _ in self.variable:
                values[name] = self._built(name, values[name], *expected[name], type(getattr(instance, name)).__name__)
        self.rules(values)
        return values

    def _vectors(self, instance: object) -> list[np.ndarray]:
        """The fixed-shape arrays, copied into one buffer (one allocation, one finiteness check): State and
        Command are built every 1 ms tick, where three separate copies and checks cost three times as much."""
        parts = []
        for name, shape, _ in self.fixed:
            value = getattr(instance, name)
            try:
                part = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError) as error:
                raise ProtocolError(f"{self.owner}.{name}: expected an array of floats, got {type(value).__name__}") from error
            if part.shape != shape:
                raise ProtocolError(f"{self.owner}.{name}: expected shape {shape}, got {part.shape}")
            parts.append(part if len(shape) == 1 else part.reshape(-1))
        return self._views(np.concatenate(parts) if len(parts) > 1 else parts[0].copy())

    def _views(self, flat: np.ndarray) -> list[np.ndarray]:
        """``flat`` made read-only and split into one view per fixed array, after checking it is all finite
        (the error names the first field with a NaN or inf, and its index)."""
        if not _all_finite(flat):
            for (name, shape, _), (start, stop, _) in zip(self.fixed, self.fixed_slices, strict=True):
                _frozen(f"{self.owner}.{name}", flat[start:stop].reshape(shape), shape)  # raises at the first bad one
        flat.flags.writeable = False
        if len(self.fixed_slices) == 1 and self.fixed_slices[0][2] is None:
            return [flat]
        return [flat[start:stop] if shape is None else flat[start:stop].reshape(shape) for start, stop, shape in self.fixed_slices]

    def _built(self, name: str, array: np.ndarray | None, shape: tuple[int, ...] | None, why: str,
               given: str) -> np.ndarray | None:
        where = f"{self.owner}.{name}"
        if shape is None:
            if array is not None:
                raise ProtocolError(f"{where}: expected None {why}, got {given}")
            return None
        if array is None:
            what = f"{shape[0]} values" if len(shape) == 1 else f"a {shape} {name}"
            raise ProtocolError(f"{where}: expected {what} {why}, got None")
        return _frozen(where, array, shape)

    def read(self, message: Any) -> dict[str, Any]:
        """The checked fields (but the header) of a parsed protobuf message, derived ones dropped."""
        values = {name: kind.read(where, message, name) for name, where, kind in self.read_others}
        if self.fixed:
            fields = self._get_fixed(message)
            if [len(got) for got in fields] != self.fixed_counts:
                for (name, _, count), got in zip(self.fixed, fields, strict=True):
                    if len(got) != count:
                        raise ProtocolError(f"{self.owner}.{name}: expected {count} values, got {len(got)}")
            flat = fields[0][:]  # a list: joining lists and one np.array is the cheapest way out of protobuf's containers
            for more in fields[1:]:
                flat += more
            values.update(zip(self.fixed_names, self._views(np.array(flat, dtype=np.float64)), strict=True))
        if self.variable:
            for name, kind in self.variable:
                got = getattr(message, name)
                values[name] = None if kind.optional and not got else got
            expected = self.shapes(values, True)
            for name, kind in self.variable:
                values[name] = self._unpacked(kind, name, values[name], *expected[name])
        self.rules(values)
        for name in self.derived:
            del values[name]
        return values

    def _unpacked(self, kind: Floats, name: str, got: Any, shape: tuple[int, ...] | None, why: str) -> np.ndarray | None:
        count = 0 if got is None else len(got)
        expected = 0 if shape is None else math.prod(shape)
        if count != expected:
            text = f"{expected} values" if shape is None else kind.count_text(shape)
            raise ProtocolError(f"{self.owner}.{name}: expected {text}{' ' + why if why else ''}, got {count}")
        if shape is None:
            return None
        return _frozen(f"{self.owner}.{name}", np.asarray(got, dtype=np.float64).reshape(shape), shape)

    def fill(self, message: Any, instance: object) -> None:
        """Write every field but the header, derived ones included, into the protobuf ``message``."""
        for name, kind in self.written:
            kind.write(message, name, getattr(instance, name))


def _no_shapes(values: dict[str, Any], wire: bool) -> Mapping[str, Expected]:
    return {}


def _no_rules(values: dict[str, Any]) -> None:
    return None


def _layout_problems(cls: type, descriptor: Descriptor, kinds: Mapping[str, Kind], derived: Mapping[str, Kind]) -> list[str]:
    """What keeps ``kinds`` (dataclass fields) and ``derived`` (properties) from describing ``descriptor``'s fields."""
    on_wire = {field.name: field for field in descriptor.fields if field.name != "header"}
    problems = [f"tloc.proto field {name!r} has no kind" for name in on_wire if name not in kinds and name not in derived]
    for name, kind in {**kinds, **derived}.items():
        if kind is None:
            problems.append(f"field {name!r} has no kind: declare it with wire(...)")
        elif name not in on_wire:
            problems.append(f"{name!r} is not a field of the .proto")
        elif (problem := kind.problem(on_wire[name])) is not None:
            problems.append(f"{name!r}: {type(kind).__name__} expects {problem}")
    for name in derived:
        if not isinstance(getattr(cls, name, None), property):
            problems.append(f"derived field {name!r} has no property to write it from")
    return problems


def _wire_layout(derived: Mapping[str, Kind] | None = None) -> Callable[[type], type]:
    """Class decorator (outside @dataclass): give the class its :class:`_Layout`; raise TypeError at import
    if its fields and kinds do not match its protobuf message ``cls._PB``."""

    def apply(cls: type) -> type:
        layout = cls._LAYOUT = _Layout(cls, cls._PB.DESCRIPTOR, derived or {})  # type: ignore[attr-defined]
        message_type = getattr(cls, "_TYPE", None)
        if message_type is not None:
            cls._CANONICAL = _Canonical(layout, message_type) if _Canonical.fits(layout, message_type) else None  # type: ignore[attr-defined]
        return cls

    return apply


# ----------------------------------------------------- canonical fast codec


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




class _Canonical:
    """Encoder and decoder of the exact bytes protobuf writes for a *flat* message (ints and fixed arrays
    only: State, Command, Clock, Throw), without protobuf.

    Canonical bytes are what deterministic serialisation writes: fields in
    number order, ints as varints unless 0, arrays packed, the header last
    with its fields in order. ``encode`` writes them (tests compare them with
    protobuf's serialiser). ``decode`` reads a payload only if it has that
    layout *and* every int is in range; anything else (another layout
    protobuf would still accept: unpacked or repeated fields, unknown ones,
    varints of 10 bytes; a bad count or range, a name not yet seen) returns
    None and the protobuf path decides, so both give the same message or the
    same error (a NaN raises the same error on either path). State and Command come every 1 ms tick: this halves their
    decode and encode (benchmarks/bench_protocol.py).
    """

    def __init__(self, layout: _Layout, message_type: int) -> None:
        self.layout = layout
        # In field-number order: an array's (tag byte, name, kind, its length prefix, its size in bytes),
        # an int's (tag byte, name, kind, b"", 0)
        self.steps = tuple(
            (layout.numbers[name] << 3 | 2, name, kind, _varint(8 * math.prod(kind.shape)), 8 * math.prod(kind.shape))
            if isinstance(kind, Floats) else (layout.numbers[name] << 3, name, kind, b"", 0)
            for name, kind in layout.written
        )
        self.type = message_type
        self.header_start = b"\x08" + _varint(SCHEMA_VERSION) + b"\x10" + _varint(message_type)

    @staticmethod
    def fits(layout: _Layout, message_type: int) -> bool:
        """Whether the message is flat: non-negative ints below 2**63 and fixed arrays, field numbers below 15."""
        ints = all(isinstance(kind, Integer) and not kind.optional and 0 <= kind.low for _, kind in layout.written
                   if not isinstance(kind, Floats))
        arrays = all(not kind.variable for _, kind in layout.written if isinstance(kind, Floats))
        small = max(layout.numbers.values()) < 15 and message_type < 0x80  # one-byte tags and type
        return ints and arrays and small and not layout.derived and sys.byteorder == "little"

    def encode(self, instance: Any) -> bytes:
        out = bytearray()
        for tag, name, _, length, _ in self.steps:
            value = getattr(instance, name)
            if length:
                out.append(tag)
                out += length
                out += value.tobytes()  # C order, native = little-endian (fits() is checked only there)
            elif value:
                out.append(tag)
                out += _varint(value)
        header = instance.header
        body = self.header_start + (b"\x18" + _varint(header.sequence) if header.sequence else b"") + \
            _header_names(header.robot, header.publisher, header.run_id)
        out.append(_HEADER_TAG)
        out += _varint(len(body))
        out += body
        return bytes(out)

    def decode(self, cls: type, data: bytes) -> Any | None:
        """The message, if ``data`` is canonical and valid; else None."""
        try:
            return self._decode(cls, data)
        except (IndexError, UnicodeDecodeError, _NotCanonical):  # truncated, a bad name, a varint left to protobuf
            return None

    def _decode(self, cls: type, data: bytes) -> Any | None:
        values: dict[str, Any] = {}
        spans = []
        pos = 0
        for tag, name, kind, length, size in self.steps:
            if size:
                start = pos + 1 + len(length)
                if data[pos] != tag or data[pos + 1:start] != length:
                    return None
                pos = start + size
                spans.append(data[start:pos])
                continue
            value = 0
            if data[pos] == tag:
                value, pos = _varint_at(data, pos + 1)
            if not kind.low <= value <= kind.high:
                return None
            values[name] = value
        if data[pos] != _HEADER_TAG:
            return None
        size, pos = _varint_at(data, pos + 1)
        if pos + size != len(data) or data[pos:pos + len(self.header_start)] != self.header_start:
            return None
        pos += len(self.header_start)
        sequence = 0
        if data[pos] == 0x18:
            sequence, pos = _varint_at(data, pos + 1)
        names = []
        for tag in (0x22, 0x2A):  # robot and publisher: never empty, so always there
            if data[pos] != tag:
                return None
            size, pos = _varint_at(data, pos + 1)
            names.append(data[pos:pos + size].decode())
            pos += size
        run_id = 0
        if pos < len(data):
            if data[pos] != _RUN_ID_TAG[0] or pos + 9 != len(data):
                return None
            run_id = int.from_bytes(data[pos + 1:], "little")
        if pos > len(data) or not _VALID_NAMES.issuperset(names):  # overrun; a name not seen yet is validated there
            return None
        flat = np.frombuffer(b"".join(spans), np.float64).copy()  # a copy: aligned, and not a view of the payload
        values.update(zip(self.layout.fixed_names, self.layout._views(flat), strict=True))
        header = _decoded(Header, robot=names[0], publisher=names[1], sequence=sequence, run_id=run_id)
        return _decoded(cls, header=header, **values)


class _NotCanonical(Exception):
    """A payload the fast decoder leaves to protobuf."""


_HEADER_TAG: Final = pb.State.DESCRIPTOR.fields_by_name["header"].number << 3 | 2


@functools.lru_cache(maxsize=64)
def _header_names(robot: str, publisher: str, run_id: int) -> bytes:
    """Header fields 4-6 on the wire: the same for every message of one publisher in one run."""
    out = b""
    for tag, name in ((b"\x22", robot), (b"\x2a", publisher)):
        data = name.encode()
        out += tag + _varint(len(data)) + data
    return out + (_RUN_ID_TAG + run_id.to_bytes(8, "little") if run_id else b"")


def _varint_at(data: bytes, pos: int) -> tuple[int, int]:
    """The varint at ``pos`` and the position after it; one of 10 bytes (its meaning depends on the
    field's type) is left to protobuf."""
    value = data[pos]
    if value < 0x80:
        return value, pos + 1  # most of them: lengths, small ids, a 0 or 1
    value &= 0x7F
    shift, end = 7, pos + 1
    while (byte := data[end]) >= 0x80:
        value |= (byte & 0x7F) << shift
        shift += 7
        end += 1
        if shift > 56:
            raise _NotCanonical
    return value | byte << shift, end + 1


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
        object.__setattr__(self, "sequence", _integer("Header.sequence", self.sequence, 0, UINT64_MAX))
        object.__setattr__(self, "run_id", _integer("Header.run_id", self.run_id, 0, UINT64_MAX))


class Message(abc.ABC):
    """Base of the tloc messages: validation, protobuf encoding and decoding, schema access.

    A subclass is a frozen dataclass whose fields declare their kinds
    (:func:`wire`), decorated with :func:`_wire_layout`; it may add
    ``_shapes(values, wire) -> {name: Expected}`` for its variable arrays
    (``values``: the other fields, checked; ``wire``: decoding, where derived
    fields are in ``values``) and ``_rules(values)`` for cross-field
    constraints, both raising ProtocolError.
    """

    _PB: ClassVar[type[PbMessage]]  # generated protobuf class
    _TYPE: ClassVar[int]  # tloc.v1.MessageType value written into the header
    _LAYOUT: ClassVar[_Layout]
    _CANONICAL: ClassVar[_Canonical | None]  # the fast codec of a flat message
    _ARRAYS_BY_HAND: ClassVar[bool] = False  # encode writes the packed arrays from memory
    header: Header

    def __post_init__(self) -> None:
        if not isinstance(self.header, Header):
            raise ProtocolError(f"{type(self).__name__}.header: expected a Header, got {type(self.header).__name__}")
        self.__dict__.update(self._LAYOUT.checked(self))  # one update: fields are frozen, and a State comes every 1 ms

    def encode(self) -> bytes:
        """Serialize to protobuf bytes; deterministic (map keys sorted)."""
        if self._CANONICAL is not None:
            return self._CANONICAL.encode(self)
        return self._with_arrays_by_hand() if self._ARRAYS_BY_HAND else self._serialised()

    def _serialised(self) -> bytes:
        """encode() through protobuf's serialiser."""
        message = self._PB()
        self._LAYOUT.fill(message, self)
        _fill_header(message.header, self.header, self._TYPE)
        return message.SerializeToString(deterministic=True)

    def _with_arrays_by_hand(self) -> bytes:
        """_serialised(), byte for byte, with the packed arrays written from memory.

        Filled through protobuf, the arrays of a 300-tick GainSchedule (15 000
        floats) took 0.3 ms of every update's critical path. A packed
        ``repeated double`` on the wire is its tag, its byte length and the
        little-endian values; serialisers write fields in number order, so the
        runs of other fields between the arrays, serialised by protobuf, and the
        arrays joined in that order are what protobuf would write (tests
        compare the bytes).
        """
        pieces, part = [], self._PB()
        for name, kind in self._LAYOUT.written:
            value = getattr(self, name)
            if isinstance(kind, Floats):
                pieces.append(part.SerializeToString(deterministic=True))
                pieces.append(b"" if value is None else _packed_doubles(self._LAYOUT.numbers[name], value))
                part = self._PB()
            else:
                kind.write(part, name, value)
        _fill_header(part.header, self.header, self._TYPE)
        pieces.append(part.SerializeToString(deterministic=True))
        return b"".join(pieces)

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Self:
        """Parse and validate protobuf bytes; raise :class:`ProtocolError` if they are not one of ours."""
        if not isinstance(data, bytes):
            data = bytes(data)  # protobuf < 6 parses only bytes
        if cls._CANONICAL is not None and (message := cls._CANONICAL.decode(cls, data)) is not None:
            return message
        return cls._parsed(data)

    @classmethod
    def _parsed(cls, data: bytes) -> Self:
        """decode() through protobuf's parser."""
        message = cls._PB()
        try:
            message.ParseFromString(data)
        except DecodeError as error:
            raise ProtocolError(
                f"{cls.__name__}: cannot parse {len(data)} bytes as {cls.protobuf_type()} "
                f"(truncated or not protobuf): {error}"
            ) from error
        header = _header_from_pb(cls, message)
        return _decoded(cls, header=header, **cls._LAYOUT.read(message))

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


@_wire_layout()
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
    tick: int = wire(TICK)
    sim_time_ns: int = wire(TIME_NS)
    x: np.ndarray = wire(Floats((STATE_DIM,)))  # (12,) [rad, rad/s]
    bat_position: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m]
    bat_velocity: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m/s]
    impacts: int = wire(COUNT, default=0)  # ball-bat impacts in the world so far


@_wire_layout()
@dataclass(frozen=True, kw_only=True, eq=False)
class Command(Message):
    """Joint-side torque u [N·m] for one tick, and the gain schedule that produced it (0 = none yet)."""

    _PB: ClassVar = pb.Command
    _TYPE: ClassVar = pb.MESSAGE_TYPE_COMMAND

    header: Header
    tick: int = wire(TICK)
    torque: np.ndarray = wire(Floats((N_JOINTS,)))  # (3,) [N·m]
    gain_schedule_id: int = wire(COUNT)


@_wire_layout()
@dataclass(frozen=True, kw_only=True)
class OptimiserTiming:
    """Wall-clock time [ms] the optimiser spent on each part of one gain schedule."""

    _PB: ClassVar = pb.OptimiserTiming
    _LAYOUT: ClassVar[_Layout]

    forecast_ms: float = wire(Real(low=0.0))
    linearise_ms: float = wire(Real(low=0.0))
    discretise_ms: float = wire(Real(low=0.0))
    dp_ms: float = wire(Real(low=0.0))
    total_ms: float = wire(Real(low=0.0))

    def __post_init__(self) -> None:
        self.__dict__.update(self._LAYOUT.checked(self))


@_wire_layout(derived={"horizon": Integer(0, MAX_TICK)})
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
    _ARRAYS_BY_HAND: ClassVar = True  # 100-200 kB of them, every 50 ms

    header: Header
    id: int = wire(ID)  # 0 means "no schedule" in Command
    first_tick: int = wire(TICK)
    gains: np.ndarray = wire(Floats(("N", N_JOINTS, GAIN_COLUMNS)))  # (N, 3, 13), on (x, 1) -> [N·m]
    forecast: np.ndarray = wire(Floats(("N+1", STATE_DIM)))  # (N + 1, 12), units as State.x
    goal_id: int = wire(COUNT)  # Goal.id aimed at; 0 = none
    timing: OptimiserTiming = wire(Part(OptimiserTiming))
    ends_at_impact: bool = wire(Flag(), default=False)  # a hit's schedule: dropped by the firmware when the ball is hit

    @property
    def horizon(self) -> int:
        """N, the number of ticks the schedule covers."""
        return self.gains.shape[0]

    @staticmethod
    def _shapes(values: dict[str, Any], wire: bool) -> Mapping[str, Expected]:
        """N is the horizon on the wire, the gains' length when built; the schedule must end within the
        run (first_tick + N <= MAX_TICK)."""
        if wire:
            n = values["horizon"]
        else:
            gains = values["gains"]
            if gains.ndim != 3:
                raise ProtocolError(f"GainSchedule.gains: expected shape (N, 3, 13) with N >= 0, got {gains.shape}")
            n = gains.shape[0]
        n = _integer("GainSchedule.horizon", n, 0, MAX_TICK - values["first_tick"])
        return {"gains": ((n, N_JOINTS, GAIN_COLUMNS), f"for N={n}"), "forecast": ((n + 1, STATE_DIM), f"for N={n}")}


@_wire_layout()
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
    id: int = wire(ID)  # 0 means "no goal" in GainSchedule
    position: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m], world frame
    velocity: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m/s], world frame
    hit_time_ns: int = wire(TIME_NS)  # T, absolute sim time [ns]
    q_p: float = wire(Real(low=0.0))
    q_v: float = wire(Real(low=0.0))
    q_vib: float = wire(Real(low=0.0))
    r_tau: float = wire(Real(low=0.0))
    revision: int = wire(REVISION, default=0)  # 0 is the first
    ends_at_impact: bool = wire(Flag(), default=False)  # a hit: the goal is over when the ball is hit


@_wire_layout()
@dataclass(frozen=True, kw_only=True, eq=False)
class Disturbance(Message):
    """External torque [N·m] per joint, acting over sim time [start_ns, end_ns); end_ns None = open."""

    _PB: ClassVar = pb.Disturbance
    _TYPE: ClassVar = pb.MESSAGE_TYPE_DISTURBANCE

    header: Header
    torque: np.ndarray = wire(Floats((N_JOINTS,)))  # (3,) [N·m]
    start_ns: int = wire(TIME_NS)
    end_ns: int | None = wire(Integer(0, MAX_RUN_NS, unit=" number of ns", optional=True), default=None)

    @staticmethod
    def _rules(values: dict[str, Any]) -> None:
        end_ns, start_ns = values["end_ns"], values["start_ns"]
        if end_ns is not None and end_ns <= start_ns:
            raise ProtocolError(f"Disturbance.end_ns: expected > start_ns = {start_ns} or None (open), got {end_ns}")

    def is_active(self, sim_time_ns: int) -> bool:
        """Whether the torque acts at ``sim_time_ns`` [ns]: start inclusive, end exclusive."""
        return self.start_ns <= sim_time_ns and (self.end_ns is None or sim_time_ns < self.end_ns)


@_wire_layout()
@dataclass(frozen=True, kw_only=True, eq=False)
class Clock(Message):
    """Simulation clock: firmware tick and sim time [ns]."""

    _PB: ClassVar = pb.Clock
    _TYPE: ClassVar = pb.MESSAGE_TYPE_CLOCK

    header: Header
    tick: int = wire(TICK)
    sim_time_ns: int = wire(TIME_NS)


@_wire_layout()
@dataclass(frozen=True, kw_only=True, eq=False)
class Status(Message):
    """Health report of one node: lifecycle state, counters, last error ("" = none), sim time [ns]."""

    _PB: ClassVar = pb.Status
    _TYPE: ClassVar = pb.MESSAGE_TYPE_STATUS

    header: Header
    node: str = wire(Name())
    state: NodeState = wire(Choice(NodeState, pb.NodeState.DESCRIPTOR.full_name))
    sim_time_ns: int = wire(TIME_NS)
    counters: Mapping[str, int] = wire(Counts(), default_factory=dict)  # e.g. "messages_sent"
    last_error: str = wire(Text(), default="")


# ------------------------------------------------------------------ the ball game


@_wire_layout()
@dataclass(frozen=True, kw_only=True, eq=False)
class Throw(Message):
    """A ball released by the thrower at ``release_time_ns`` from ``release_position`` [m] with
    ``release_velocity`` [m/s], to be played back to ``target`` [m] (world frame)."""

    _PB: ClassVar = pb.Throw
    _TYPE: ClassVar = pb.MESSAGE_TYPE_THROW

    header: Header
    ball_id: int = wire(ID)  # a new one per throw
    release_time_ns: int = wire(TIME_NS)
    release_position: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m]
    release_velocity: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m/s]
    target: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m]


@_wire_layout(derived={"seen": Flag()})
@dataclass(frozen=True, kw_only=True, eq=False)
class BallObservation(Message):
    """One camera frame at an update tick: the measured ball centre [m], or None (a miss, or no ball:
    ``ball_id`` 0, a frame that only keeps the lockstep order)."""

    _PB: ClassVar = pb.BallObservation
    _TYPE: ClassVar = pb.MESSAGE_TYPE_BALL_OBSERVATION

    header: Header
    tick: int = wire(TICK)
    sim_time_ns: int = wire(TIME_NS)
    ball_id: int = wire(COUNT)  # 0 = no ball in flight
    position: np.ndarray | None = wire(Floats((CARTESIAN_DIM,), optional=True), default=None)  # (3,) [m] when seen
    impacts: int = wire(COUNT, default=0)  # ball-bat impacts in the world so far

    @property
    def seen(self) -> bool:
        return self.position is not None

    @staticmethod
    def _shapes(values: dict[str, Any], wire: bool) -> Mapping[str, Expected]:
        """On the wire ``seen`` says whether the position is there."""
        seen = values["seen"] if wire else values["position"] is not None
        return {"position": ((CARTESIAN_DIM,) if seen else None, "when seen" if seen else "when not seen")}

    @staticmethod
    def _rules(values: dict[str, Any]) -> None:
        if values["ball_id"] == 0 and values["position"] is not None:
            raise ProtocolError("BallObservation.position: expected None without a ball (ball_id 0)")


@_wire_layout()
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
    tick: int = wire(TICK)
    ball_id: int = wire(COUNT)
    state: np.ndarray | None = wire(Floats((BALL_STATE_DIM,), optional=True), default=None)  # (6,) [m, m/s]
    covariance: np.ndarray | None = wire(Floats((BALL_STATE_DIM, BALL_STATE_DIM), optional=True), default=None)  # (6, 6)
    playable: bool = wire(Flag(), default=False)
    hit_time_ns: int = wire(TIME_NS, default=0)
    hit_position: np.ndarray | None = wire(Floats((CARTESIAN_DIM,), optional=True), default=None)  # (3,) [m]
    hit_velocity: np.ndarray | None = wire(Floats((CARTESIAN_DIM,), optional=True), default=None)  # (3,) [m/s]
    effective_mass: float = wire(Real(low=0.0), default=0.0)  # [kg]
    reason: str = wire(Text(), default="")
    goal_id: int = wire(COUNT, default=0)
    revision: int = wire(REVISION, default=0)
    rest_goal_id: int = wire(COUNT, default=0)
    impacts: int = wire(COUNT, default=0)

    @property
    def goals(self) -> tuple[int, ...]:
        """The ids of the goals sent for this frame (at ``revision``)."""
        return tuple(i for i in (self.goal_id, self.rest_goal_id) if i)

    @staticmethod
    def _shapes(values: dict[str, Any], wire: bool) -> Mapping[str, Expected]:
        """A state (a track) comes with its covariance; the intercept's bat position and velocity with ``playable``."""
        tracked, playable = values["state"] is not None, values["playable"]
        intercept, why = ((CARTESIAN_DIM,) if playable else None), ("when playable" if playable else "unless playable")
        return {
            "state": ((BALL_STATE_DIM,) if tracked else None, "with a track"),
            "covariance": ((BALL_STATE_DIM, BALL_STATE_DIM) if tracked else None,
                           "with a state" if tracked else "without a state"),
            "hit_position": (intercept, why),
            "hit_velocity": (intercept, why),
        }


@_wire_layout()
@dataclass(frozen=True, kw_only=True, eq=False)
class Impact(Message):
    """A ball–bat impact at ``contact_time_ns``: normal n (bat point to ball centre), impulse j on the ball
    along n [N s], 1/m_eff [1/kg] (0 when n is along the rod: m_eff infinite), ball and bat position [m]
    and velocity before and after [m/s]."""

    _PB: ClassVar = pb.Impact
    _TYPE: ClassVar = pb.MESSAGE_TYPE_IMPACT

    header: Header
    ball_id: int = wire(ID)
    contact_time_ns: int = wire(TIME_NS)
    normal: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) unit
    impulse: float = wire(Real(low=0.0))  # [N s]
    inverse_effective_mass: float = wire(Real(low=0.0))  # [1/kg]
    ball_position: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m]
    ball_velocity_before: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m/s]
    ball_velocity_after: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m/s]
    bat_position: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m]
    bat_velocity_before: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m/s]
    bat_velocity_after: np.ndarray = wire(Floats((CARTESIAN_DIM,)))  # (3,) [m/s]

    @property
    def effective_mass_kg(self) -> float:
        return math.inf if self.inverse_effective_mass == 0.0 else 1.0 / self.inverse_effective_mass


MESSAGE_TYPES: Final[tuple[type[Message], ...]] = (State, Command, GainSchedule, Goal, Disturbance, Clock, Status,
                                                    Throw, BallObservation, BallEstimate, Impact)
"""Every message class, in tloc.v1.MessageType order."""
