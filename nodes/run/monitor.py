"""Following a run from launch: liveliness, the plant's progress, the states at the goal ticks, the peak torque."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nodes.bus.transport import PeerAlive, PeerLost, Received, Rejected, ZenohTransport
from nodes.logs.mcap_file import RecordingFile
from nodes.run.scenarios import Scenario
from nodes.run.supervise import Child
from protocol import keys
from protocol.messages import NodeState, ProtocolError

__all__ = ["NODES", "EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "EXIT_INTERRUPTED", "RunMonitor", "wait_alive", "drain",
           "follow"]

NODES = ("plant", "firmware", "optimiser", "goal")
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


@dataclass
class RunMonitor:
    """What launch learns from the bus while the run goes on.

    ``nodes``: the names of the run's own nodes. Only their Status counts, and only from the node it
    names (a Status on status/<anything> from anyone else, even of this run, changes nothing); the
    transport has already dropped every message of another run.
    """

    scenario: Scenario
    goal_ticks: list[int]
    end_tick: int
    nodes: frozenset[str] = frozenset(NODES)
    states_at_goals: dict[int, Any] = field(default_factory=dict)
    last_tick: int = -1
    peak_torque: np.ndarray = field(default_factory=lambda: np.zeros(3))
    status: dict[str, Any] = field(default_factory=dict)
    alive: set[str] = field(default_factory=set)
    lost: list[str] = field(default_factory=list)
    rejected: int = 0
    foreign_status: int = 0  # Status naming a node that is not the run's, or published by another
    bus_counters: dict[str, int] = field(default_factory=dict)  # what launch's transport dropped (foreign.<topic>, ...)
    started_wall: float | None = None
    ended_wall: float | None = None
    failed: list[str] = field(default_factory=list)

    def handle(self, event) -> None:
        if isinstance(event, PeerAlive):
            self.alive.add(event.node)
        elif isinstance(event, PeerLost):
            self.alive.discard(event.node)
            if self.started_wall is not None and self.ended_wall is None and event.node != "goal":
                self.lost.append(event.node)  # during the run; the goal node leaves once it has started it
        elif isinstance(event, Rejected):
            self.rejected += 1
        elif isinstance(event, Received):
            if event.topic == "status":
                if event.message.node not in self.nodes or event.message.header.publisher != event.message.node:
                    self.foreign_status += 1
                    return
                self.status[event.message.node] = event.message
                if event.message.node == "plant":
                    self._follow_plant(event.message)
            else:
                self.take(event.topic, event.message)

    def _follow_plant(self, status) -> None:
        """Progress and the run's wall-clock span, from the plant's Status: it reports when the clock
        starts (RUNNING at tick 0), every 100 ticks, and when it reaches the end tick."""
        now = time.monotonic()
        tick = status.sim_time_ns // self.scenario.params.timing.firmware_period_ns
        if status.state == NodeState.RUNNING and self.started_wall is None:
            self.started_wall = now
        self.last_tick = max(self.last_tick, tick)
        if tick >= self.end_tick and self.started_wall is not None and self.ended_wall is None:
            self.ended_wall = now

    def take(self, topic: str, message) -> None:
        """A State or Command for the result: from the bus, or read back from the recording."""
        if topic == "state" and message.tick in self.goal_ticks:
            self.states_at_goals[message.tick] = message
        elif topic == "command" and message.tick < self.end_tick:
            self.peak_torque = np.maximum(self.peak_torque, np.abs(message.torque))

    def take_recording(self, path: Path, robot: str, run_id: int) -> None:
        """The result's states and commands from a finished recording (every message, as it was on the bus).

        Launch then needs no subscription to the 1 kHz topics during the run: every subscriber session
        costs the publishing plant or firmware a serialisation and a loopback write per message.
        """
        wanted = {keys.state(robot): "state", keys.command(robot): "command"}
        for item in RecordingFile(path).messages():
            topic = wanted.get(item.key)
            if topic is None:
                continue
            try:
                message = keys.TOPIC_MESSAGES[topic].decode(item.data)
                if message.header.run_id == run_id and message.header.robot == robot:  # as the recorder checked
                    self.take(topic, message)
                else:
                    self.rejected += 1
            except ProtocolError:
                self.rejected += 1  # the recorder keeps what it could not decode on its own channels: not expected here

    def gates(self) -> dict[str, Any]:
        """What launch needs of the 1 kHz topics when it follows them live (no recording): the states of
        goal ticks and commands that raise the peak torque; the rest never wakes it."""
        goal_ticks = set(self.goal_ticks)
        return {
            "state": lambda m: m.tick in goal_ticks,
            "command": lambda m: m.tick < self.end_tick and bool(np.any(np.abs(m.torque) > self.peak_torque)),
        }

    @property
    def complete(self) -> bool:
        return all(t in self.states_at_goals for t in self.goal_ticks)

    def rtf(self) -> float | None:
        if self.started_wall is None or self.ended_wall is None or self.ended_wall <= self.started_wall:
            return None
        return self.end_tick * self.scenario.params.timing.firmware_period_s / (self.ended_wall - self.started_wall)


def wait_alive(name: str, mon: RunMonitor, transport: ZenohTransport, child: Child, timeout_s: float) -> bool:
    """Wait for an observer's liveliness token (declared once it is ready)."""
    deadline = time.monotonic() + timeout_s
    while name not in mon.alive:
        if child.returncode() is not None or time.monotonic() > deadline:
            print(f"the {name} did not come up within {timeout_s:.0f} s; its log ends:\n{child.tail()}", file=sys.stderr)
            return False
        event = transport.receive(0.05)
        if event is not None:
            mon.handle(event)
    return True


