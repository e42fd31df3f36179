"""How nodes talk: a Zenoh transport for the real stack and an in-memory one for tests.

A node's loop is: ``event = transport.receive(timeout)``, ``state, outputs =
step(state, event)``, ``transport.publish(topic, message)`` for each output.
The transport turns bytes into validated messages and back; the node logic
never sees Zenoh.

Zenoh specifics, and why:

* peer mode with explicit endpoints and multicast scouting off: nodes find
  each other only through the configured ``listen``/``connect`` endpoints
  (gossip then completes the mesh), so two stacks on one machine, or a
  test, never join each other by accident;
* publisher QoS per topic from :data:`protocol.keys.QOS` (control topics:
  reliable, congestion control BLOCK, express, real-time priority);
* every message carries the run id launch drew for the run; a node with a
  run id keeps only its run's messages. The check is the subscriber
  callback's first step and costs a few ns, without parsing: a canonical
  payload ends with its run id (:func:`protocol.messages.header_tail`).
  Messages of other runs (a replay, a second stack, an old process, junk) are
  dropped there and counted (``foreign.<topic>`` on Status, logged at most
  once a second), so no flood of them can reach the node's loop;
* subscriber callbacks only copy the payload into the node's inbox (a
  thread-safe queue): they never block and never call Zenoh; the node's own
  loop decodes and steps. The inbox holds at most :data:`INBOX_LIMIT`
  messages per topic: what comes on a full topic is dropped and counted
  (``overflow.<topic>``), so a flood on one topic cannot grow memory without
  bound or delay the others; decoding checks the header's robot against the
  key's and the run id. A *deferred* topic's payloads wait outside the inbox
  until the node asks for them (the realtime firmware's gain schedules, taken
  in right after a Command). A node that needs only some messages of a
  1 kHz topic (launch without a recorder: the states of goal ticks) gives a *gate*:
  the callback parses the protobuf and asks the gate, and only what it
  wants (and whatever does not parse as ours) reaches the inbox, so the
  node is not woken a thousand times a second for nothing;
* each node declares a liveliness token ``tloc/<robot>/alive/<run id>/<node>/<instance>``
  once it is ready (instance: host and PID); watchers see PeerAlive / PeerLost
  events of their run's nodes only (a tool without a run, of every run): a node
  of another run on the same robot name that comes or goes is not a peer coming
  or going. One node per role per run: a plant, firmware, optimiser or goal
  node whose role's token already exists refuses to start (:class:`DuplicateRole`),
  and launch fails a run in which a role shows two instances.
"""

from __future__ import annotations

import abc
import argparse
import collections
import dataclasses
import json
import logging
import os
import queue
import re
import signal
import socket
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import zenoh

from nodes.bus import stop
from nodes.bus.addresses import default_listen
from nodes.bus.trace import Trace, trace_from_env
from protocol import keys
from protocol.messages import UINT64_MAX, Header, Message, ProtocolError, header_tail

__all__ = [
    "BusConfig",
    "Received",
    "Rejected",
    "PeerAlive",
    "PeerLost",
    "Event",
    "Transport",
    "ZenohTransport",
    "MemoryBus",
    "alive_key",
    "instance_name",
    "UNIQUE_ROLES",
    "DuplicateRole",
    "add_bus_arguments",
    "check_endpoint",
    "check_zenoh_config",
    "argument_type",
    "ROBOT_NAME",
    "LISTEN_ENDPOINT",
    "CONNECT_ENDPOINT",
    "ZENOH_CONFIG",
    "bus_config_from_args",
]

log = logging.getLogger("tloc.transport")

INBOX_LIMIT = 10_000
"""Messages per topic a node's inbox holds at most. A lockstep node has one or two of a topic
waiting, a realtime one a few; the limit only bounds what a flood can make it hold."""
DROP_LOG_PERIOD_S = 1.0
"""Dropped messages (other runs, full inbox) are logged in one line at most this often."""

UNIQUE_ROLES = ("plant", "firmware", "optimiser", "goal")
"""Roles of which a robot's bus holds at most one node: two of them would both command, or both plan."""


