"""Validated, immutable Python views of the tloc wire messages.

One frozen dataclass per message of ``tloc.proto``, in the style of
mcap-python's ``records.py``: ``encode() -> bytes`` and
``classmethod decode(data) -> Self``. Vectors are read-only float64 numpy
arrays, ticks and times are Python ints (times in integer ns, never floats).

Each dataclass field declares its *kind* beside its type hint
(``tick: int = wire(TICK)``: a tick of the run); the generic engine of
:mod:`protocol.layout` validates, fills and reads every message from these
kinds and the protobuf descriptor, and fails at import if a .proto field has
no kind. A message adds only its cross-field rules (``_shapes``, ``_rules``).
The 1 kHz messages have a faster codec of protobuf's canonical bytes
(:class:`_Canonical`).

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
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Final, Self

import numpy as np
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.message import DecodeError
from google.protobuf.message import Message as PbMessage

from . import tloc_pb2 as pb
from .layout import (
    _VALID_NAMES,
    COUNT,
    ID,
    REVISION,
    TICK,
    TIME_NS,
    Choice,
    Counts,
    Expected,
    Flag,
    Floats,
    Integer,
    Kind,
    Name,
    Part,
    Real,
    Text,
    _decoded,
    _integer,
    _Layout,
    wire,
)
from .layout import INT64_MAX as INT64_MAX  # the protocol's constants and checks, where they always were
from .layout import MAX_RUN_NS as MAX_RUN_NS
from .layout import MAX_TICK as MAX_TICK
from .layout import TICK_NS as TICK_NS
from .layout import UINT32_MAX as UINT32_MAX
from .layout import UINT64_MAX as UINT64_MAX
from .layout import ProtocolError as ProtocolError
from .layout import validate_name as validate_name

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

_RUN_ID_TAG: Final = b"\x31"  # Header.run_id: field 6, wire type 1 (fixed64)


class NodeState(enum.IntEnum):
    """Lifecycle state of a node, as in ``tloc.v1.NodeState`` (0 = unset is not a state)."""

    STARTING = pb.NODE_STATE_STARTING
    WAITING = pb.NODE_STATE_WAITING  # up, waiting for its inputs
    RUNNING = pb.NODE_STATE_RUNNING
    STOPPING = pb.NODE_STATE_STOPPING
    STOPPED = pb.NODE_STATE_STOPPED
    FAILED = pb.NODE_STATE_FAILED


def header_tail(run_id: int) -> bytes:
    """The last bytes of every canonical payload of run ``run_id`` (b"" for 0, no run).

    The header is a message's last field and the run id its header's last (fixed64),
    so ``payload.endswith(header_tail(run))`` tells a run's messages from every other
    run's without parsing: a test of a few ns, where parsing takes µs.
    """
    run_id = _integer("run_id", run_id, 0, UINT64_MAX)
    return _RUN_ID_TAG + run_id.to_bytes(8, "little") if run_id else b""


# ----------------------------------------------------- canonical fast codec


def _packed_doubles(number: int, values: np.ndarray) -> bytes:
    """Field ``number`` as a packed ``repeated double`` on the wire; nothing for no values, as proto3 writes it."""
    if values.size == 0:
        return b""
    data = np.ascontiguousarray(values, dtype="<f8").tobytes()
    return _varint(number << 3 | 2) + _varint(len(data)) + data  # wire type 2: length-delimited


def _varint(value: int) -> bytes:
    """Protobuf's base-128 varint of a non-negative integer: 7 bits per byte, low first, high bit = more."""
    if value < 0x80:
        return _ONE_BYTE[value]  # most of them: lengths, small ids and counts
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


