"""The recorder node: every message of one robot into an MCAP file, byte for byte.

    python -m nodes.recorder [--scenario NAME] [--out DIR | --file PATH] [--compression zstd|lz4|none]

Subscribes to tloc/<robot>/** and writes each payload exactly as received
into recordings/<UTC time>-<scenario>.mcap (an existing file is never
overwritten: -1, -2, … is added), one channel per key; the layout is in
nodes/logs/mcap_file.py. Payloads that fail to decode, or whose header names
another robot than the key or another run, go to "<key>/rejected". Payloads
that do not end with the run's id (other runs, junk: see
nodes/bus/transport.py) are dropped before they are queued and counted as
``foreign.<topic>``: a flood of them costs a test of a few bytes each.

Readiness: once the file is open and the subscription is up, it prints
"recording to <path>" on stdout and declares its liveliness token
tloc/<robot>/alive/<run id>/recorder. Chunks are closed and flushed at least every
0.5 s, so a recorder killed with SIGKILL leaves a file that reads back up to
its last flushed chunk (nodes.logs.mcap_file.RecordingFile); SIGTERM or SIGINT finishes
the file with its summary and index. Status with per-topic counters goes to
tloc/<robot>/status/recorder about once a second (and is recorded too).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import importlib.metadata
import importlib.resources
import itertools
import logging
import platform
import queue
import signal
import subprocess
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import BinaryIO, Final

import zenoh
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from nodes.bus.node import (
    STOP_SIGNALS,
    NodeHealth,
    StopRequested,
    deferred_stop,
    install_stop_handler,
    node_parser,
    parse_run_node_args,
    setup_logging,
    status_message,
)
from nodes.bus.transport import Transport
from nodes.logs.mcap_file import (
    MCAP_SEQUENCE_MODULUS,
    REJECTED_ENCODING,
    REJECTED_SUFFIX,
    RUN_METADATA,
    sim_time_ns,
    topic_suffix,
)
from protocol import keys
from protocol.messages import MESSAGE_ENCODING, SCHEMA_ENCODING, SCHEMA_VERSION, Message, NodeState, ProtocolError, header_tail

log = logging.getLogger("tloc.recorder")

NODE: Final = "recorder"
ROOT: Final = Path(__file__).resolve().parent.parent
DEFAULT_DIR: Final = ROOT / "recordings"

CHUNK_BYTES: Final = 1 << 20  # mcap closes a chunk once it holds more than this (uncompressed)
FLUSH_INTERVAL_S: Final = 0.5  # ... and we close it at the latest this long after its first message
STATUS_INTERVAL_S: Final = 1.0
BATCH: Final = 1000  # messages taken from the inbox per loop turn, between flush and status checks
COMPRESSION: Final = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
INBOX_LIMIT: Final = 500_000
"""Payloads waiting to be written at most (a run publishes ~2 000 a second at real time: minutes of
them): beyond, they are dropped and counted ("overflow.<topic>"), so that a recorder that cannot
keep up does not exhaust memory."""

Inbox = queue.SimpleQueue  # of (key, payload, receive time [Unix ns])


class McapRecorder:
    """The recorder without the bus: raw payloads in, MCAP records out.

    Attributes:
        health: counters for Status: totals and per topic suffix
            ("state.messages", "state.bytes", "status/plant.rejected", …), and ``unwritten``: messages
            received but not in the file (a write failed, or they came after the shutdown drain).
        sim_time_ns: the latest sim time seen [ns].
        failed: why the file cannot be written any more ("" while it can). The first OSError (a full
            disk, a vanished directory) ends the writing; the node stays up, says FAILED on Status and
            counts what it could not write, so that launch can say what happened to the recording.
    """

    def __init__(self, stream: BinaryIO, *, compression: CompressionType = CompressionType.ZSTD,
                 metadata: dict[str, str] | None = None, chunk_bytes: int = CHUNK_BYTES,
                 flush_interval_s: float = FLUSH_INTERVAL_S, clock: Callable[[], float] = time.monotonic,
                 run_id: int = 0) -> None:
        """Start the file (header, then ``metadata`` as a "tloc.run" record) and flush it to the OS.

        ``run_id``: messages of another run go to the rejected channels (0: any run is recorded)."""
        self.health = NodeHealth(NODE)
        self.run_id = run_id
        self.sim_time_ns = 0
        self.failed = ""
        self._name = str(getattr(stream, "name", "the recording"))
        self._writer = Writer(stream, chunk_size=chunk_bytes, compression=compression)
        self._flush_interval_s = flush_interval_s
        self._clock = clock
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, tuple[int, type[Message] | None]] = {}
        self._robots: dict[str, str] = {}  # key -> the robot it names
        self._oldest_unflushed: float | None = None  # clock() when the open chunk got its first message
        self._writer.start(library=f"tloc nodes.recorder; {LIBRARY_IDENTIFIER}")
        self._writer.add_metadata(RUN_METADATA, metadata or {})
        self._writer.flush()

    def record(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Write one payload received on ``key`` at ``log_time_ns`` [Unix ns]; never raises on bad input,
        nor on a failed write (see ``failed``)."""
        if self.failed:
            self.health.counters["unwritten"] += 1
            return
        try:
            self._record(key, payload, log_time_ns)
        except OSError as error:
            self._fail(error)
            self.health.counters["unwritten"] += 1

    def _record(self, key: str, payload: bytes, log_time_ns: int) -> None:
        channel, cls = self._channel(key)
        message = self._check(key, _decode(cls, payload)) if cls is not None else "not a tloc key"
        suffix = topic_suffix(key) or key
        c = self.health.counters
        if isinstance(message, str):
            channel, _ = self._rejected_channel(key)
            self._write(channel, payload, log_time_ns, log_time_ns, 0)
            c["rejected"] += 1
            c[f"{suffix}.rejected"] += 1
            self.health.last_error = f"{key}: {message}"
            return
        sim = sim_time_ns(message)
        if sim is not None:
            self.sim_time_ns = max(self.sim_time_ns, sim)
        self._write(channel, payload, log_time_ns, log_time_ns if sim is None else sim,
                    message.header.sequence % MCAP_SEQUENCE_MODULUS)
        c["messages"] += 1
        c["bytes"] += len(payload)
        c[f"{suffix}.messages"] += 1
        c[f"{suffix}.bytes"] += len(payload)

    def _check(self, key: str, message: Message | str) -> Message | str:
        """The decoded message if its header names the key's robot and this run, else why not."""
        if isinstance(message, str):
            return message
        header = message.header
        if header.robot != self._robots[key]:
            return f"Header.robot: expected {self._robots[key]!r}, the robot of the key, got {header.robot!r}"
        if self.run_id and header.run_id != self.run_id:
            return f"Header.run_id: expected this run's {self.run_id}, got {header.run_id}"
        return message

    def maybe_flush(self) -> bool:
        """Close and flush the open chunk if its first message is FLUSH_INTERVAL_S old; True if it did."""
        if self.failed or self._oldest_unflushed is None or self._clock() - self._oldest_unflushed < self._flush_interval_s:
            return False
        try:
            self._writer.flush()
        except OSError as error:
            self._fail(error)
            return False
        self._oldest_unflushed = None
        self.health.counters["flushes"] += 1
        return True

    def finish(self) -> None:
        """Write the last chunk, the summary and the index (the stream stays open); after a failed write,
        nothing (the file ends at its last complete chunk)."""
        if self.failed:
            return
        try:
            self._writer.finish()
        except OSError as error:
            self._fail(error)
        self._oldest_unflushed = None

    def _fail(self, error: OSError) -> None:
        """The first failed write: from here on messages are counted as unwritten, not written."""
        self.failed = f"cannot write the recording {self._name}: {error.strerror or error}"
        self.health.state = NodeState.FAILED
        self.health.error(log, f"{self.failed}; it ends at its last complete chunk, later messages are counted "
                               "as unwritten", "write_errors")

    def _write(self, channel: int, payload: bytes, log_time: int, publish_time: int, sequence: int) -> None:
        if self._oldest_unflushed is None:
            self._oldest_unflushed = self._clock()
        self._writer.add_message(channel, log_time=log_time, data=payload, publish_time=publish_time,
                                 sequence=sequence)

    def _channel(self, key: str) -> tuple[int, type[Message] | None]:
        """The channel of a key and the message class it carries (None: not a tloc key, rejected channel)."""
        known = self._channels.get(key)
        if known is not None:
            return known
        try:
            topic = keys.parse_key(key)
        except ProtocolError:
            return self._rejected_channel(key)
        cls = topic.message_class
        self._robots[key] = topic.robot
        schema = self._schemas.get(cls)
        if schema is None:
            schema = self._schemas[cls] = self._writer.register_schema(
                cls.protobuf_type(), SCHEMA_ENCODING, cls.file_descriptor_set())
        known = self._channels[key] = (self._writer.register_channel(key, MESSAGE_ENCODING, schema), cls)
        return known

    def _rejected_channel(self, key: str) -> tuple[int, None]:
        topic = key + REJECTED_SUFFIX
        known = self._channels.get(topic)
        if known is None:
            known = self._channels[topic] = (self._writer.register_channel(topic, REJECTED_ENCODING, 0), None)
        return known  # type: ignore[return-value]