MESH_SETTLE_S = 1.0
"""How long after opening its session a node of a unique role waits before it checks that its role is free."""


class DuplicateRole(RuntimeError):
    """This node's role is already on the bus."""


def instance_name() -> str:
    """This process, for liveliness tokens and error messages: ``<host>-<pid>``."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "_", socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


def alive_key(robot: str, node: str, run_id: int | None = 0, instance: str = "*") -> str:
    """Liveliness token of a node of a run: ``tloc/<robot>/alive/<run id>/<node>/<instance>`` (node or instance
    ``*``: any; run_id None: every run)."""
    keys.validate_name(robot)
    if node != "*":
        keys.validate_name(node, "node name")
    if run_id is not None:
        header_tail(run_id)  # raises unless a uint64
    return f"{keys.PREFIX}/{robot}/alive/{'*' if run_id is None else run_id}/{node}/{instance}"


def _alive_parts(key: str) -> tuple[str, str]:
    """(node, instance) of a liveliness key ``tloc/<robot>/alive/<run id>/<node>/<instance>``."""
    parts = key.split("/")
    return parts[4] if len(parts) > 4 else "", parts[5] if len(parts) > 5 else ""


# ------------------------------------------------------------------ events

@dataclass(frozen=True)
class Received:
    """A decoded, validated message from ``topic`` (a suffix such as "state")."""

    topic: str
    message: Message
    receive_ns: int = 0


@dataclass(frozen=True)
class Rejected:
    """A payload that failed to decode or validate; the node counts and logs it."""

    topic: str
    error: str


@dataclass(frozen=True)
class PeerAlive:
    node: str
    instance: str = field(default="", compare=False)


@dataclass(frozen=True)
class PeerLost:
    node: str
    instance: str = field(default="", compare=False)


Event = Received | Rejected | PeerAlive | PeerLost


# ------------------------------------------------------------------ config

@dataclass(frozen=True)
class BusConfig:
    """Where a node's Zenoh session listens and whom it connects to.

    Attributes:
        robot: robot name: every key is under ``tloc/<robot>/``.
        listen: endpoints to listen on (``tcp/127.0.0.1:0``: any free loopback port).
        connect: endpoints of peers (or a router) to connect to.
        config_file: a Zenoh JSON5 configuration to start from (endpoints above are added); without
            one, Zenoh's shared-memory transport optimisation is off (see ``zenoh_config``).
        follow_launch: end this process (SIGTERM, as launch stops the nodes it starts) when launch's
            liveliness token goes: a node that joined a run from another host ends with the run.
        run_id: the run this process belongs to: its messages carry it, and it keeps only messages
            that carry it. 0 = no run: a tool that follows whatever runs (nothing keeps its messages).
        client: a Zenoh client of the peers in ``connect`` (which route for it) instead of a peer: it links to
            them alone, not to every peer of the run, and listens nowhere. For what joins a running stack.
    """

    robot: str = "doggy"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    follow_launch: bool = False
    run_id: int = 0
    client: bool = False

    def __post_init__(self) -> None:
        keys.validate_name(self.robot)
        header_tail(self.run_id)  # raises on a run id that is not a uint64

    def zenoh_config(self) -> zenoh.Config:
        config = zenoh.Config.from_file(str(self.config_file)) if self.config_file else zenoh.Config()
        config.insert_json5("mode", json.dumps("client" if self.client else "peer"))
        config.insert_json5("scouting/multicast/enabled", "false")
        if not self.config_file:
            # Zenoh moves payloads over 3 kB (here: only gain schedules) through a shared-memory pool
            # that it creates on first use: the first two such puts on a link took 6-16 ms, the later
            # ones 0.3 ms, and every run paid it in its first two optimiser updates (~15 ms of
            # experiment a's ~190). Over TCP a 122 kB schedule takes ~0.8 ms every time. A config
            # file, if given, decides for itself.
            config.insert_json5("transport/shared_memory/transport_optimization/enabled", "false")
        # A DROP publisher waits this long for room in a full queue before it drops (Zenoh's default: 1 ms,
        # which held a realtime plant whose firmware was stopped to ~500 ticks/s).
        config.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", "50")
        if self.listen and not self.client:
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        return config

    def as_args(self) -> list[str]:
        """Command-line arguments that rebuild this configuration in a child process."""
        args = ["--robot", self.robot]
        for endpoint in self.listen:
            args += ["--listen", endpoint]
        for endpoint in self.connect:
            args += ["--connect", endpoint]
        if self.config_file:
            args += ["--zenoh-config", str(self.config_file)]
        if self.run_id:
            args += ["--run-id", str(self.run_id)]
        return args


def run_id_argument(text: str) -> int:
    """A --run-id value: an integer 0 <= id < 2**64 (decimal, or hex with 0x)."""
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer 0 <= id < 2**64, got {text!r}") from None
    if not 0 <= value <= UINT64_MAX:
        raise argparse.ArgumentTypeError(f"expected an integer 0 <= id < 2**64, got {text}")
    return value


_ENDPOINT = re.compile(r"(?P<proto>tcp|udp|tls|quic|ws)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(?P<port>[0-9]{1,5})"
                       r"(?:[?#].*)?")
_UNIX_ENDPOINT = re.compile(r"unixsock-stream/.+")


def check_endpoint(endpoint: str, *, listen: bool) -> str:
    """``endpoint`` if it is a Zenoh locator ``<proto>/<host>:<port>`` (or ``unixsock-stream/<path>``),
    else ValueError. Port 0 (any free one) only where it listens: a connection needs a real port."""
    match = _ENDPOINT.fullmatch(endpoint)
    if match is None:
        if _UNIX_ENDPOINT.fullmatch(endpoint):
            return endpoint
        raise ValueError(f"expected an endpoint <tcp|udp|tls|quic|ws>/<host>:<port> (e.g. tcp/127.0.0.1:7447) or "
                         f"unixsock-stream/<path>, got {endpoint!r}")
    port = int(match["port"])
    if not (0 if listen else 1) <= port <= 65535:
        raise ValueError(f"expected a port in {0 if listen else 1}..65535 in {endpoint!r}, got {port}")
    return endpoint


def check_zenoh_config(path: Path) -> Path:
    """``path`` if Zenoh reads it as a configuration, else ValueError saying why, on one line."""
    if not path.is_file():
        raise ValueError(f"expected a Zenoh JSON5 config file, got {str(path)!r}: "
                         f"{'a directory' if path.is_dir() else 'no such file'}")
    try:
        zenoh.Config.from_file(str(path))
    except Exception as error:  # noqa: BLE001  zenoh raises its own ZError for anything it cannot read
        reason = re.sub(r" at \S+\.rs:\d+\.?", "", " ".join(str(error).split()))  # without Zenoh's source locations
        raise ValueError(f"{path}: not a configuration Zenoh can read ({reason[:300]})") from None
    return path


def argument_type(check: Callable[[str], Any], name: str) -> Callable[[str], Any]:
    """An argparse ``type`` from a check that raises ValueError: its message becomes argparse's one-line error."""
    def convert(text: str) -> Any:
        try:
            return check(text)
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    convert.__name__ = name
    return convert