_ONE_BYTE: Final = tuple(bytes([value]) for value in range(0x80))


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
        # In field-number order: an array's (its tag and length prefix, name, 0, 0, its size in bytes),
        # an int's (its tag, name, its range, 0): one tuple shape, so that one loop reads both
        self.steps = tuple(
            (bytes([layout.numbers[name] << 3 | 2]) + _varint(8 * math.prod(kind.shape)), name, 0, 0, 8 * math.prod(kind.shape))
            if isinstance(kind, Floats) else (layout.numbers[name] << 3, name, kind.low, kind.high, 0)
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
        fields = instance.__dict__  # where the dataclass keeps them: one dict lookup each instead of getattr
        out = bytearray()
        for prefix, name, _, _, size in self.steps:
            value = fields[name]
            if size:
                out += prefix
                out += value.data  # C order (every instance's arrays are contiguous), native = little-endian (fits())
            elif value:
                out.append(prefix)
                out += _varint(value)
        header = fields["header"]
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
        for prefix, name, low, high, size in self.steps:
            if size:
                if not data.startswith(prefix, pos):  # a truncated payload fails here or at the next data[pos]
                    return None
                pos += len(prefix)
                spans.append(data[pos:pos + size])
                pos += size
                continue
            value = 0
            if data[pos] == prefix:
                value, pos = _varint_at(data, pos + 1)
            if not low <= value <= high:
                return None
            values[name] = value
        if data[pos] != _HEADER_TAG:
            return None
        size, pos = _varint_at(data, pos + 1)
        if pos + size != len(data) or not data.startswith(self.header_start, pos):
            return None
        pos += len(self.header_start)
        sequence = 0
        if data[pos] == 0x18:
            sequence, pos = _varint_at(data, pos + 1)
        end = data[pos:]
        if (known := _HEADER_ENDS.get(end)) is None:
            if (known := _header_end(end)) is None:
                return None
            if len(_HEADER_ENDS) < 256:  # bounded, as the valid names
                _HEADER_ENDS[end] = known
        robot, publisher, run_id = known
        # The joined spans are a new bytes object: its doubles are aligned, read-only and not the payload's memory.
        flat = np.frombuffer(b"".join(spans), np.float64)
        values.update(zip(self.layout.fixed_names, self.layout._views(flat), strict=True))
        header = _decoded(Header, robot=robot, publisher=publisher, sequence=sequence, run_id=run_id)
        return _decoded(cls, header=header, **values)


def _header_end(data: bytes) -> tuple[str, str, int] | None:
    """Robot, publisher and run id from the header's canonical last fields (4-6), if the names are
    valid ones already seen (a name not seen yet is validated by the protobuf path); else None."""
    names, pos = [], 0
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
    if pos > len(data) or not _VALID_NAMES.issuperset(names):  # an overrun
        return None
    return names[0], names[1], run_id


_HEADER_ENDS: dict[bytes, tuple[str, str, int]] = {}
"""The header ends seen, and what they hold: every message of one publisher in one run ends alike."""


class _NotCanonical(Exception):
    """A payload the fast decoder leaves to protobuf."""


_HEADER_NUMBER: Final = 15
"""Every message's ``Header header = 15``, its last field: header_tail and the canonical codec rely on both
(checked for each message at import, :func:`check_header_field`)."""
_HEADER_TAG: Final = _HEADER_NUMBER << 3 | 2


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


# ------------------------------------------------- arrays taken from the payload


class _ArraysByHand:
    """Decoder of a message whose packed arrays are most of its payload (GainSchedule: 100-200 kB every 50 ms),
    the counterpart of :meth:`Message._with_arrays_by_hand`.

    Through protobuf the arrays pass through its repeated containers into
    numpy, at a cost that grows with N and with cold caches (N = 3000, 1.2 MB:
    150 µs warm, 1.7 ms after other work flushed the caches, where this takes
    0.12 and 0.15 ms; docs/performance.md), in the firmware's 1 ms loop on
    the critical path of every update. ``decode`` walks the payload's top-level
    fields (a tag, then the value skipped by its wire type's size) to find the
    arrays, hands protobuf the payload without them (a few hundred bytes) and
    copies each array from the payload into aligned memory of its own (a view
    at an arbitrary byte offset is unaligned, and numpy may then take another
    path through the firmware's products, with other rounding).

    It does so only where it reads each array as protobuf would: the field
    at most once (protobuf joins repeats), packed (length-delimited, a whole
    number of doubles), and nothing before it that protobuf may read
    otherwise (a tag longer than it needs or above 32 bits, a group, field
    number 0, a varint over 10 bytes), nor a field past the end. Anything
    else returns None and the protobuf path decides, as it does when the rest
    does not parse (its error names the whole payload). Cutting whole fields
    out leaves protobuf the same other fields, and the engine checks the
    arrays as it checks protobuf's, so both paths give the same message or
    the same error (tests compare them on payloads ours never write).
    """

    def __init__(self, layout: _Layout) -> None:
        self.layout = layout
        self.names = {layout.numbers[name]: name for name, kind in layout.written if isinstance(kind, Floats)}
        self.steps = tuple(self._step(tag) for tag in range(0x80))  # of the one-byte tags

    @staticmethod
    def fits(layout: _Layout) -> bool:
        """Whether every array is variable: the engine takes those as they come, fixed ones only from protobuf
        (it joins them into one buffer)."""
        return all(kind.variable for _, kind in layout.written if isinstance(kind, Floats))

    def decode(self, cls: type[Message], data: bytes) -> Any | None:
        """The message, or its ProtocolError, if ``data``'s arrays can be taken from it; else None."""
        try:
            spans = self._spans(data)
        except (IndexError, _NotCanonical):  # truncated, or left to protobuf
            return None
        arrays, pieces, pos = dict.fromkeys(self.names.values(), _NO_VALUES), [], 0
        for name, (start, values, end) in spans.items():
            pieces.append(data[pos:start])
            arrays[name] = _owned_doubles(data, values, end)
            pos = end
        pieces.append(data[pos:])
        message = cls._PB()
        try:
            message.ParseFromString(b"".join(pieces))
        except DecodeError:
            return None  # the protobuf path parses the whole payload and says why in its own words
        return cls._read(message, arrays)

    def _spans(self, data: bytes) -> dict[str, tuple[int, int, int]]:
        """Per array field in ``data``, in order: where its tag starts, where its values start and end.

        Raises _NotCanonical for a payload left to protobuf, IndexError for one truncated in a varint.
        """
        spans: dict[str, tuple[int, int, int]] = {}
        steps, pos, size = self.steps, 0, len(data)
        while pos < size:
            start = pos
            if (tag := data[pos]) < 0x80:
                step, pos = steps[tag], pos + 1  # field numbers up to 15: every one of the .proto's
            else:
                tag, pos = _varint_at(data, pos)
                if tag > UINT32_MAX or data[pos - 1] == 0:
                    raise _NotCanonical  # a tag protobuf rejects or reads otherwise (not its shortest form)
                step = self._step(tag)
            if step == _VARINT:
                pos = pos + 1 if data[pos] < 0x80 else _varint_end(data, pos)
            elif step == _SIZED or type(step) is str:
                length, pos = _varint_at(data, pos)
                if type(step) is str:
                    if length % 8 or step in spans:
                        raise _NotCanonical  # a partial double, or repeats that protobuf joins
                    spans[step] = start, pos, pos + length
                pos += length
            elif step is None:
                raise _NotCanonical
            else:
                pos += step  # a fixed value
        if pos != size:
            raise _NotCanonical  # the last field runs past the end
        return spans

    def _step(self, tag: int) -> str | int | None:
        """What follows the tag ``tag`` in a payload: an array's name (its packed values), _VARINT, _SIZED (a
        length and as many bytes), the size of a fixed value, or None for what is left to protobuf: field
        number 0, a group (wire types 3, 4) or no wire type (6, 7), an array's number with another wire type
        (unpacked doubles)."""
        number, wire_type = tag >> 3, tag & 7
        name = self.names.get(number)
        if number == 0 or (name is not None and wire_type != 2):
            return None
        return name or {0: _VARINT, 1: 8, 2: _SIZED, 5: 4}.get(wire_type)


_VARINT: Final = 0
"""A _step: a varint follows (wire type 0)."""
_SIZED: Final = -1
"""A _step: a length follows, and as many bytes (wire type 2)."""


_NO_VALUES: Final = np.empty(0)
"""An array field absent from the payload: no values, as protobuf reads it."""
_NO_VALUES.setflags(write=False)


def _owned_doubles(data: bytes, start: int, end: int) -> np.ndarray:
    """The little-endian doubles of ``data[start:end]``, copied into a read-only native float64 array of their
    own: aligned, and not a view of the payload."""
    values = np.frombuffer(data, _LITTLE_DOUBLE, (end - start) // 8, start).astype(np.float64)
    values.setflags(write=False)
    return values


_LITTLE_DOUBLE: Final = np.dtype("<f8")


def _varint_end(data: bytes, pos: int) -> int:
    """Where the varint at ``pos`` ends, whatever its value (a field's, skipped); one over 10 bytes is left to
    protobuf, which rejects it."""
    for end in range(pos, pos + 10):
        if data[end] < 0x80:
            return end + 1
    raise _NotCanonical


def _wire_layout(derived: Mapping[str, Kind] | None = None) -> Callable[[type], type]:
    """Class decorator (outside @dataclass): give the class its :class:`_Layout`; raise TypeError at import
    if its fields and kinds do not match its protobuf message ``cls._PB``."""

    def apply(cls: type) -> type:
        layout = cls._LAYOUT = _Layout(cls, cls._PB.DESCRIPTOR, derived or {})  # type: ignore[attr-defined]
        message_type = getattr(cls, "_TYPE", None)
        if message_type is not None:
            check_header_field(cls._PB.DESCRIPTOR)
            cls._CANONICAL = _Canonical(layout, message_type) if _Canonical.fits(layout, message_type) else None  # type: ignore[attr-defined]
            cls._BY_HAND = _ArraysByHand(layout) if cls._ARRAYS_BY_HAND and _ArraysByHand.fits(layout) else None  # type: ignore[attr-defined]
        return cls

    return apply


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

    @classmethod
    def fast(cls, robot: str, publisher: str, sequence: int, run_id: int = 0) -> Header:
        """``Header(...)``, sooner for names already validated once (every message of a node carries the
        same two) and plain ints in range; anything else goes through the constructor's checks."""
        if type(robot) is str and type(publisher) is str and robot in _VALID_NAMES and publisher in _VALID_NAMES \
                and type(sequence) is int and type(run_id) is int and 0 <= sequence <= UINT64_MAX and 0 <= run_id <= UINT64_MAX:
            return _decoded(cls, robot=robot, publisher=publisher, sequence=sequence, run_id=run_id)
        return cls(robot=robot, publisher=publisher, sequence=sequence, run_id=run_id)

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
    _ARRAYS_BY_HAND: ClassVar[bool] = False  # encode writes the packed arrays from memory, decode takes them from the payload
    _BY_HAND: ClassVar[_ArraysByHand | None]  # the decoder that takes them
    header: Header

    def __post_init__(self) -> None:
        if not isinstance(self.header, Header):
            raise ProtocolError(f"{type(self).__name__}.header: expected a Header, got {type(self.header).__name__}")
        self.__dict__.update(self._LAYOUT.checked(self))  # one update: fields are frozen, and a State comes every 1 ms

    @classmethod
    def fast(cls, header: Header, **fields: Any) -> Self:
        """``cls(header=header, **fields)``, sooner when the message is flat (State, Command, Clock, Throw) and
        ``fields`` gives every field in the form the constructor leaves it (plain ints in range, float64
        arrays of the right shape): the same message, or the same ProtocolError for a NaN. Anything
        else goes through the constructor, which converts or says what is wrong (see _Layout.as_given)."""
        if type(header) is Header and (values := cls._LAYOUT.as_given(fields)) is not None:
            return _decoded(cls, header=header, **values)
        return cls(header=header, **fields)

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
        if cls._BY_HAND is not None and (message := cls._BY_HAND.decode(cls, data)) is not None:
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
        return cls._read(message)

    @classmethod
    def _read(cls, message: Any, arrays: Mapping[str, np.ndarray] | None = None) -> Self:
        """The message from a parsed protobuf ``message``, header first (later errors would mislead);
        ``arrays``: its variable arrays, if taken from the payload by hand (:class:`_ArraysByHand`)."""
        header = _header_from_pb(cls, message)
        return _decoded(cls, header=header, **cls._LAYOUT.read(message, arrays))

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


_HEADER_FIELDS: Final = ("schema_version", "type", "sequence", "robot", "publisher", "run_id")
"""tloc.v1.Header's fields, numbered 1-6 in this order. Unlike the messages' fields, the header's are
written and read by hand (``_fill_header``, ``_header_from_pb``, the canonical codec, ``header_tail``):
a field added to or moved in the .proto must fail here, at import, not be dropped on the wire."""


def check_header_fields(descriptor: Any) -> None:
    """Raise TypeError unless the Header ``descriptor`` has exactly :data:`_HEADER_FIELDS`, numbered 1-6."""
    fields = [(f.name, f.number) for f in descriptor.fields]
    expected = [(name, i) for i, name in enumerate(_HEADER_FIELDS, 1)]
    if fields != expected:
        raise TypeError(f"{descriptor.full_name} has fields {fields}; protocol/messages.py handles {expected} "
                        f"by hand: update both")


def check_header_field(descriptor: Any) -> None:
    """Raise TypeError unless the message ``descriptor`` has ``Header header = 15`` as its last field."""
    header = descriptor.fields_by_name.get("header")
    last = max(f.number for f in descriptor.fields)
    if header is None or header.message_type is None or header.message_type.full_name != "tloc.v1.Header" \
            or header.number != _HEADER_NUMBER or last != _HEADER_NUMBER:
        raise TypeError(f"{descriptor.full_name}: expected `Header header = {_HEADER_NUMBER};` as its last field "
                        f"(header_tail and the canonical codec rely on it), got fields "
                        f"{[(f.name, f.number) for f in descriptor.fields]}")


check_header_fields(pb.Header.DESCRIPTOR)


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


@_wire_layout(derived={"horizon": Integer(0, UINT32_MAX)})  # bounded by _shapes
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

    @staticmethod
    def _rules(values: dict[str, Any]) -> None:
        """Without an intercept there is no T and no m_eff: both 0, as the .proto says."""
        if not values["playable"]:
            for name in ("hit_time_ns", "effective_mass"):
                if values[name] != 0:
                    raise ProtocolError(f"BallEstimate.{name}: expected 0 unless playable, got {values[name]}")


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

    NORMAL_TOLERANCE: ClassVar = 1e-9
    """How far |n| may be from 1: the plant's normal is a difference divided by its norm (|n| − 1 ~ 1e-16)."""

    @staticmethod
    def _rules(values: dict[str, Any]) -> None:
        """n is a unit vector: the impulse j n and every reader's projections onto n assume it."""
        norm = math.hypot(*values["normal"])
        if not abs(norm - 1.0) <= Impact.NORMAL_TOLERANCE:
            raise ProtocolError(f"Impact.normal: expected a unit vector (|n| = 1 within {Impact.NORMAL_TOLERANCE:g}), "
                                f"got |n| = {norm!r}")


MESSAGE_TYPES: Final[tuple[type[Message], ...]] = (State, Command, GainSchedule, Goal, Disturbance, Clock, Status,
                                                    Throw, BallObservation, BallEstimate, Impact)
"""Every message class, in tloc.v1.MessageType order."""
