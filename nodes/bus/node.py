"""What every node shares: the command line, logging, counters, Status, clean shutdown."""

from __future__ import annotations

import argparse
import gc
import logging
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nodes.bus.stop import STOP_SIGNALS, StopRequested, deferred_stop, install_stop_handler
from nodes.bus.transport import Received, Rejected, Transport, argument_type
from protocol import messages as msg
from protocol.messages import Header, NodeState

__all__ = [
    "Output",
    "NodeHealth",
    "status_message",
    "setup_logging",
    "install_stop_handler",
    "StopRequested",
    "node_parser",
    "UsageParser",
    "POSITIVE",
    "parse_run_node_args",
    "IdleTimer",
    "step_loop",
    "check_finite_vector",
    "unheard_peers_gate",
    "Heartbeat",
    "housekeeping",
    "add_spin_argument",
    "configured",
    "spin_seconds",
    "serve",
    "EXIT_DUPLICATE",
    "STATUS_PERIOD_TICKS",
    "settle_after_warm_up",
    "deferred_stop",
    "STOP_SIGNALS",
]

STATUS_PERIOD_TICKS = 500
"""Plant and firmware publish a Status every this many ticks while running (2 Hz in realtime). Status is for
people, the recorder and launch's progress line; each one costs the tick CPU its building and its fan-out to
every peer, and on a slow host hour the tick after a Status tick was the one realtime missed most (every
100 ticks, six alternating pairs of realtime batting: 20 missed, 11 of them after a Status tick; every 500: 4)."""

EXIT_DUPLICATE = 2
"""A node's exit code when its role is already on the bus: it never started (launch fails the run at once)."""

Output = tuple[str, msg.Message]
"""(topic suffix, message) a step wants published."""


@dataclass
class NodeHealth:
    """Counters and the last error a node reports on Status.

    Attributes:
        node: node name.
        state: lifecycle state.
        counters: monotonically increasing counts (messages, rejections, waits, …).
        last_error: the latest error, "" if none.
        cpu_since_ns: the process's CPU time (time.process_time_ns: every thread, Zenoh's included) when
            the node began its run (:meth:`start_cpu_clock`); Status then carries ``cpu_us``, the CPU
            spent since. None: not started.
    """

    node: str
    state: NodeState = NodeState.STARTING
    counters: Counter = field(default_factory=Counter)
    last_error: str = ""
    cpu_since_ns: int | None = None
    _rejections: dict[str, list] = field(default_factory=dict, repr=False)  # topic -> [unlogged count, next log time]

    def start_cpu_clock(self) -> None:
        """From now on Status says how much CPU the process has spent (``cpu_us``): per tick, the node's cost."""
        self.cpu_since_ns = time.process_time_ns()

    def hear(self, status: msg.Status) -> bool:
        """Note a peer's Status: data from it reaches this node. True the first time (worth reporting)."""
        key = f"heard_{status.node}"
        if status.node == self.node or self.counters.get(key):
            return False
        self.counters[key] = 1
        return True

    def error(self, logger: logging.Logger, text: str, counter: str) -> None:
        """Log, count and remember an error; the node keeps running."""
        logger.error(text)
        self.counters[counter] += 1
        self.last_error = text

    def reject(self, logger: logging.Logger, topic: str, text: str) -> bool:
        """Count and remember a rejected message; log the node's first REJECTIONS_LOGGED in full, then
        per topic at most one line per REJECTION_LOG_PERIOD_S with how many more. True if it logged (and
        the node should say so on Status): a flood of bad messages costs a count each, not a log line."""
        self.counters["rejected"] += 1
        self.last_error = text
        pending = self._rejections.setdefault(topic, [0, 0.0])
        if self.counters["rejected"] <= REJECTIONS_LOGGED:
            logger.error(text)
            return True
        pending[0] += 1
        now = time.monotonic()
        if now < pending[1]:
            return False
        logger.error("%d more %s messages rejected; the latest: %s", pending[0], topic, text)
        pending[:] = [0, now + REJECTION_LOG_PERIOD_S]
        return True