ROBOT_NAME = argument_type(keys.validate_name, "robot name")
LISTEN_ENDPOINT = argument_type(partial(check_endpoint, listen=True), "endpoint")
CONNECT_ENDPOINT = argument_type(partial(check_endpoint, listen=False), "endpoint")
ZENOH_CONFIG = argument_type(lambda text: check_zenoh_config(Path(text)), "Zenoh config")


DEFAULT_ROBOT = "doggy"


def add_bus_arguments(parser: argparse.ArgumentParser, *, robot_from_config: bool = False) -> None:
    """--robot, --listen, --connect, --zenoh-config. ``robot_from_config``: a node of a run, whose robot is
    the run configuration's (--robot then only checks it)."""
    group = parser.add_argument_group("bus (Eclipse Zenoh, peer mode, multicast scouting off)")
    if robot_from_config:
        group.add_argument("--robot", type=ROBOT_NAME, help="robot name; keys are tloc/<robot>/... (default: the run configuration's; "
                                           "given, it must be the configuration's)")
    else:
        group.add_argument("--robot", default=DEFAULT_ROBOT, type=ROBOT_NAME,
                           help="robot name; keys are tloc/<robot>/... (default: %(default)s)")
    group.add_argument("--listen", action="append", metavar="ENDPOINT", type=LISTEN_ENDPOINT,
                       help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; default: a free port on "
                            "loopback, or, when --connect names another host, on the interface that reaches it, so "
                            "that the other peers can connect back)")
    group.add_argument("--connect", action="append", metavar="ENDPOINT", type=CONNECT_ENDPOINT,
                       help="peer or router endpoint to connect to, e.g. tcp/192.168.1.5:7447 (repeatable)")
    group.add_argument("--zenoh-config", type=ZENOH_CONFIG, metavar="FILE", help="Zenoh JSON5 config file to start from")
    group.add_argument("--run-id", type=run_id_argument, default=0, metavar="ID",
                       help="the run (launch draws one per run and prints it): messages carry it, and only the "
                            "run's messages are kept (0: no run, follow any; default: %(default)s)")


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    return BusConfig(
        robot=args.robot or DEFAULT_ROBOT,
        listen=tuple(args.listen or default_listen(tuple(args.connect or ()))),
        connect=tuple(args.connect or ()),
        config_file=args.zenoh_config,
        run_id=args.run_id,
    )


