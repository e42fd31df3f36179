"""Following a run from launch: liveliness, the plant's progress, the states at the goal ticks, the peak torque."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nodes.bus.transport import UNIQUE_ROLES, PeerAlive, PeerLost, Received, Rejected, ZenohTransport
from nodes.logs.mcap_file import RecordingFile
from nodes.run.scenarios import Scenario
from nodes.run.supervise import Child
from nodes.bus.node import EXIT_DUPLICATE
from protocol import keys
from protocol.messages import NodeState, ProtocolError

__all__ = ["NODES", "EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "EXIT_INTERRUPTED", "RunMonitor", "wait_alive", "drain",
           "follow"]

NODES = ("plant", "firmware", "optimiser", "goal")
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


@dataclass
class RunMonitor:
    """What launch learns from the bus while the run goes on."""

    scenario: Scenario
    goal_ticks: list[int]
    end_tick: int
    states_at_goals: dict[int, Any] = field(default_factory=dict)
    last_tick: int = -1
    peak_torque: np.ndarray = field(default_factory=lambda: np.zeros(3))
    status: dict[str, Any] = field(default_factory=dict)
    alive: set[str] = field(default_factory=set)
    instances: dict[str, set[str]] = field(default_factory=dict)
    lost: list[str] = field(default_factory=list)
    rejected: int = 0
    started_wall: float | None = None
    ended_wall: float | None = None
    failed: list[str] = field(default_factory=list)

    def handle(self, event) -> None:
        if isinstance(event, PeerAlive):
            self.alive.add(event.node)
            self.instances.setdefault(event.node, set()).add(event.instance)
        elif isinstance(event, PeerLost):
            self.instances.get(event.node, set()).discard(event.instance)
            if not self.instances.get(event.node):
                self.alive.discard(event.node)
            if self.started_wall is not None and self.ended_wall is None and event.node != "goal":
                self.lost.append(event.node)  # during the run; the goal node leaves once it has started it
        elif isinstance(event, Rejected):
            self.rejected += 1
        elif isinstance(event, Received):
            if event.topic == "status":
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

    def take_recording(self, path: Path, robot: str) -> None:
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
                self.take(topic, keys.TOPIC_MESSAGES[topic].decode(item.data))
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

    def duplicates(self) -> dict[str, list[str]]:
        """Roles held by more than one node on the bus, with their instances (host-pid)."""
        return {role: sorted(self.instances[role]) for role in UNIQUE_ROLES if len(self.instances.get(role, ())) > 1}

    @property
    def plant_done(self) -> bool:
        """The plant has reported its end (for a plant launch did not start: it learns it from Status alone)."""
        status = self.status.get("plant")
        return (self.started_wall is not None and status is not None
                and status.state in (NodeState.STOPPED, NodeState.FAILED))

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
    awaited = set(NODES) - set(children)  # --without: roles that join from elsewhere
    while True:
        event = transport.receive(0.05)
        if event is not None:
            mon.handle(event)
            if isinstance(event, PeerAlive) and event.node in awaited:
                awaited.discard(event.node)
                print(f"      {event.node} joined ({event.instance})" + (f"; still waiting for {sorted(awaited)}" if awaited else ""))
        if duplicates := mon.duplicates():
            for role, instances in duplicates.items():
                print(f"two or more {role} nodes of robot {transport.robot!r} on the bus ({', '.join(instances)}): "
                      f"one {role} per robot; stop the extra one", file=sys.stderr)
            return EXIT_FAILED
        now = time.monotonic()
        if "plant" not in children and mon.plant_done:
            drain(mon, transport, 0.3)
            return EXIT_OK if not failed else EXIT_FAILED
        for name, child in children.items():
            rc = child.returncode()
            if rc is None or (name == "goal" and rc == 0) or name in failed:
                continue
            if name == "plant" and rc == 0:
                drain(mon, transport, 0.3)
                return EXIT_OK if not failed else EXIT_FAILED  # and if the result is complete: checked at the end
            failed.append(name)
            print(f"\nnode {name} exited with code {rc}; its log ends:\n{child.tail()}", file=sys.stderr)
            if name in ("plant", "goal") or rc == EXIT_DUPLICATE:
                return EXIT_FAILED  # nothing can go on without them; or another node holds its role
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
