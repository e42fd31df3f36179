"""How tloc recordings are laid out in MCAP, and a reader that survives a crashed recorder.

Shared by the recorder (which writes), replay, the tests and the benchmarks
(which read). The layout:

* one channel per Zenoh key, channel topic = the key (``tloc/doggy/state``),
  message encoding ``protobuf``; schema name = the protobuf full type
  (``tloc.v1.State``), schema encoding ``protobuf``, schema data = the
  message class's ``file_descriptor_set()``;
* message data = the payload exactly as it came off the bus;
* log_time = receive time (Unix ns); publish_time = the message's sim time
  [ns] (:func:`sim_time_ns`), or the log time for messages that carry none;
  sequence = the header's sequence mod 2**32 (MCAP's field is 32-bit; the
  full 64-bit value is in the payload's header);
* payloads that fail to decode go to ``<key>/rejected``, schema-less;
* run metadata in one MCAP metadata record named ``tloc.run``.

:class:`RecordingFile` reads front to back without the summary (MCAP's index at
the end of the file), so a recording whose recorder was killed reads up to
its last complete chunk.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import zstandard
from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Footer, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

from protocol import keys
from protocol.messages import Clock, Command, GainSchedule, Message, State, Status
from tloc_core.params import default_parameters

__all__ = [
    "TICK_NS",
    "RUN_METADATA",
    "REJECTED_SUFFIX",
    "REJECTED_ENCODING",
    "MCAP_SEQUENCE_MODULUS",
    "sim_time_ns",
    "topic_suffix",
    "reroot",
    "NotMcapError",
    "RecordedMessage",
    "RecordingFile",
]

TICK_NS: Final = default_parameters().timing.firmware_period_ns
"""One firmware tick [ns] (1 ms)."""

RUN_METADATA: Final = "tloc.run"
"""Name of the metadata record with scenario, robot, parameters, git revision and versions."""

REJECTED_SUFFIX: Final = "/rejected"
"""Channel topic suffix for payloads that failed to decode: ``tloc/doggy/state/rejected``."""

REJECTED_ENCODING: Final = "application/octet-stream"
"""Message encoding of the schema-less rejected channels: raw bytes, as received."""

MCAP_SEQUENCE_MODULUS: Final = 2**32

# What a damaged or cut-short file raises while being read record by record:
# mcap's own errors (EndOfFile, bad lengths), CRC mismatches (ValueError),
# short struct reads, and the decompressors' errors (lz4 raises RuntimeError).
_READ_ERRORS: Final = (McapError, ValueError, struct.error, EOFError, RuntimeError, zstandard.ZstdError)


def sim_time_ns(message: Message) -> int | None:
    """The sim time [ns] a message belongs to, or None if it carries none.

    State, Clock, Status: their sim_time_ns; Command: its tick; GainSchedule:
    its first tick (the tick it was computed for, plus the latency). A Goal's
    T and a Disturbance's start say when something should happen, not when
    the message was sent, so they have none.
    """
    if isinstance(message, (State, Clock, Status)):
        return message.sim_time_ns
    if isinstance(message, Command):
        return message.tick * TICK_NS
    if isinstance(message, GainSchedule):
        return message.first_tick * TICK_NS
    return None


def topic_suffix(key: str) -> str:
    """What follows the robot in a key: ``tloc/doggy/status/plant`` -> ``status/plant``."""
    parts = key.split("/", 2)
    return parts[2] if len(parts) == 3 else ""


def reroot(key: str, robot: str) -> str:
    """The same key for another robot: ``tloc/doggy/state`` -> ``tloc/<robot>/state``."""
    return f"{keys.PREFIX}/{keys.validate_name(robot)}/{topic_suffix(key)}"


class NotMcapError(Exception):
    """The file does not start with MCAP's magic bytes (or cannot be opened)."""


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording, in file order.

    Attributes:
        key: the channel topic, i.e. the Zenoh key it came on.
        schema_name: protobuf full type, "" on rejected channels.
        log_time: receive time [Unix ns].
        publish_time: sim time [ns], or the log time for messages without one.
        sequence: the header's sequence mod 2**32 (0 on rejected channels).
        data: the payload as it was on the bus.
    """

    key: str
    schema_name: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes

    @property
    def rejected(self) -> bool:
        return self.key.endswith(REJECTED_SUFFIX)


class RecordingFile:
    """A recording read front to back, record by record, without its summary.

    ``messages()`` yields every message up to the end of the file or the
    first damaged record; afterwards ``complete`` says whether MCAP's footer
    was reached and ``problem`` what stopped the reading otherwise. Metadata
    records seen on the way land in ``metadata`` (name -> key/value dict).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        """Raise NotMcapError unless ``path`` is a readable file starting with MCAP's magic."""
        self.path = Path(path)
        self.metadata: dict[str, dict[str, str]] = {}
        self.complete = False
        self.problem = ""
        try:
            with self.path.open("rb") as f:
                StreamReader(f).records.__next__()  # reads the magic and the header record
        except OSError as error:
            raise NotMcapError(f"{self.path}: cannot read it: {error.strerror or error}") from None
        except InvalidMagic as error:
            raise NotMcapError(f"{self.path}: not an MCAP file ({error})") from None
        except _READ_ERRORS as error:
            raise NotMcapError(f"{self.path}: expected an MCAP file, got {self.path.stat().st_size} bytes "
                               f"that end before MCAP's header ({type(error).__name__})") from None

    def messages(self) -> Iterator[RecordedMessage]:
        """Every message in file order (re-reads the file on every call)."""
        self.complete, self.problem = False, ""
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        with self.path.open("rb") as f:
            records = StreamReader(f).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    self.complete = True
                    return
                except _READ_ERRORS as error:
                    self.problem = self._describe_end(f.tell(), error)
                    return
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    self.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, McapMessage):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        self.problem = f"message on channel {record.channel_id} that was never defined"
                        return
                    schema = schemas.get(channel.schema_id)
                    yield RecordedMessage(channel.topic, schema.name if schema else "", record.log_time,
                                          record.publish_time, record.sequence, bytes(record.data))
                elif isinstance(record, Footer):
                    self.complete = True

    def _describe_end(self, position: int, error: Exception) -> str:
        size = self.path.stat().st_size
        if position >= size:
            return (f"the file ends at byte {size} without MCAP's footer: cut short (recorder killed?); "
                    f"read up to its last complete record")
        return f"unreadable from about byte {position} of {size}: {type(error).__name__}: {error}"
