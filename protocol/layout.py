"""How the fields of the tloc messages are checked, written and read: their kinds and one engine.

Each dataclass field of :mod:`protocol.messages` declares its *kind* beside
its type hint (``tick: int = wire(TICK)``): what it holds, its shape or
range and its unit. :class:`_Layout`, built from these kinds and the
protobuf descriptor, validates on construction, fills the protobuf message
and reads it back; a message adds only its cross-field rules (``_shapes``:
which optional or N-long arrays its other fields call for; ``_rules``:
constraints between fields). Building a layout checks that every field of
the .proto but the header has a kind that fits its wire type, and every kind
a field, so a field added to the .proto without one fails at import.

Every failure raises :class:`ProtocolError` "<Message>.<field>: expected ..., got ...".
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import itertools
import math
import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Final

import numpy as np
from google.protobuf.descriptor import Descriptor, FieldDescriptor

from tloc_core.checks import all_finite as _all_finite
from tloc_core.checks import is_float64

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

_NAME_FORBIDDEN: Final = "/*$?#"  # key-expression separators and wildcards


class ProtocolError(ValueError):
    """A message failed validation, on construction or when decoding a payload."""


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
    """``FieldDescriptor.is_repeated``; older protobuf (5.x) has only ``label``, which protobuf 7 dropped."""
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
class _Exact(Kind):
    """A scalar of exactly one Python type (``_TYPE``) on one protobuf type (``_WIRE``)."""

    _TYPE: ClassVar[type]
    _WIRE: ClassVar[int]
    _NOUN: ClassVar[str]

    def problem(self, field: FieldDescriptor) -> str | None:
        return _scalar_problem(field, (self._WIRE,))

    def check(self, where: str, value: object) -> Any:
        if not isinstance(value, self._TYPE):
            raise ProtocolError(f"{where}: expected {self._NOUN}, got {type(value).__name__}")
        return value


@dataclass(frozen=True)
class Flag(_Exact):
    """A bool (ints are rejected: 1 is not a bool)."""

    _TYPE, _WIRE, _NOUN = bool, FieldDescriptor.TYPE_BOOL, "a bool"


@dataclass(frozen=True)
class Text(_Exact):
    """Any str."""

    _TYPE, _WIRE, _NOUN = str, FieldDescriptor.TYPE_STRING, "a str"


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
        # What as_given() takes as it comes: only a flat message's (plain ints and fixed arrays, no rules)
        plain = all(type(kind) is Integer and not kind.optional for _, _, kind in self.others)
        self.plain_ints = tuple((name, kind.low, kind.high) for name, _, kind in self.others) if plain else None
        self.flat = plain and not self.variable and not self.derived and self.rules is _no_rules
        self.arguments = frozenset(self.kinds)

    def as_given(self, fields: Mapping[str, Any]) -> dict[str, Any] | None:
        """The normalised fields of a flat message (ints and fixed arrays only), if ``fields`` holds every
        one already in the form :meth:`checked` leaves it: each int an ``int`` in its range, each array a
        float64 ndarray of its shape. Else None: the constructor converts, or says what is wrong.

        The same checks as on construction, without the conversions: the arrays are copied into one
        read-only buffer and checked finite (a NaN raises the constructor's ProtocolError). A node's
        own State and Command, every 1 ms tick, come in that form.
        """
        if not self.flat or fields.keys() != self.arguments:
            return None
        for name, low, high in self.plain_ints:
            value = fields[name]
            if type(value) is not int or not low <= value <= high:
                return None
        parts = []
        for name, shape, _ in self.fixed:
            part = fields[name]
            if type(part) is not np.ndarray or not is_float64(part) or part.shape != shape:
                return None
            parts.append(part if len(shape) == 1 else part.reshape(-1))
        values = dict(fields)
        if parts:
            values.update(zip(self.fixed_names, self._views(np.concatenate(parts) if len(parts) > 1 else parts[0].copy()),
                              strict=True))
        return values

    def checked(self, instance: object) -> dict[str, Any]:
        """The normalised fields (but the header) of a dataclass being constructed."""
        values = {name: kind.check(where, getattr(instance, name)) for name, where, kind in self.others}
        if self.fixed:
            values.update(zip(self.fixed_names, self._vectors(instance), strict=True))
        if self.variable:
            for name, kind in self.variable:
                value = getattr(instance, name)
                values[name] = None if value is None and kind.optional else kind.check(f"{self.owner}.{name}", value)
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
        flat.setflags(write=False)  # a third cheaper than through flat.flags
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

    def read(self, message: Any, arrays: Mapping[str, np.ndarray] | None = None) -> dict[str, Any]:
        """The checked fields (but the header) of a parsed protobuf message, derived ones dropped.

        ``arrays``: the variable arrays as flat float64 arrays, where the caller took them from the payload
        itself (protobuf then parsed the rest); checked as the protobuf message's would be.
        """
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
                got = getattr(message, name) if arrays is None else arrays[name]
                values[name] = None if kind.optional and not len(got) else got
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