# -------------------------------------------------------------- transports

class Transport(abc.ABC):
    """What a node loop needs from the bus."""

    robot: str
    node: str
    run_id: int

    def __init__(self, robot: str, node: str, run_id: int = 0, subscribe: Iterable[str] = ()) -> None:
        """``subscribe``: the topics whose messages this transport admits (see :meth:`_admit`)."""
        self.robot = keys.validate_name(robot)
        self.node = keys.validate_name(node, "node name")
        self.run_id = run_id
        self._tail = header_tail(run_id)
        self._sequence: dict[str, int] = {}
        self.published: dict[str, int] = {}
        self.counters: dict[str, int] = {}
        """What the bus dropped before the loop saw it, by "<why>.<topic>"; added to every Status this
        transport publishes. Written by the subscriber callbacks only (one Zenoh thread)."""
        self._queued: dict[str, int] = {}  # admitted per topic, by the callbacks ...
        self._taken: dict[str, int] = {}  # ... and taken by the loop: the difference is in the inbox
        self._drop_keys: dict[str, tuple[str, str, str]] = {}
        for topic in subscribe:
            self._queued[topic] = self._taken[topic] = 0
            self._drop_keys[topic] = (f"foreign.{topic}", f"overflow.{topic}", f"gated.{topic}")
        self._logged_drops: dict[str, int] = {}
        self._next_drop_log = 0.0
        self.trace: Trace | None = None
        """Per-message put and receive times, when tracing (nodes.bus.trace); None: off."""

    def header(self, topic: str) -> Header:
        """The next header for a message on ``topic``: sequence numbers count per publisher and topic."""
        n = self._sequence.get(topic, 0)
        self._sequence[topic] = n + 1
        return Header.fast(self.robot, self.node, n, self.run_id)

    def key(self, topic: str) -> str:
        return keys.status(self.robot, self.node) if topic == "status" else f"{keys.PREFIX}/{self.robot}/{topic}"

    def publish(self, topic: str, message: Message) -> None:
        if topic == "status" and self.counters:
            message = dataclasses.replace(message, counters={**message.counters, **self.counters})
        if self.trace is None:
            self._send(topic, message.encode())
        else:
            encoding = time.monotonic_ns()
            payload = message.encode()
            putting = time.monotonic_ns()
            self._send(topic, payload)
            self.trace.add(("put", topic, _tick_of(message), encoding, putting, time.monotonic_ns()))
        self.published[topic] = self.published.get(topic, 0) + 1

    def _admit(self, topic: str, payload: bytes) -> bool:
        """Whether a payload on ``topic`` may enter the inbox: it is of this run (or this transport
        follows any) and the topic's inbox is not full. Counts what it refuses; on the callback's thread."""
        foreign, overflow, _ = self._drop_keys[topic]
        if not payload.endswith(self._tail):
            self.counters[foreign] = self.counters.get(foreign, 0) + 1
            return False
        if self._queued[topic] - self._taken[topic] >= INBOX_LIMIT:
            self.counters[overflow] = self.counters.get(overflow, 0) + 1
            return False
        self._queued[topic] += 1
        return True

    def _event(self, topic: str, payload: bytes, receive_ns: int) -> Received | Rejected:
        """A payload the loop takes from the inbox, decoded and checked."""
        self._taken[topic] += 1
        if self.counters and time.monotonic() >= self._next_drop_log:
            self._log_drops()
        if self.trace is None:
            return _decode(topic, payload, receive_ns, robot=self.robot, run_id=self.run_id)
        taken = time.monotonic_ns()
        event = _decode(topic, payload, receive_ns, robot=self.robot, run_id=self.run_id)
        tick = _tick_of(event.message) if isinstance(event, Received) else -1
        self.trace.add(("recv", topic, tick, receive_ns, taken, time.monotonic_ns()))
        return event

    def _log_drops(self) -> None:
        """One line for what the bus dropped since the last one (at most every DROP_LOG_PERIOD_S)."""
        self._next_drop_log = time.monotonic() + DROP_LOG_PERIOD_S
        counts = dict(self.counters)  # one C-level copy: the callbacks may add keys meanwhile
        new = {key: n - self._logged_drops.get(key, 0) for key, n in counts.items() if n != self._logged_drops.get(key, 0)}
        self._logged_drops = counts
        dropped = {key: n for key, n in new.items() if not key.startswith("gated.")}
        if dropped:
            log.warning("%s dropped %d messages before decoding (foreign: of another run or none; overflow: inbox "
                        "full): %s", self.node, sum(dropped.values()), ", ".join(f"{k} {n}" for k, n in sorted(dropped.items())))

    def rehearsal_header(self, publisher: str) -> Header:
        """A header of this run for a made-up message from ``publisher`` (sequence 0, counting nothing): what a
        node's warm-up hands to :meth:`rehearse`."""
        return Header.fast(self.robot, publisher, 0, self.run_id)

    def rehearse(self, topic: str, message: Message) -> Received | Rejected:
        """The event ``message`` would be on arriving on ``topic``: encoded and decoded as on the wire, counting
        nothing. For a node to run its path once before it announces itself (see the firmware's warm-up)."""
        return _decode(topic, message.encode(), 0, robot=self.robot, run_id=self.run_id)

    @abc.abstractmethod
    def _send(self, topic: str, payload: bytes) -> None: ...

    @abc.abstractmethod
    def receive(self, timeout: float | None) -> Event | None:
        """The next event, or None after ``timeout`` seconds (None: wait for ever). A stop point
        (nodes.bus.stop): raises StopRequested if a stop was requested before or during the wait."""

    def deferred(self) -> list[Received | Rejected]:
        """The messages of the deferred topics (ZenohTransport's ``defer``) that came since the last call,
        decoded now; none on a transport without such topics."""
        return []

    def deferred_waiting(self) -> bool:
        """Whether ``deferred`` would return something (without decoding it)."""
        return False

    def announce(self) -> None:
        """Declare this node alive (after its warm-up, so that 'alive' means 'ready')."""

    def withdraw(self) -> None:
        """Undeclare this node's liveliness (announce's), keeping the session."""

    def close(self) -> None:
        pass