REJECTIONS_LOGGED = 5
REJECTION_LOG_PERIOD_S = 1.0


def housekeeping(health: NodeHealth, event, status: Callable[[], Output], logger: logging.Logger) -> list[Output] | None:
    """What every node does with a rejected payload (log, count, report) and with a peer's Status
    (note that it hears that peer); None for every other event, which is the node's own business."""
    if isinstance(event, Rejected):
        return [status()] if health.reject(logger, event.topic, f"rejected a {event.topic} message: {event.error}") else []
    if isinstance(event, Received) and event.topic == "status":
        return [status()] if health.hear(event.message) else []
    return None


def unheard_peers_gate(health: NodeHealth) -> Callable[[Any], bool]:
    """A ``status`` gate (ZenohTransport ``gates``) for a node that reads peers' Status only to note that
    it hears them (housekeeping): it wants a peer's Status until it has heard that peer, never its own.

    Every Status that reaches a node's loop costs a wake-up and a decode (100-200 µs on the tick CPU in
    the running stack); the plant and the firmware heard 13 of them in a 300-tick lockstep run, after
    the first of each peer all for nothing. Called on Zenoh's callback thread; it only reads the counters.
    """
    counters, own = health.counters, health.node
    return lambda status: status.node != own and not counters.get(f"heard_{status.node}")


def status_message(health: NodeHealth, header: Header, sim_time_ns: int) -> msg.Status:
    counters = {k: int(v) for k, v in health.counters.items()}
    if health.cpu_since_ns is not None:
        counters["cpu_us"] = (time.process_time_ns() - health.cpu_since_ns) // 1000
    return msg.Status(
        header=header,
        node=health.node,
        state=health.state,
        counters=counters,
        last_error=health.last_error[:1000],
        sim_time_ns=max(0, int(sim_time_ns)),
    )


def check_finite_vector(value: np.ndarray, size: int, name: str) -> np.ndarray:
    value = np.asarray(value, dtype=float)
    if value.shape != (size,) or not np.all(np.isfinite(value)):
        raise ValueError(f"{name}: expected {size} finite numbers, got {value.tolist()}")
    return value


class Heartbeat:
    """Says when an idle node should repeat its Status (every ``period_s`` of wall time).

    Status is not latched: a node that joins late (the goal node, launch) learns
    a peer's counters only from its next Status, so idle nodes repeat theirs.
    """

    def __init__(self, period_s: float = 0.5) -> None:
        self.period_s = period_s
        self._last = 0.0

    def due(self) -> bool:
        now = time.monotonic()
        if now - self._last >= self.period_s:
            self._last = now
            return True
        return False


def step_loop(state, transport: Transport, step: Callable, status: Callable[[object], Output], *,
              after: Callable[[object], list[Output]] = lambda state: []) -> None:
    """The loop of a node that only reacts: receive, ``step(state, event) -> (state, outputs)``, publish, then
    publish ``after(state)`` (what must go out only once the step's outputs are out); Status on the heartbeat
    while nothing comes. Ends by StopRequested."""
    heartbeat = Heartbeat()
    while True:
        event = transport.receive(0.05)
        if event is None:
            if heartbeat.due():
                transport.publish(*status(state))
            continue
        state, outputs = step(state, event)
        for topic, message in outputs:
            transport.publish(topic, message)
        for topic, message in after(state):  # computed once the step's outputs are out
            transport.publish(topic, message)


def setup_logging(node: str, level: str = "INFO") -> logging.Logger:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {node:<9} %(levelname)-7s %(message)s",
        stream=sys.stderr,
    )
    return logging.getLogger(f"tloc.{node}")


def _positive(text: str) -> float:
    value = float(text)
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"expected a positive number, got {text}")
    return value