def _decode(cls: type[Message], payload: bytes) -> Message | str:
    """The decoded message, or why it is not one."""
    try:
        return cls.decode(payload)
    except Exception as error:  # noqa: BLE001  anything a payload makes decoding raise is bad input, not our bug
        return f"{type(error).__name__}: {error}"


# ------------------------------------------------------------------ the file

def default_path(out_dir: Path, scenario: str, now: _dt.datetime | None = None) -> Path:
    """``<out_dir>/<UTC time>-<scenario>.mcap``, the time stamped as launch stamps its log directory."""
    stamp = (now or _dt.datetime.now(_dt.UTC)).strftime("%Y%m%dT%H%M%SZ")
    return out_dir / f"{stamp}-{keys.validate_name(scenario, 'scenario')}.mcap"


def create_file(path: Path) -> tuple[Path, BinaryIO]:
    """Create ``path``, or ``<stem>-1<suffix>``, ``-2``, … if it exists: never overwrite a recording."""
    path.parent.mkdir(parents=True, exist_ok=True)
    for n in itertools.count():
        candidate = path if n == 0 else path.with_name(f"{path.stem}-{n}{path.suffix}")
        try:
            return candidate.resolve(), candidate.open("xb")  # exclusive: no race with another recorder
        except FileExistsError:
            continue
    raise AssertionError("unreachable")


