"""The live viewer: follows a running stack on the bus and shows it in Rerun.

    python -m nodes.viewer --connect tcp/127.0.0.1:7447                 # no display: saves recordings/<time>-live.rrd
    python -m nodes.viewer --connect tcp/127.0.0.1:7447 --save run.rrd --spawn

It subscribes to every tloc/<robot> topic it shows (state, command, gains,
goal, disturbance, status, and the ball game's throw, camera, ball and
impact); Zenoh's callbacks only enqueue the bytes, the loop here decodes
them and buffers States and Commands, and sends them to Rerun as columns
every ``--flush-ms`` of wall time (or every ``--flush-samples`` samples), the
same entities as ``nodes.view`` logs from a file. Gain schedules, goals,
disturbances, Status and the ball game's messages are rare and logged as
they come (a hit goal's revision once both it and the tracker's answer that
names it are in). It declares the liveliness token
``tloc/<robot>/alive/<run id>/viewer``
once Rerun is set up and publishes its own Status (messages per topic) about
once a second. On SIGTERM or Ctrl-C it takes what is still arriving (until
the bus is quiet for 0.2 s), logs what is buffered and finishes the .rrd.

Exit codes: 0 stopped cleanly; 2 bad command line.
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr

import nodes.views.rerun_log as rl
from nodes.bus.node import (
    Heartbeat,
    NodeHealth,
    StopRequested,
    deferred_stop,
    install_stop_handler,
    node_parser,
    setup_logging,
    status_message,
)
from nodes.bus.transport import Event, Received, Rejected, Transport
from nodes.logs.recording import TICK_NS, GoalOutcome, disturbance_torque
from protocol import messages as msg
from protocol.messages import NodeState
from tloc_core.ball import Ball, default_ball_world
from tloc_core.params import Robot, default_parameters

log = logging.getLogger("tloc.viewer")

NODE = "viewer"
TOPICS = ("state", "command", "gains", "goal", "disturbance", "status", "throw", "camera", "ball", "impact")
STATUS_INTERVAL_S = 1.0
DRAIN_QUIET_S, DRAIN_LIMIT_S = 0.2, 2.0
ROOT = Path(__file__).resolve().parents[1]


@dataclass
class LiveScene:
    """What the viewer has seen and not yet sent, and what it needs to log the rest.

    Attributes:
        rec: the Rerun recording stream.
        robot: the nominal robot (kinematics of the forecast).
        states, commands: buffered since the last flush.
        path_end_m: where the logged bat path ends (the last flushed State's bat centre), None before any.
        goals: latest goal per id.
        revisions: by (id, revision), the half that came first of a hit goal's revision (the Goal, or the
            tick of the tracker's answer that names it), until the other half comes.
        ball: the thrown ball's parameters (its radius and flight).
        targets: each thrown ball's target, by ball id.
        impacts: each hit's Impact, by ball id (its landing is labelled again if its Throw comes after it).
        reached: the ids of the goals whose State at T has been logged with its errors.
        disturbances: each disturbance once, by (publisher, sequence).
        latest_status: the latest Status of each node (for the status board).
        health: Status counters: messages per topic ("state.messages", …), "rejected", "flushes".
        sim_time_ns: the latest State's sim time [ns].
    """

    rec: rr.RecordingStream
    robot: Robot
    states: list[msg.State] = field(default_factory=list)
    commands: list[msg.Command] = field(default_factory=list)
    path_end_m: np.ndarray | None = None
    goals: dict[int, msg.Goal] = field(default_factory=dict)
    revisions: dict[tuple[int, int], msg.Goal | int] = field(default_factory=dict)
    ball: Ball = field(default_factory=lambda: default_ball_world().ball)
    targets: dict[int, np.ndarray] = field(default_factory=dict)
    impacts: dict[int, msg.Impact] = field(default_factory=dict)
    reached: set[int] = field(default_factory=set)
    disturbances: dict[tuple[str, int], msg.Disturbance] = field(default_factory=dict)
    latest_status: dict[str, msg.Status] = field(default_factory=dict)
    health: NodeHealth = field(default_factory=lambda: NodeHealth(NODE, NodeState.RUNNING))
    sim_time_ns: int = 0
    last_flush: float = field(default_factory=time.monotonic)

    @property
    def buffered(self) -> int:
        return len(self.states) + len(self.commands)

    def handle(self, event: Event) -> None:
        """Buffer a State or Command; log anything else at once."""
        if isinstance(event, Rejected):
            self.health.reject(log, event.topic, f"rejected a {event.topic} payload: {event.error}")
            return
        if not isinstance(event, Received):
            return
        self.health.counters[f"{event.topic}.messages"] += 1
        m = event.message
        if event.topic == "state":
            self.states.append(m)
            self.sim_time_ns = max(self.sim_time_ns, m.sim_time_ns)
        elif event.topic == "command":
            self.commands.append(m)
        elif event.topic == "gains":
            rl.log_policies(self.rec, self.robot, [m])
        elif event.topic == "goal":
            self.goals[m.id] = m
            if m.ends_at_impact:  # a hit goal: drawn per revision
                self._revision((m.id, m.revision), goal=m)
            rl.log_goals(self.rec, self.goals.values())
        elif event.topic == "throw":
            if not self.targets:  # a ball game: the layout whose 3D view holds the throws
                self.rec.send_blueprint(rl.blueprint(ball_game=True))
            self.targets[m.ball_id] = m.target
            rl.log_throws(self.rec, [m])
            if m.ball_id in self.impacts:  # on two keys of other priorities the Impact may overtake its Throw
                rl.log_impacts(self.rec, self.ball, [self.impacts[m.ball_id]], self.targets)  # (a replay at --fast)
        elif event.topic == "camera":
            rl.log_observations(self.rec, self.ball, [m])
        elif event.topic == "ball":
            self._estimate(m)
        elif event.topic == "impact":
            self.impacts[m.ball_id] = m
            rl.log_impacts(self.rec, self.ball, [m], self.targets)
        elif event.topic == "disturbance":
            self.disturbances[(m.header.publisher, m.header.sequence)] = m
        elif event.topic == "status":
            rl.log_statuses(self.rec, [m], self.latest_status)

    def _estimate(self, m: msg.BallEstimate) -> None:
        """The tracker's answer, and the hit goal revision it sent."""
        rl.log_estimates(self.rec, self.ball, [m])
        if m.goal_id:
            self._revision((m.goal_id, m.revision), tick=m.tick)

    def _revision(self, key: tuple[int, int], *, goal: msg.Goal | None = None, tick: int | None = None) -> None:
        """Log a hit goal's revision once both halves are in: the Goal and the tick of the tracker's answer
        that names it (the tracker sends the goal first, but on two keys the order is not guaranteed)."""
        pending = self.revisions.pop(key, None)
        if pending is None:
            self.revisions[key] = goal if goal is not None else tick
            return
        goal = goal if goal is not None else pending
        tick = tick if tick is not None else pending
        rl.log_goal_revisions(self.rec, [(tick, goal)])

    def due(self, now: float, period_s: float, samples: int) -> bool:
        return self.buffered >= samples or (self.buffered > 0 and now - self.last_flush >= period_s)

    def flush(self) -> None:
        """Send the buffered States and Commands as columns."""
        states, self.states = self.states, []
        commands, self.commands = self.commands, []
        self.last_flush = time.monotonic()
        self.health.counters["flushes"] += 1
        if states:
            self._states(states)
        if commands:
            tick = np.array([c.tick for c in commands], dtype=np.int64)
            rl.log_commands(self.rec, tick, _commands_u(commands))
            if self.disturbances:
                rl.log_disturbance(self.rec, tick, disturbance_torque(list(self.disturbances.values()), tick * TICK_NS))

    def _states(self, states: list[msg.State]) -> None:
        """The series, the pose, the bat path on from where the last flush left it, and the errors of any goal
        whose T is among these States."""
        tick = np.array([s.tick for s in states], dtype=np.int64)
        ns = np.array([s.sim_time_ns for s in states], dtype=np.int64)
        position = np.array([s.bat_position for s in states])
        rl.log_states(self.rec, self.robot, tick, ns, _states_x(states))
        rl.log_bat_speed(self.rec, tick, ns, np.array([s.bat_velocity for s in states]))
        rl.log_bat_path(self.rec, *rl.path_segments(tick, ns, position, start_m=self.path_end_m))
        self.path_end_m = position[-1]
        at = {s.sim_time_ns: s for s in states}
        outcomes = [GoalOutcome(g, at[g.hit_time_ns].tick, at[g.hit_time_ns].bat_position,
                                at[g.hit_time_ns].bat_velocity)
                    for g in self.goals.values() if g.hit_time_ns in at and g.id not in self.reached]
        self.reached |= {o.goal.id for o in outcomes}
        rl.log_outcomes(self.rec, outcomes)


def _states_x(states: list[msg.State]) -> np.ndarray:
    return np.array([s.x for s in states]).reshape(-1, msg.STATE_DIM)


def _commands_u(commands: list[msg.Command]) -> np.ndarray:
    return np.array([c.torque for c in commands]).reshape(-1, msg.N_JOINTS)


def publish_status(scene: LiveScene, transport: Transport) -> None:
    transport.publish("status", status_message(scene.health, transport.header("status"), scene.sim_time_ns))


def take(scene: LiveScene, transport: Transport, timeout_s: float, limit: int) -> int:
    """Handle the next event (waiting up to ``timeout_s``) and up to ``limit`` queued ones; how many were handled."""
    n = 0
    event = transport.receive(timeout_s)
    while event is not None:
        scene.handle(event)
        n += 1
        event = transport.receive(0) if n < limit else None
    return n


def run(scene: LiveScene, transport: Transport, *, period_s: float, samples: int) -> None:
    """Receive, buffer, flush and report Status until StopRequested."""
    heartbeat = Heartbeat(STATUS_INTERVAL_S)
    while True:
        # A stop signal waits for the block's end: raised inside it, an event taken off the queue would be lost.
        with deferred_stop():
            take(scene, transport, min(period_s, 0.05), samples)
            if scene.due(time.monotonic(), period_s, samples):
                scene.flush()
            if heartbeat.due():
                publish_status(scene, transport)


def finish(scene: LiveScene, transport: Transport) -> None:
    """Status STOPPED, what is still arriving (until 0.2 s of quiet, at most 2 s), the buffer, the .rrd closed.

    Further SIGTERM/SIGINT are ignored meanwhile: a second signal must not
    cut the file short (whoever insists can still SIGKILL).
    """
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    scene.health.state = NodeState.STOPPED
    publish_status(scene, transport)
    end = time.monotonic() + DRAIN_LIMIT_S
    while time.monotonic() < end and take(scene, transport, DRAIN_QUIET_S, limit=10_000):
        pass
    scene.flush()
    scene.rec.flush()
    scene.rec.disconnect()


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = node_parser("python -m nodes.viewer", __doc__.split("\n\n")[0])
    rl.add_sink_arguments(parser)
    parser.add_argument("--flush-ms", type=float, default=100.0,
                        help="send buffered samples at least this often [wall ms] (default: %(default)s)")
    parser.add_argument("--flush-samples", type=int, default=200,
                        help="or as soon as this many States and Commands are buffered (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.flush_ms <= 0 or args.flush_samples <= 0:
        parser.error("--flush-ms and --flush-samples: expected > 0")
    rl.check_sink_arguments(parser, args)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging(NODE, args.log_level)
    from nodes.bus.transport import ZenohTransport, bus_config_from_args

    install_stop_handler()
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    rec = rr.RecordingStream(rl.APPLICATION_ID, recording_id=f"{args.robot}-live-{stamp}")
    for note in rl.open_sinks(rec, args, ROOT / "recordings" / f"{stamp}-{args.robot}-live.rrd"):
        log.info("%s", note)
    robot = default_parameters().robot
    scene = LiveScene(rec, robot)
    rl.log_static_scene(rec, robot)
    transport = ZenohTransport(bus_config_from_args(args), NODE, subscribe=TOPICS)
    try:
        transport.announce()
        log.info("following tloc/%s/**", args.robot)
        run(scene, transport, period_s=args.flush_ms * 1e-3, samples=args.flush_samples)
    except StopRequested as stop:
        log.info("stopping (%s)", stop)
    finally:
        try:
            finish(scene, transport)
        finally:
            transport.close()
    log.info("logged: %s", dict(scene.health.counters))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