POSITIVE = argument_type(_positive, "positive number")
"""argparse ``type`` of a duration or a limit: finite and > 0 (a NaN or negative timeout is a usage error)."""


class UsageParser(argparse.ArgumentParser):
    """argparse whose errors are one line on stderr and exit code 2: no usage block, never a traceback."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def node_parser(prog: str, description: str, *, run_config: bool = False) -> argparse.ArgumentParser:
    """The options every node has; ``run_config``: a node of a run (plant, firmware, optimiser, goal), which takes
    the run configuration (--config FILE, or from the bus)."""
    from nodes.bus.transport import add_bus_arguments

    parser = UsageParser(prog=prog, description=description)
    add_bus_arguments(parser, robot_from_config=run_config)
    if run_config:
        from nodes.run.config import add_config_arguments

        add_config_arguments(parser)
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return parser


def add_spin_argument(parser: argparse.ArgumentParser) -> None:
    """--spin-us, for the nodes on the lockstep chain."""
    parser.add_argument("--spin-us", type=float, default=0.0,
                        help="lockstep: poll this long for the reply before blocking (0: always block; default: %(default)s)")


def parse_run_node_args(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """``parser.parse_args``, for a node of a run: it must be given the run's id (a usage error
    otherwise). A node that guessed its run (from the first clock or goal it hears) could be
    captured by a replay or another stack; launch draws the id and passes it to every node."""
    args = parser.parse_args(argv)
    if not args.run_id:
        parser.error("--run-id: expected the id of the run this node is part of (launch draws one per run and "
                     "prints it; give the same to every node of a run), got none")
    return args


class IdleTimer:
    """How long a node has waited for a message with nothing to do: the time its receive calls spent
    returning nothing since the last :meth:`reset`. Time spent on other messages (junk a flood sends,
    which the node rejects) is not waiting: a timeout on this is one on the peer, not on the node."""

    def __init__(self) -> None:
        self.idle_s = 0.0

    def reset(self) -> None:
        self.idle_s = 0.0

    def receive(self, transport: Transport, timeout: float | None):
        """``transport.receive(timeout)``, adding the wait to idle_s if nothing came."""
        start = time.monotonic()
        event = transport.receive(timeout)
        if event is None:
            self.idle_s += time.monotonic() - start
        return event


def spin_seconds(args: argparse.Namespace, mode: str) -> float:
    return args.spin_us * 1e-6 if mode == "lockstep" else 0.0


def configured(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """The run configuration and bus of a node of a run (see nodes.run.config.node_config); a configuration
    that cannot be had is one line on stderr and exit code 2."""
    from nodes.run.config import RunConfigError, node_config

    try:
        return node_config(args)
    except RunConfigError as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")


def settle_after_warm_up() -> None:
    """Move everything made while starting up (numba, numpy, protobuf, zenoh: ~57 000 objects) out of
    the garbage collector's sight: a full collection over them takes ~20 ms, a stall no 1 kHz loop
    can take. Objects made later are collected as usual."""
    gc.collect()
    gc.freeze()


def serve(transport: Transport, health: NodeHealth, status: Callable[[], Output], loop: Callable[[], None],
          logger: logging.Logger, *, warm_up: Callable[[], object] = lambda: None) -> int:
    """A node's life: warm up, declare itself alive, run its loop until SIGTERM/SIGINT, say STOPPED, close.

    Exit code 0, or 2 if its role is already on the bus (DuplicateRole)."""
    from nodes.bus.transport import DuplicateRole

    try:
        warm_up()  # compile before announcing: 'alive' means 'ready'
        settle_after_warm_up()
        transport.announce()
        transport.publish(*status())
        loop()
    except DuplicateRole as error:
        logger.error("refusing to start: %s", error)
        return EXIT_DUPLICATE
    except StopRequested:
        health.state = NodeState.STOPPED
        transport.publish(*status())
        logger.info("stopped: %s", dict(health.counters))
    finally:
        transport.close()
    return 0