def drain(mon: RunMonitor, transport: ZenohTransport, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        event = transport.receive(0.02)
        if event is not None:
            mon.handle(event)


def follow(args, mon: RunMonitor, transport: ZenohTransport, children: dict[str, Child], t_launch: float) -> int:
    """Wait for liveliness, then follow the run until the plant is done; EXIT_OK or EXIT_FAILED."""
    needed = set(NODES)
    failed = mon.failed
    last_print = 0.0
    while True:
        event = transport.receive(0.05)
        if event is not None:
            mon.handle(event)
        now = time.monotonic()
        for name, child in children.items():
            rc = child.returncode()
            if rc is None or (name == "goal" and rc == 0) or name in failed:
                continue
            if name == "plant" and rc == 0:
                drain(mon, transport, 0.3)
                return EXIT_OK if not failed else EXIT_FAILED  # and if the result is complete: checked at the end
            failed.append(name)
            print(f"\nnode {name} exited with code {rc}; its log ends:\n{child.tail()}", file=sys.stderr)
            if name in ("plant", "goal"):
                return EXIT_FAILED  # nothing can go on without them
            # Without the optimiser the firmware keeps the last schedule; without the firmware
            # the plant applies zero torque: the run goes on, and the result says what happened.
        if mon.started_wall is None:
            if now - t_launch > args.start_timeout_s:
                missing = sorted(needed - mon.alive)
                print(f"the stack did not start within {args.start_timeout_s:.0f} s (not alive: {missing or 'none'})", file=sys.stderr)
                return EXIT_FAILED
        elif now - mon.started_wall > args.run_timeout_s:
            print(f"the run did not end within {args.run_timeout_s:.0f} s (at tick {mon.last_tick})", file=sys.stderr)
            return EXIT_FAILED
        if not args.no_progress and now - last_print > 1.0 and mon.started_wall is not None and mon.last_tick > 0:
            last_print = now
            t = max(mon.last_tick, 0) * 1e-3
            elapsed = max(now - mon.started_wall, 1e-9)
            print(f"\r  t = {t:6.3f} s of {mon.end_tick * 1e-3:.3f} s   real-time factor {t / elapsed:5.2f}",
                  end="", file=sys.stderr, flush=True)
