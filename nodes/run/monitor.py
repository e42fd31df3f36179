"""Following a run from launch: liveliness, the plant's progress, the states at the goal ticks, the peak torque."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nodes.bus.node import EXIT_DUPLICATE
from nodes.bus.transport import UNIQUE_ROLES, PeerAlive, PeerLost, Received, Rejected, ZenohTransport
from nodes.logs.mcap_file import RecordingFile
from nodes.run.catch import TOPICS as BALL_GAME_TOPICS
from nodes.run.catch import CatchLog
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
    instances: dict[str, set[str]] = field(default_factory=dict)
    lost: list[str] = field(default_factory=list)
    rejected: int = 0
    foreign_status: int = 0  # Status naming a node that is not the run's, or published by another
    bus_counters: dict[str, int] = field(default_factory=dict)  # what launch's transport dropped (foreign.<topic>, ...)
    started_wall: float | None = None
    ended_wall: float | None = None
    failed: list[str] = field(default_factory=list)
    catch: CatchLog | None = None  # a ball game's messages, for its per-throw result
    problems: list[str] = field(default_factory=list)
    stopping: bool = False  # launch is stopping the children: a token that goes now is no failure

    def __post_init__(self) -> None:
        if self.scenario.ball_game and self.catch is None:
            self.catch = CatchLog(dt_ns=self.scenario.params.timing.firmware_period_ns)
            self.nodes = self.nodes | {"tracker"}

    @property
    def topics(self) -> tuple[str, ...]:
        """The topics the result is made of."""
        return ("state", "command", *(BALL_GAME_TOPICS if self.catch is not None else ()))

    def handle(self, event) -> None:
        if isinstance(event, PeerAlive):
            self.alive.add(event.node)
            self.instances.setdefault(event.node, set()).add(event.instance)
        elif isinstance(event, PeerLost):
            self.instances.get(event.node, set()).discard(event.instance)
            if not self.instances.get(event.node):
                self.alive.discard(event.node)
            if self.started_wall is not None and self.ended_wall is None and not self.stopping and event.node != "goal":
                self.lost.append(event.node)  # during the run; the goal node may leave once it has started it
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
        starts (RUNNING at tick 0), every STATUS_PERIOD_TICKS, and when it reaches the end tick."""
        now = time.monotonic()
        tick = status.sim_time_ns // self.scenario.params.timing.firmware_period_ns
        if status.state == NodeState.RUNNING and self.started_wall is None:
            self.started_wall = now
        self.last_tick = max(self.last_tick, tick)
        if tick >= self.end_tick and self.started_wall is not None and self.ended_wall is None:
            self.ended_wall = now

    def take(self, topic: str, message) -> None:
        """A message for the result (State, Command, a ball game's): from the bus, or read back from the recording."""
        if self.catch is not None:
            self.catch.take(topic, message)
        if topic in ("state", "update_state") and message.tick in self.goal_ticks:
            self.states_at_goals[message.tick] = message
        elif topic == "command" and message.tick < self.end_tick:
            self.peak_torque = np.maximum(self.peak_torque, np.abs(message.torque))

    def take_recording(self, path: Path, robot: str, run_id: int) -> None:
        """The result's states and commands from a finished recording (every message, as it was on the bus).

        Launch then needs no subscription to the 1 kHz topics during the run: every subscriber session
        costs the publishing plant or firmware a serialisation and a loopback write per message.
        """
        wanted = {getattr(keys, topic)(robot): topic for topic in self.topics}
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
        if self.catch is not None:
            return {}  # every state and command is part of some throw's result
        return {
            "state": lambda m: m.tick in goal_ticks,
            "update_state": lambda m: m.tick in goal_ticks,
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
        """Every goal's state at its T is known (whether the run went right: :meth:`failures`)."""
        return all(t in self.states_at_goals for t in self.goal_ticks)

    def failures(self) -> list[str]:
        """Why the run went wrong, one sentence per reason; empty: every goal was planned and reached
        under control (no zero-torque tick of the plant, no safe command after the first schedule)."""
        reasons = list(self.problems)
        reasons += [f"node {name} lost its liveliness during the run" for name in self.lost if name not in self.failed]
        reasons += [f"node {name} reported FAILED: {s.last_error}" for name, s in sorted(self.status.items())
                    if s.state == NodeState.FAILED and name not in self.failed and name != "recorder"]
        if self.started_wall is not None:  # a run that never started has its reason in problems already
            reasons += self._plant_failures() + self._optimiser_failures()
        reasons += self._recorder_failures()
        missing = [f"{i} (T = {g.hit_time_s:.3f} s)" for i, (g, tick) in
                   enumerate(zip(self.scenario.goals, self.goal_ticks, strict=True), start=1) if tick not in self.states_at_goals]
        if missing:
            reasons.append(f"goal{'s' if len(missing) > 1 else ''} {', '.join(missing)} not reached: no State at T "
                           f"(the plant got to tick {self.last_tick} of {self.end_tick})")
        return reasons

    def _counters(self, node: str) -> dict[str, int]:
        return dict(self.status[node].counters) if node in self.status else {}

    def _plant_failures(self) -> list[str]:
        """Ticks the robot went without control, as the plant counted them (it applies every command)."""
        if "plant" not in self.status:
            return ["no Status from the plant"]
        c = self._counters("plant")
        reasons = []
        if c.get("ticks_without_command", 0) or c.get("firmware_lost", 0):
            lost = c.get("firmware_lost", 0)
            reasons.append(f"the plant applied zero torque on {c.get('ticks_without_command', 0)} ticks without a "
                           f"command (it lost the firmware {lost} time{'' if lost == 1 else 's'})")
        # In a ball game the firmware holds zero torque by design, as the in-process game does: from a
        # hit's impact until the rest schedule begins at T, and from the release until the tracker's first goal.
        if c.get("unscheduled_commands", 0) and not self.scenario.ball_game:
            reasons.append(f"the firmware held safe (zero-torque) commands on {c['unscheduled_commands']} ticks after "
                           "the first schedule (the plant's unscheduled_commands)")
        return reasons

    @property
    def recording_incomplete(self) -> bool:
        return bool(self._recorder_failures())

    def _recorder_failures(self) -> list[str]:
        """A recording that misses messages of the run (the result is then the one launch followed live)."""
        recorder = self.status.get("recorder")
        if recorder is None or not (recorder.state == NodeState.FAILED or recorder.counters.get("unwritten", 0)):
            return []
        return [f"the recording is incomplete: {recorder.counters.get('unwritten', 0)} messages not written "
                f"({recorder.last_error})"]

    def _optimiser_failures(self) -> list[str]:
        if "optimiser" not in self.status:
            return ["no Status from the optimiser: whether every goal was planned is unknown"]
        c = self._counters("optimiser")
        last = self.status["optimiser"].last_error
        reasons = [f"the optimiser {what} {c[name]} goal{'s' if c[name] > 1 else ''} (its last error: {last})"
                   for name, what in (("goals_rejected", "rejected"), ("goals_missed", "missed")) if c.get(name, 0)]
        if c.get("update_errors", 0):
            reasons.append(f"the optimiser failed {c['update_errors']} updates (its last error: {last})")
        if c.get("goals_planned", 0) < len(self.goal_ticks):
            reasons.append(f"the optimiser planned {c.get('goals_planned', 0)} of {len(self.goal_ticks)} goals")
        return reasons

    def rtf(self) -> float | None:
        if self.started_wall is None or self.ended_wall is None or self.ended_wall <= self.started_wall:
            return None
        return self.end_tick * self.scenario.params.timing.firmware_period_s / (self.ended_wall - self.started_wall)


def wait_alive(name: str, mon: RunMonitor, transport: ZenohTransport, child: Child, timeout_s: float) -> bool:
    """Wait for an observer's liveliness token (declared once it is ready)."""
    deadline = time.monotonic() + timeout_s
    while name not in mon.alive:
        if child.returncode() is not None or time.monotonic() > deadline:
            mon.problems.append(f"the {name} did not come up within {timeout_s:.0f} s (its log: {child.log_path})")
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
                      f"one {role} per run; stop the extra one", file=sys.stderr)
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
            mon.problems.append(f"node {name} exited with code {rc} (its log: {child.log_path})")
            print(f"\nnode {name} exited with code {rc}; its log ends:\n{child.tail()}", file=sys.stderr)
            if name in ("plant", "goal") or rc == EXIT_DUPLICATE:
                return EXIT_FAILED  # nothing can go on without them; or another node holds its role
            # Without the optimiser the firmware keeps the last schedule; without the firmware
            # the plant applies zero torque: the run goes on, and the result says what happened.
        if mon.started_wall is None:
            if now - t_launch > args.start_timeout_s:
                missing = sorted(needed - mon.alive)
                mon.problems.append(f"the stack did not start within {args.start_timeout_s:.0f} s (not alive: {missing or 'none'})")
                return EXIT_FAILED
        elif now - mon.started_wall > args.run_timeout_s:
            mon.problems.append(f"the run did not end within {args.run_timeout_s:.0f} s (at tick {mon.last_tick})")
            return EXIT_FAILED
        if not args.no_progress and now - last_print > 1.0 and mon.started_wall is not None and mon.last_tick > 0:
            last_print = now
            t = max(mon.last_tick, 0) * 1e-3
            elapsed = max(now - mon.started_wall, 1e-9)
            print(f"\r  t = {t:6.3f} s of {mon.end_tick * 1e-3:.3f} s   real-time factor {t / elapsed:5.2f}",
                  end="", file=sys.stderr, flush=True)