def _tick_of(message: Message) -> int:
    """The tick a message is about, for the trace: ``tick``, a gain schedule's ``first_tick``, else -1."""
    return getattr(message, "tick", getattr(message, "first_tick", -1))


def _decode(topic: str, payload: bytes, receive_ns: int, *, robot: str | None = None, run_id: int = 0) -> Received | Rejected:
    """The payload as a message of ``topic``, checked: its header names ``robot`` (the key's; None:
    any) and, unless ``run_id`` is 0, that run. Anything else is Rejected, saying why."""
    cls = keys.TOPIC_MESSAGES[topic]
    try:
        message = cls.decode(payload)
    except ProtocolError as error:
        return Rejected(topic, str(error))
    header = message.header
    if robot is not None and header.robot != robot:
        return Rejected(topic, f"{cls.__name__}.header.robot: expected {robot!r}, the robot of the key, got {header.robot!r}")
    if run_id and header.run_id != run_id:
        return Rejected(topic, f"{cls.__name__}.header.run_id: expected this run's {run_id}, got {header.run_id}")
    return Received(topic, message, receive_ns)


def gate_refuses(topic: str, payload: bytes, gate: Callable[[Any], bool]) -> bool:
    """Whether a gate drops ``payload``: only a well-formed message of ours (it parses as the topic's
    protobuf type, with our schema version and type) that the gate does not want.

    The gate sees the parsed protobuf message, not the validated dataclass:
    parsing costs a few µs where full decoding costs ten times that. Anything
    else (garbage, a wrong version) reaches the node's loop, which decodes,
    rejects and counts it; the contents of a dropped message (NaN, say) are
    not checked here, because this node never reads them: a node that does
    rejects them.
    """
    message = keys.TOPIC_MESSAGES[topic].parse_ours(payload)
    return message is not None and not gate(message)