def run_metadata(scenario: str, robot: str, compression: str, run_id: int = 0) -> dict[str, str]:
    """The "tloc.run" record: what ran, on what code, with which parameters and library versions."""
    return {
        "scenario": scenario,
        "robot": robot,
        "run_id": str(run_id),
        "parameters": importlib.resources.files("tloc_core").joinpath("data/doggy.toml").read_text(),
        "git_revision": _git_revision(),
        "python": platform.python_version(),
        **{name: _version(dist) for name, dist in
           (("numpy", "numpy"), ("zenoh", "eclipse-zenoh"), ("mcap", "mcap"), ("protobuf", "protobuf"))},
        "protocol_schema_version": str(SCHEMA_VERSION),
        "start_time": _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"),
        "compression": compression,
    }


def _git_revision() -> str:
    try:
        done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return done.stdout.strip() if done.returncode == 0 and done.stdout.strip() else "unknown"


def _version(distribution: str) -> str:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


# ------------------------------------------------------------------- the loop

def enqueue(inbox: Inbox, tail: bytes, dropped: dict[str, int], sample: zenoh.Sample) -> None:
    """The subscriber callback, on Zenoh's thread: queue a payload of this run (it ends with ``tail``)
    for the loop; count in ``dropped`` (the transport's counters, on Status) the others and what
    a full inbox cannot take."""
    payload = sample.payload.to_bytes()
    if payload.endswith(tail) and inbox.qsize() < INBOX_LIMIT:
        inbox.put((str(sample.key_expr), payload, time.time_ns()))
        return
    why = "foreign" if not payload.endswith(tail) else "overflow"
    counter = f"{why}.{topic_suffix(str(sample.key_expr)).split('/')[0] or 'other'}"  # status/*: one counter
    dropped[counter] = dropped.get(counter, 0) + 1


def take(inbox: Inbox, timeout_s: float, limit: int = BATCH) -> list[tuple[str, bytes, int]]:
    """Up to ``limit`` inbox items: wait up to ``timeout_s`` [s] for the first, take the rest if already there."""
    try:
        batch = [inbox.get(timeout=timeout_s)]
    except queue.Empty:
        return []
    while len(batch) < limit:
        try:
            batch.append(inbox.get_nowait())
        except queue.Empty:
            break
    return batch


def record_batch(recorder: McapRecorder, batch: list[tuple[str, bytes, int]], backlog: int) -> None:
    """Record a batch and note how far behind the recorder is (lag [ms] of its oldest message, backlog)."""
    for key, payload, log_time_ns in batch:
        recorder.record(key, payload, log_time_ns)
    c = recorder.health.counters
    if batch:
        c["lag_ms_max"] = max(c["lag_ms_max"], (time.time_ns() - batch[0][2]) // 1_000_000)
    c["backlog_max"] = max(c["backlog_max"], backlog + len(batch))


def publish_status(recorder: McapRecorder, transport: Transport) -> None:
    transport.publish("status", status_message(recorder.health, transport.header("status"), recorder.sim_time_ns))


def run(recorder: McapRecorder, inbox: Inbox, transport: Transport) -> None:
    """Record until StopRequested: batches from the inbox, time-bounded chunks, Status every STATUS_INTERVAL_S."""
    last_status = time.monotonic()
    while True:
        with deferred_stop():  # the wait too: a signal between get() and the batch would drop a message
            batch = take(inbox, timeout_s=0.05)
            record_batch(recorder, batch, inbox.qsize())
            recorder.maybe_flush()
            if time.monotonic() - last_status >= STATUS_INTERVAL_S:
                last_status = time.monotonic()
                publish_status(recorder, transport)


def drain(recorder: McapRecorder, inbox: Inbox, quiet_s: float = 0.2, limit_s: float = 2.0) -> None:
    """Record what is still arriving until nothing came for ``quiet_s`` [s] (at most ``limit_s``)."""
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        batch = take(inbox, timeout_s=quiet_s)
        if not batch:
            return
        record_batch(recorder, batch, inbox.qsize())


def shut_down(recorder: McapRecorder | None, inbox: Inbox, transport: Transport,
              subscriber: zenoh.Subscriber | None, *, limit_s: float = 2.0) -> None:
    """Stopping: final Status (recorded too), what is in flight, then the summary; the file stays valid.

    Each of the two drains gives up after ``limit_s`` [s]; what is still in the inbox then is counted as
    unwritten, logged, and reported on one more Status (not recorded: the subscription is gone), which
    launch prints.
    """
    for s in STOP_SIGNALS:  # a second Ctrl-C must not cut the summary in half; launch SIGKILLs if it takes too long
        signal.signal(s, signal.SIG_IGN)
    try:
        if recorder is not None:
            if recorder.health.state != NodeState.FAILED:
                recorder.health.state = NodeState.STOPPED
            publish_status(recorder, transport)
            drain(recorder, inbox, limit_s=limit_s)
        if subscriber is not None:
            subscriber.undeclare()
        if recorder is not None:
            drain(recorder, inbox, quiet_s=0.0, limit_s=limit_s)
            c = recorder.health.counters
            if left := inbox.qsize():
                c["unwritten"] += left
                recorder.health.error(log, f"{left} messages still arrived when the shutdown drain gave up after "
                                           f"{limit_s:g} s + {limit_s:g} s: not written", "drain_timeouts")
            recorder.finish()
            log.info("finished: %d messages, %d bytes, %d rejected, %d unwritten", c["messages"], c["bytes"],
                     c["rejected"], c["unwritten"])
            publish_status(recorder, transport)
    finally:
        transport.close()


def main(argv: list[str] | None = None) -> int:
    parser = node_parser("python -m nodes.recorder", __doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="run", help="scenario name, for the file name and the metadata (default: %(default)s)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--out", type=Path, default=DEFAULT_DIR, metavar="DIR",
                       help="directory for <UTC time>-<scenario>.mcap (default: recordings/ of this checkout)")
    where.add_argument("--file", type=Path, metavar="PATH", help="record into PATH (a suffix is added if it exists)")
    parser.add_argument("--compression", default="zstd", choices=sorted(COMPRESSION), help="chunk compression (default: %(default)s)")
    args = parse_run_node_args(parser, argv)
    try:
        keys.validate_name(args.scenario, "--scenario")
    except ProtocolError as error:
        parser.error(str(error))
    setup_logging(NODE, args.log_level)
    from nodes.bus.transport import ZenohTransport, bus_config_from_args

    install_stop_handler()
    config = bus_config_from_args(args)
    transport = ZenohTransport(config, NODE)
    inbox: Inbox = queue.SimpleQueue()
    recorder: McapRecorder | None = None
    subscriber = None
    stream: BinaryIO | None = None
    try:
        with deferred_stop():
            try:
                path, stream = create_file(args.file or default_path(args.out, args.scenario))
                recorder = McapRecorder(stream, compression=COMPRESSION[args.compression], run_id=config.run_id,
                                        metadata=run_metadata(args.scenario, config.robot, args.compression, config.run_id))
            except OSError as error:
                log.error("cannot create the recording: expected a writable file, got %s", error)
                return 1
        # Zenoh's threads call this: enqueue and return, the loop does the work.
        subscriber = transport.session.declare_subscriber(keys.all_topics(config.robot), partial(
            enqueue, inbox, header_tail(config.run_id), transport.counters))
        print(f"recording to {path}", flush=True)
        log.info("recording %s into %s (%s)", keys.all_topics(config.robot), path, args.compression)
        recorder.health.state = NodeState.RUNNING
        transport.announce()
        publish_status(recorder, transport)
        run(recorder, inbox, transport)
    except StopRequested as stop:
        log.info("stopping (%s)", stop)
    finally:
        shut_down(recorder, inbox, transport, subscriber)
        if stream is not None:
            with contextlib.suppress(OSError):  # what a failed write left in the buffer cannot be written either
                stream.close()
    return 1 if recorder is None or recorder.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