_WAKE = ("", b"", None)
"""What the stop handler puts into a ZenohTransport's inbox: a receive blocked on it returns at once."""


def _end_with(sample: zenoh.Sample) -> None:
    """A followed liveliness token is gone: SIGTERM this process (on a Zenoh thread; Python handles the signal
    in the main thread, where the node's stop handler ends it cleanly)."""
    if sample.kind == zenoh.SampleKind.DELETE:
        os.kill(os.getpid(), signal.SIGTERM)


class ZenohTransport(Transport):
    """A node's Zenoh session: publishers per topic, subscribers feeding one inbox."""

    def __init__(
        self, config: BusConfig, node: str, *, subscribe: Iterable[str] = (), watch: bool = False, spin_s: float = 0.0,
        gates: Mapping[str, Callable[[Any], bool]] | None = None, realtime: bool = False, defer: Iterable[str] = (),
        publish: Iterable[str] = (),
    ) -> None:
        """``gates``: topic -> predicate on the parsed protobuf message; well-formed messages it
        refuses are dropped and counted in ``counters["gated.<topic>"]`` (see :func:`gate_refuses`).
        ``realtime``: the 1 kHz samples are dropped, not blocked, on a congested link
        (``protocol.keys.REALTIME_DROPPED``). ``defer``: subscribed topics whose messages wait, undecoded,
        outside the inbox until the node asks for them (:meth:`deferred`): they neither wake the loop
        nor hold up what comes after them. ``publish``: topics whose publishers are declared now rather than at
        their first message (see :meth:`_publisher`)."""
        super().__init__(config.robot, node, config.run_id, subscribe)
        self.config = config
        self.realtime = realtime
        # Waking a thread blocked on the inbox costs ~100 µs here; a node whose
        # reply is due within a few hundred µs may poll that long first. It
        # shortened a bare plant-firmware round trip from 0.86 to 0.55 ms but
        # not the full stack on two cores (the pollers starve the others), so
        # it is off by default (--spin-us).
        self.spin_s = spin_s
        gates = dict(gates or {})
        subscribe = tuple(subscribe)
        publish = tuple(publish)
        for option, topics in (("subscribe", (*subscribe, *gates)), ("publish", publish)):  # before the session opens:
            for topic in topics:  # nothing to close on a bad call
                if topic not in keys.TOPIC_MESSAGES:
                    raise ValueError(f"{option}: expected topics from {sorted(keys.TOPIC_MESSAGES)}, got {topic!r}")
        if unknown := set(gates) - set(subscribe):
            raise ValueError(f"gates: expected gates only for subscribed topics {sorted(subscribe)}, got {sorted(unknown)}")
        defer = frozenset(defer)
        if unknown := defer - set(subscribe) or defer & set(gates):
            raise ValueError(f"defer: expected ungated subscribed topics from {sorted(set(subscribe) - set(gates))}, "
                             f"got {sorted(unknown)}")
        self.session = zenoh.open(config.zenoh_config())
        self._opened = time.monotonic()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._later: queue.SimpleQueue = queue.SimpleQueue()  # the deferred topics' payloads
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers = []
        self._token = None
        self._unwake = stop.wake_on_stop(partial(self._inbox.put, _WAKE))  # SimpleQueue.put is safe in a signal handler
        self.trace = trace_from_env(node)
        for topic in subscribe:
            key = f"{keys.PREFIX}/{self.robot}/status/*" if topic == "status" else self.key(topic)
            callback = (partial(self._on_gated, topic, gates[topic]) if topic in gates else
                        partial(self._on_sample, topic, self._later if topic in defer else self._inbox))
            self._subscribers.append(self.session.declare_subscriber(key, callback))
        for topic in publish:
            self._publisher(topic)
        if watch:
            self._subscribers.append(
                self.session.liveliness().declare_subscriber(alive_key(self.robot, "*", self.run_id or None), self._on_liveliness,
                                                            history=True)
            )
        if config.follow_launch:
            self._subscribers.append(self.session.liveliness().declare_subscriber(alive_key(self.robot, "launch", self.run_id), _end_with))

    # Callbacks run on Zenoh's threads: copy and enqueue, nothing else.
    # Each subscription knows its topic (status/* is "status" too), so the key need not be read back.
    def _on_sample(self, topic: str, inbox: queue.SimpleQueue, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if self._admit(topic, payload):
            inbox.put((topic, payload, time.monotonic_ns()))

    def _on_gated(self, topic: str, gate: Callable[[Any], bool], sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if not payload.endswith(self._tail) or not gate_refuses(topic, payload, gate):
            if self._admit(topic, payload):  # counts the foreign ones
                self._inbox.put((topic, payload, time.monotonic_ns()))
        else:
            gated = self._drop_keys[topic][2]
            self.counters[gated] = self.counters.get(gated, 0) + 1

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        self._inbox.put((str(sample.key_expr), sample.kind, None))

    def _send(self, topic: str, payload: bytes) -> None:
        self._publisher(topic).put(payload)

    def _publisher(self, topic: str) -> zenoh.Publisher:
        """The topic's publisher, declared on first use. A declaration goes to every peer, and each peer's Zenoh
        updates its routes: ~0.3 ms of the tick CPU when the firmware's Command publisher was declared at the first
        Command (realtime tick 0 was missed so); the tick's nodes declare theirs at start (``publish``)."""
        publisher = self._publishers.get(topic)
        if publisher is None:
            publisher = self.session.declare_publisher(self.key(topic), **keys.publisher_options(topic, realtime=self.realtime))
            self._publishers[topic] = publisher
        return publisher

    def receive(self, timeout: float | None) -> Event | None:
        stop.check()
        item = self._next(timeout)
        if item is None:
            return None
        if item is _WAKE:  # a stop was requested while waiting
            stop.check()
            return None
        topic_or_key, payload, stamp = item
        if stamp is None:  # liveliness: the key names the node and its instance
            node, instance = _alive_parts(topic_or_key)
            return PeerAlive(node, instance) if payload == zenoh.SampleKind.PUT else PeerLost(node, instance)
        return self._event(topic_or_key, payload, stamp)

    def deferred_waiting(self) -> bool:
        return not self._later.empty()

    def deferred(self) -> list[Received | Rejected]:
        events = []
        while not self._later.empty():  # only this thread takes from it
            events.append(self._event(*self._later.get_nowait()))
        return events

    def _next(self, timeout: float | None):
        """The next inbox item, or None after ``timeout``: with --spin-us, spin briefly first (a reply in a
        lockstep chain is usually that close), then block. Without, one call that returns at once when
        something is waiting (the lockstep chain's usual wait raised and caught queue.Empty first: ~1 µs)."""
        if self.spin_s:
            spin_until = time.perf_counter() + self.spin_s
            while time.perf_counter() < spin_until:
                try:
                    return self._inbox.get_nowait()
                except queue.Empty:
                    if timeout == 0:
                        return None
        try:
            return self._inbox.get(timeout=timeout)
        except queue.Empty:
            return None

    def announce(self) -> None:
        """Declare the token; a node of a unique role first checks that no other holds its role (DuplicateRole)."""
        if self._token is not None:
            return
        if self.node in UNIQUE_ROLES:
            # Peers do not forward each other's declarations: a token is known here only once gossip has
            # connected this session to its holder, a few hundred ms after opening (launch counts too).
            time.sleep(max(0.0, self._opened + MESH_SETTLE_S - time.monotonic()))
            others = [_alive_parts(str(reply.ok.key_expr))[1]
                      for reply in self.session.liveliness().get(alive_key(self.robot, self.node, self.run_id), timeout=2.0)
                      if reply.ok is not None]
            if others:
                raise DuplicateRole(f"the {self.node} of robot {self.robot!r} is already on the bus ({', '.join(others)}): "
                                    f"one {self.node} per run; stop that one")
        self._token = self.session.liveliness().declare_token(alive_key(self.robot, self.node, self.run_id, instance_name()))

    def withdraw(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def close(self) -> None:
        self._unwake()
        try:
            self.withdraw()
            for sub in self._subscribers:
                sub.undeclare()
            for pub in self._publishers.values():
                pub.undeclare()
        finally:
            self.session.close()
            if self.trace is not None:
                self.trace.write()


@dataclass
class MemoryBus:
    """An in-process bus for tests: endpoints exchange encoded bytes through queues.

    Messages go through encode/decode exactly as on Zenoh, so node logic is
    tested with the real wire format but without sessions or timing.
    """

    robot: str = "doggy"
    run_id: int = 1
    _endpoints: list[MemoryTransport] = field(default_factory=list)

    def endpoint(self, node: str, subscribe: Iterable[str] = (), *, defer: Iterable[str] = ()) -> MemoryTransport:
        """``defer``: subscribed topics whose messages wait for :meth:`Transport.deferred`, as ZenohTransport's."""
        endpoint = MemoryTransport(self, node, tuple(subscribe), frozenset(defer))
        self._endpoints.append(endpoint)
        return endpoint

    def deliver(self, sender: MemoryTransport | None, topic: str, payload: bytes) -> None:
        for endpoint in self._endpoints:
            if topic in endpoint.subscriptions and endpoint is not sender and endpoint._admit(topic, payload):
                (endpoint.later if topic in endpoint.defer else endpoint.inbox).append((topic, payload))

    def inject(self, topic: str, payload: bytes) -> None:
        """Deliver raw bytes (garbage included) to every subscriber of ``topic``."""
        self.deliver(None, topic, payload)


class MemoryTransport(Transport):
    def __init__(self, bus: MemoryBus, node: str, subscriptions: tuple[str, ...], defer: frozenset[str] = frozenset()) -> None:
        super().__init__(bus.robot, node, bus.run_id, subscriptions)
        self.bus = bus
        self.subscriptions = subscriptions
        self.defer = defer
        self.inbox: collections.deque[tuple[str, bytes]] = collections.deque()
        self.later: collections.deque[tuple[str, bytes]] = collections.deque()

    def deferred_waiting(self) -> bool:
        return bool(self.later)

    def deferred(self) -> list[Received | Rejected]:
        events = []
        while self.later:
            events.append(self._event(*self.later.popleft(), 0))
        return events

    def _send(self, topic: str, payload: bytes) -> None:
        self.bus.deliver(self, topic, payload)

    def receive(self, timeout: float | None) -> Event | None:
        stop.check()
        if not self.inbox:
            return None
        topic, payload = self.inbox.popleft()
        return self._event(topic, payload, 0)
