"""The plant node: the nonlinear flexible-joint robot, one State per 1 ms tick.

    python -m nodes.plant --config FILE | --connect ENDPOINT [--end-tick N]

(launch starts it with --config <run dir>/run-config.json; on another host ``--connect ENDPOINT``
suffices: the run configuration — mode, latency, settings, robot — comes from the bus.)

Lockstep (default): the plant is the clock. It publishes State(k) and waits
for Command(k), integrates [t_k, t_k+1) with u held, and publishes State(k+1).
It starts on Clock(tick=0) from the goal node. Realtime: ticks are paced by
the wall clock at 1 kHz with the latest command. The State of every
optimiser update tick (a multiple of 50) also goes out on ``update_state``,
for the optimiser, which plans from those alone.

In a ball game (``--scenario catch``) the plant simulates the whole world:
robot and ball together (``tloc_core.world.world_step``: contact found inside
the 1 ms step, the impact on ball and links; bit-identical to plant_step
without a ball), the throws it heard on ``throw`` released at their tick, a
camera frame (``BallObservation``) at every update tick right after that
tick's State (ball id 0 when no ball flies unhit, so that the tracker answers
every update tick), and an ``Impact`` when the bat hits. Each ball's camera
draws from its own seeded rng (``tloc_core.game.throw_rngs(seed, id − 1)``),
as the in-process game's do. A throw that is not physically possible (below
the ground, a release or target inside the robot's reach), released in the
past or with an old ball id is rejected and counted (``throws_rejected``).

A plant that hears no command — the firmware's liveliness token is gone, or
no Command for ``--command-timeout-ms`` — applies zero torque, reports it on
Status and runs on to the end.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from nodes.bus.node import (
    EXIT_DUPLICATE,
    POSITIVE,
    STATUS_PERIOD_TICKS,
    Heartbeat,
    IdleTimer,
    NodeHealth,
    Output,
    StopRequested,
    add_spin_argument,
    configured,
    housekeeping,
    install_stop_handler,
    node_parser,
    settle_after_warm_up,
    setup_logging,
    spin_seconds,
    status_message,
    unheard_peers_gate,
)
from nodes.bus.transport import DuplicateRole, Event, PeerLost, Received, Transport
from protocol import messages as msg
from protocol.messages import Header, NodeState
from tloc_core.ball import BallWorld, flight_step
from tloc_core.camera import camera_frame
from tloc_core.checks import all_finite
from tloc_core.firmware import SAFE_COMMAND
from tloc_core.game import throw_rngs
from tloc_core.impact import Impact
from tloc_core.params import Robot
from tloc_core.plant import Plant, bat_motion, plant_step
from tloc_core.throws import Throw, check_throw
from tloc_core.world import BallPhase, World, WorldState, throw_ball, world_step

log = logging.getLogger("tloc.plant")

NODE = "plant"


@dataclass(frozen=True)
class NoCommand:
    """Synthetic event: advance this tick without a command (firmware lost or late)."""

    reason: str


@dataclass
class BallGame:
    """The plant's side of a ball game: the world, its camera and the throws to come.

    Attributes:
        world: robot and ball, stepped together.
        ball_world: the ball game's values; its camera measures.
        seed: the camera rngs' seed (ball b draws from ``throw_rngs(seed, b - 1)[1]``).
        now: the world at the current tick (its x is the plant's x).
        throws: accepted throws not yet released, by ball id.
        rngs: the camera rng of each ball released.
    """

    world: World
    ball_world: BallWorld
    seed: int
    now: WorldState = field(default_factory=lambda: WorldState(x=np.zeros(12)))
    throws: dict[int, Throw] = field(default_factory=dict)
    rngs: dict[int, np.random.Generator] = field(default_factory=dict)

    @property
    def last_ball_id(self) -> int:
        return max([self.now.ball_id, *self.throws])


@dataclass
class PlantState:
    """Everything the plant node knows.

    Attributes:
        robot: the robot's kinematics (for the bat's p and v on State).
        plant: the simulated robot.
        dt_ns: tick length [ns].
        end_tick: last tick published; the run ends there.
        header: next header for a topic.
        update_period_ticks: ticks between optimiser updates: the States of their multiples go out on
            ``update_state`` too.
        tick: current tick k.
        x: state at tick k, (12,).
        started: the clock has started.
        firmware_lost: no commands are coming; advance with zero torque.
        scheduled: a command from a gain schedule has come (a safe one from then on is counted).
        disturbances: received disturbances (added to u while active).
        game: the ball game, or None (the robot alone, on plant_step).
    """

    robot: Robot
    plant: Plant
    dt_ns: int
    end_tick: int
    header: Callable[[str], Header]
    update_period_ticks: int = 50
    tick: int = 0
    x: np.ndarray = field(default_factory=lambda: np.zeros(12))
    started: bool = False
    done: bool = False
    firmware_lost: bool = False
    scheduled: bool = False
    disturbances: list[msg.Disturbance] = field(default_factory=list)
    health: NodeHealth = field(default_factory=lambda: NodeHealth(NODE, NodeState.WAITING))
    game: BallGame | None = None

    @property
    def sim_time_ns(self) -> int:
        return self.tick * self.dt_ns

    @property
    def waiting_for_command(self) -> bool:
        return self.started and not self.done


def disturbance_torque(state: PlantState) -> np.ndarray | None:
    """Sum of the disturbances active at the current tick's start, (3,) [N m], or None."""
    t = state.sim_time_ns
    active = [d.torque for d in state.disturbances if d.is_active(t)]
    return np.sum(active, axis=0) if active else None


def state_message(state: PlantState) -> msg.State:
    p, v = bat_motion(state.robot, state.x)
    return msg.State.fast(state.header("state"), tick=state.tick, sim_time_ns=state.sim_time_ns,
                          x=state.x, bat_position=p, bat_velocity=v, impacts=state.health.counters["impacts"])


def state_outputs(state: PlantState) -> list[Output]:
    """State(k), and at update ticks the same State again on ``update_state`` (its own header and sequence)
    and, in a ball game, the camera frame of tick k."""
    if state.game is not None:
        _release(state)
    measured = state_message(state)
    outputs: list[Output] = [("state", measured)]
    if state.tick % state.update_period_ticks == 0:
        outputs.append(("update_state", replace(measured, header=state.header("update_state"))))
        if state.game is not None:
            outputs.append(("camera", _camera_message(state)))
    return outputs


def release_tick_of(throw: Throw, dt: float) -> int:
    """The first tick at or after the throw's release, where the world takes the ball (as game.play_throw)."""
    return math.ceil(throw.release_time_s / dt - 1e-9)


def _release(state: PlantState) -> None:
    """Put the throw due at this tick into the world, flown from its release to the tick (as the game does)."""
    game, dt = state.game, state.dt_ns * 1e-9
    due = [b for b, t in game.throws.items() if release_tick_of(t, dt) == state.tick]
    for ball_id in sorted(due):
        throw = game.throws.pop(ball_id)
        s = flight_step(game.world.ball, throw.state, state.tick * dt - throw.release_time_s)
        try:
            game.now = throw_ball(game.world, replace(game.now, x=state.x), ball_id=ball_id, ball_state=s)
        except ValueError as error:  # e.g. released into the bat where the robot happens to be
            state.health.error(log, f"throw of ball {ball_id} at tick {state.tick}: {error}; not released",
                               "throws_rejected")
            continue
        game.rngs[ball_id] = throw_rngs(game.seed, ball_id - 1)[1]
        state.health.counters["throws_released"] += 1
        log.info("ball %d released at tick %d", ball_id, state.tick)


def _camera_message(state: PlantState) -> msg.BallObservation:
    """The camera frame of this tick: the measured ball while it flies unhit, else a frame without a ball."""
    game, now = state.game, state.game.now
    header, t_ns = state.header("camera"), state.sim_time_ns
    impacts = state.health.counters["impacts"]
    if now.phase is not BallPhase.FLYING:
        return msg.BallObservation(header=header, tick=state.tick, sim_time_ns=t_ns, ball_id=0, impacts=impacts)
    frame = camera_frame(game.ball_world.camera, now.ball_state[:3], time_s=state.tick * state.dt_ns * 1e-9,
                         ball_id=now.ball_id, rng=game.rngs[now.ball_id])
    state.health.counters["camera_frames"] += 1
    return msg.BallObservation(header=header, tick=state.tick, sim_time_ns=t_ns, ball_id=now.ball_id,
                               position=frame.position_m, impacts=impacts)


def impact_message(header: Header, ball_id: int, contact_time_s: float, impact: Impact) -> msg.Impact:
    return msg.Impact(header=header, ball_id=ball_id, contact_time_ns=round(contact_time_s * 1e9), normal=impact.normal,
                      impulse=impact.impulse_ns, inverse_effective_mass=1.0 / impact.effective_mass_kg,
                      ball_position=impact.ball_position_m, ball_velocity_before=impact.ball_velocity_before_mps,
                      ball_velocity_after=impact.ball_velocity_after_mps, bat_position=impact.bat_position_m,
                      bat_velocity_before=impact.bat_velocity_before_mps,
                      bat_velocity_after=impact.bat_velocity_after_mps)


def _step_world(state: PlantState, u: np.ndarray, tau: np.ndarray | None, dt: float) -> tuple[np.ndarray, list[Output]]:
    """One world step from the current tick: the robot's next x, and the Impact if the bat hit the ball."""
    game = state.game
    before = replace(game.now, x=state.x)
    game.now = world_step(game.world, before, u, tau, dt, t_s=state.tick * dt)
    if game.now.impact is None or before.impact is not None:
        return game.now.x, []
    state.health.counters["impacts"] += 1
    log.info("ball %d hit at %.6f s", game.now.ball_id, game.now.contact_time_s)
    return game.now.x, [("impact", impact_message(state.header("impact"), game.now.ball_id, game.now.contact_time_s,
                                                  game.now.impact))]


def receive_throw(state: PlantState, m: msg.Throw) -> list[Output]:
    """Accept a throw for the world, or reject it (counted, the plant runs on)."""
    game = state.game
    if game is None:
        state.health.error(log, f"throw of ball {m.ball_id}: this run is no ball game; ignored", "throws_rejected")
        return [status(state)]
    if m.ball_id in game.throws:
        return [status(state)]  # a re-send of one we have
    throw = throw_from_message(m)
    try:
        check_throw(throw, world=game.ball_world, robot=state.robot)
        if m.ball_id <= game.last_ball_id:
            raise ValueError(f"Throw.ball_id: expected a new ball id above {game.last_ball_id}, got {m.ball_id}")
        if state.started and release_tick_of(throw, state.dt_ns * 1e-9) <= state.tick:
            raise ValueError(f"Throw.release_time_ns: expected after the current tick {state.tick}, "
                             f"got {m.release_time_ns} ns")
    except ValueError as error:
        state.health.error(log, f"throw rejected: {error}", "throws_rejected")
        return [status(state)]
    game.throws[m.ball_id] = throw
    state.health.counters["throws_received"] += 1
    return [status(state)]


def throw_from_message(m: msg.Throw) -> Throw:
    """The tloc_core throw a Throw message carries (release time from its integer ns)."""
    return Throw(ball_id=m.ball_id, release_time_s=m.release_time_ns * 1e-9, release_m=m.release_position,
                 velocity_mps=m.release_velocity, target_m=m.target)


MEASUREMENTS = frozenset({"state", "update_state", "camera"})
"""The topics of State(k): in realtime they go out at t_k, the rest as soon as it is ready."""


def status(state: PlantState) -> Output:
    return ("status", status_message(state.health, state.header("status"), state.sim_time_ns))


def _advance(state: PlantState, u: np.ndarray) -> list[Output]:
    """Integrate one tick with u held and publish the new State (and Status at the end)."""
    dt = state.dt_ns * 1e-9
    if state.game is None:
        x, events = plant_step(state.plant, state.x, u, disturbance_torque(state), dt), []
    else:
        x, events = _step_world(state, u, disturbance_torque(state), dt)
    if not all_finite(x):
        # The robot has been driven to infinity (e.g. torques of 1e9 N m): nothing left to simulate.
        state.done = True
        state.health.state = NodeState.FAILED
        state.health.error(log, f"the state became non-finite integrating tick {state.tick} with u = {u.tolist()} N m: "
                                "the run diverged; stopping", "diverged")
        return [status(state)]
    state.x = x
    state.tick += 1
    state.health.counters["ticks"] += 1
    outputs = events + state_outputs(state)
    if state.tick >= state.end_tick:
        state.done = True
        state.health.state = NodeState.STOPPED
        outputs.append(status(state))
    elif state.tick % STATUS_PERIOD_TICKS == 0:
        outputs.append(status(state))
    return outputs


def step(state: PlantState, event: Event | NoCommand) -> tuple[PlantState, list[Output]]:
    """The plant's reaction to one event (updates ``state`` in place and returns it)."""
    c = state.health.counters
    if (done := housekeeping(state.health, event, lambda: status(state), log)) is not None:
        return state, done
    if isinstance(event, PeerLost) and event.node == "firmware" and state.started and not state.done:
        state.firmware_lost = True
        state.health.error(log, f"firmware lost at tick {state.tick}: applying zero torque", "firmware_lost")
        return state, [status(state)]
    if isinstance(event, NoCommand):
        if not state.waiting_for_command:
            return state, []
        c["ticks_without_command"] += 1
        if not state.firmware_lost:
            state.firmware_lost = True
            state.health.error(log, f"no command at tick {state.tick} ({event.reason}): applying zero torque", "firmware_lost")
        return state, _advance(state, SAFE_COMMAND)
    if not isinstance(event, Received):
        return state, []
    m = event.message
    if event.topic == "clock" and not state.started:
        state.started = True
        state.health.state = NodeState.RUNNING
        state.health.start_cpu_clock()
        log.info("clock started; running to tick %d", state.end_tick)
        return state, [*state_outputs(state), status(state)]
    if event.topic == "disturbance":
        limit = state.robot.max_disturbance_nm
        if np.any(np.abs(m.torque) > limit):
            state.health.error(log, f"disturbance from {m.header.publisher}: expected |torque| <= {limit:g} N m per "
                                    f"axis (robot.max_disturbance_nm), got {m.torque.tolist()}; ignored",
                               "disturbances_rejected")
            return state, [status(state)]
        if any(d.header.publisher == m.header.publisher and d.header.sequence == m.header.sequence
               for d in state.disturbances):
            return state, [status(state)]  # a re-send of one we have: acknowledge again, apply once
        state.disturbances.append(m)
        c["disturbances_received"] += 1
        c[f"disturbances_from.{m.header.publisher}"] += 1  # each injector's acknowledgement (nodes.disturb)
        log.info("disturbance %s N m from %.3f s%s", m.torque.tolist(), m.start_ns * 1e-9,
                 "" if m.end_ns is None else f" to {m.end_ns * 1e-9:.3f} s")
        return state, [status(state)]
    if event.topic == "throw":
        return state, receive_throw(state, m)
    if event.topic == "command":
        if not state.waiting_for_command or m.tick != state.tick:
            c["stale_commands"] += 1
            return state, []
        c["commands"] += 1
        if m.gain_schedule_id:
            state.scheduled = True
        elif state.scheduled:
            c["unscheduled_commands"] += 1  # the firmware had no schedule for this tick: safe torque, no control
        if state.firmware_lost:
            log.info("commands are back at tick %d", state.tick)
            state.firmware_lost = False
        return state, _advance(state, np.asarray(m.torque))
    return state, []


# --------------------------------------------------------------------- loop

def run_lockstep(state: PlantState, transport: Transport, *, command_timeout_s: float, stop: Callable[[], bool]) -> None:
    """Wait for each tick's command; without one for command_timeout_s of waiting (or with the firmware
    gone), zero torque. Only time spent waiting counts, not time spent on other messages (see IdleTimer)."""
    idle = IdleTimer()
    heartbeat = Heartbeat()
    while not state.done and not stop():
        waiting = state.waiting_for_command
        if state.firmware_lost and waiting:
            event: Event | NoCommand | None = transport.receive(0) or NoCommand("firmware lost")
        else:
            event = idle.receive(transport, 0.05)
            if event is None:
                if waiting and idle.idle_s > command_timeout_s:
                    event = NoCommand(f"none for {command_timeout_s * 1e3:.0f} ms")
                else:
                    if heartbeat.due():
                        transport.publish(*status(state))
                    continue
        tick = state.tick
        state, outputs = step(state, event)
        for topic, message in outputs:
            transport.publish(topic, message)
        if state.tick != tick or not waiting:
            idle.reset()


def publish_all_but_measurements(transport: Transport, outputs: list[Output]) -> list[Output]:
    """Publish the outputs that are not State(k)'s (MEASUREMENTS: those go out at t_k) and return the rest."""
    for topic, message in outputs:
        if topic not in MEASUREMENTS:
            transport.publish(topic, message)
    return [(topic, message) for topic, message in outputs if topic in MEASUREMENTS]


DEFERRED = ("disturbance",)
"""What a realtime plant takes in only in a tick's slack, once the tick's Command is in (Transport ``defer``): taken
as it came, a disturbance (decoded, checked, logged, acknowledged to every peer) shared the tick CPU with the
firmware computing the Command. With a nodes.disturb injecting into realtime batting, the tick it came in was
missed in 14 of 36 runs (by 16-523 µs), in 0 of 8 deferred; it applies from the next tick instead."""


def take_deferred(state: PlantState, transport: Transport) -> PlantState:
    """Take in what waited outside the inbox (DEFERRED) and send its answers."""
    for event in transport.deferred():
        state, outputs = step(state, event)
        for topic, message in outputs:
            transport.publish(topic, message)
    return state


STALL_S = 0.01
"""A wait for a command that returns this much later than asked was this process not running (the host, or the
kernel's real-time throttling, which freezes plant and firmware alike): that time is not counted as the firmware's
silence."""

MISSED_LOGGED = 50
"""A realtime plant logs its first this many missed ticks, each with its tick and how late (the rest are counted)."""


def run_realtime(state: PlantState, transport: Transport, *, command_timeout_s: float, stop: Callable[[], bool]) -> dict:
    """Ticks paced by the wall clock at 1 kHz; returns tick lateness [µs] and missed ticks.

    The clock starts when Command(0) comes, as a robot held at rest until its
    controller has answered: the start's tick is no deadline, because every
    cache of the chain is cold after the seconds of the start (traced, the
    State(0) -> Command(0) chain took 0.9-1.1 ms, against 0.2-0.3 a tick once
    running, and tick 0 was the miss that recurred). Tick k+1 is due one
    period after State(k) went out. The plant publishes
    State(k), waits for Command(k) (zero torque after command_timeout_s, as in
    lockstep), integrates [t_k, t_k+1) as soon as it has the command, and
    publishes State(k+1) when t_k+1 comes: its *lateness* is how far after.
    A command that comes after t_k+1 makes the tick *missed*: the plant waits
    for it rather than run the tick on an older command, because the
    flexible robot under these gains does not tolerate held stale commands
    (holding them made batting diverge within 1.5 s on this machine). It
    waits command_timeout_s at most, not counting its own stalls (STALL_S;
    once in CI the kernel's real-time throttling froze both nodes for ~100 ms
    and the plant blamed the firmware): then (or at once when the firmware's
    liveliness token goes) the firmware is lost, and every tick runs at its
    deadline on zero torque, each counted as missed, until a command for the
    current tick comes again — the clock keeps its 1 kHz whatever the peers
    do. The firmware never waits for the optimiser in this mode, so the
    optimiser's real compute time is real latency.
    """
    heartbeat = Heartbeat()
    while not state.started and not stop():  # wait for the start
        event = transport.receive(0.05)
        if event is None and heartbeat.due():
            transport.publish(*status(state))
        state = take_deferred(state, transport)
        if event is not None:
            state, outputs = step(state, event)
            # The start's Status (RUNNING at tick 0) before State(0): after it, the plant's thread held the tick
            # CPU (one SCHED_FIFO priority) while the firmware's waited with State(0) (~50 µs of tick 0's chain).
            for topic, message in publish_all_but_measurements(transport, outputs):
                transport.publish(topic, message)
    period = state.dt_ns * 1e-9
    lateness, missed = [], 0
    state_0_put, published = time.perf_counter(), math.inf  # the clock starts at Command(0)
    while not state.done and not stop():
        deadline = published + period
        tick = state.tick
        waited_since = time.monotonic()
        while state.tick == tick and not state.done:
            # With the firmware lost the clock does not wait for it: the tick runs at its deadline (the start's now).
            due = time.perf_counter() if math.isinf(deadline) else deadline
            timeout = max(0.0, due - time.perf_counter()) if state.firmware_lost else 0.05
            asked = time.monotonic()
            event = transport.receive(timeout)
            if (stalled := time.monotonic() - asked - timeout) > STALL_S:
                waited_since += stalled  # this process did not run: no evidence against the firmware
            if event is None:
                if state.firmware_lost and time.perf_counter() >= due:
                    event = NoCommand("firmware lost")
                elif time.monotonic() - waited_since > command_timeout_s:
                    event = NoCommand(f"none for {command_timeout_s * 1e3:.0f} ms")
                else:
                    continue
            answers = isinstance(event, NoCommand) or (isinstance(event, Received) and event.topic == "command"
                                                       and event.message.tick == tick)
            if answers and math.isinf(deadline):  # the clock starts: with Command(0), or without it at once
                now = time.perf_counter()
                deadline = now if isinstance(event, NoCommand) else now + period
                log.info("ticking from %s, %.0f µs after State(0) went out",
                         "zero torque" if isinstance(event, NoCommand) else "Command(0)", (now - state_0_put) * 1e6)
            if isinstance(event, NoCommand) or (answers and time.perf_counter() > deadline):
                missed += 1
                if missed <= MISSED_LOGGED:
                    log.info("missed tick %d: %s %.0f µs after its deadline", tick,
                             f"no command ({event.reason}):" if isinstance(event, NoCommand) else "Command came",
                             (time.perf_counter() - deadline) * 1e6)
            state, outputs = step(state, event)
            if state.tick != tick:
                # Status (every STATUS_PERIOD_TICKS) goes out now, in the slack before the deadline: after
                # State(k+1) it competed with the firmware's answer on this CPU (3-4 of the ~25
                # missed ticks of a realtime batting run fell on those ticks). So do the disturbances that
                # came during the tick, and their acknowledging Status (DEFERRED).
                outputs = publish_all_but_measurements(transport, outputs)
                state = take_deferred(state, transport)
                sleep_until(deadline)  # State(k+1) goes out at t_k+1, not when it is ready
                now = time.perf_counter()
                lateness.append(max(0.0, now - deadline) * 1e6)
                published = max(now, deadline)
            for topic, message in outputs:
                transport.publish(topic, message)
    lateness_us = np.array(lateness) if lateness else np.zeros(1)
    return {
        "p50": float(np.percentile(lateness_us, 50)),
        "p99": float(np.percentile(lateness_us, 99)),
        "max": float(lateness_us.max()),
        "missed_ticks": missed,
    }


def warm_up_world(world: World) -> None:
    """Compile the world's contact and impact kernels: a ball 1 mm off the upright bat, flying into it."""
    x = np.zeros(12)
    reach, bat = world.reach_m, world.robot.pivot_m + np.array([0.0, 0.0, world.robot.arm_length_m])
    ball = np.concatenate([bat + np.array([reach + 1e-3, 0.0, 0.0]), [-5.0, 0.0, 0.0]])
    world_step(world, throw_ball(world, WorldState(x=x), ball_id=1, ball_state=ball), np.zeros(3), None, 1e-3, t_s=0.0)


WARM_UP_ROUNDS = 10
"""Ticks the warm-up rehearses: Python specialises a function's bytecode after a few calls (as the firmware's)."""


def warm_up(state: PlantState, transport: Transport) -> None:
    """Run the tick's path before the node announces itself: the start's State(0) (and update_state, a ball
    game's camera frame) built and encoded, then WARM_UP_ROUNDS ticks of a Command decoded, the robot (or the
    world) integrated and State(k+1) built and encoded — on a rehearsal copy of ``state``, so that nothing of it
    (counters, sequence numbers, the game's throws) reaches the run.

    Without it the first tick of a realtime run paid every first call: traced, State(0) went out 4-7 ms after
    the clock message and the first integration took 270-500 µs against ~45 warm (tick 0 was missed in 2 of 3
    runs of bench_stack)."""
    header = transport.rehearsal_header
    game = None if state.game is None else replace(state.game, now=WorldState(x=state.x.copy()), throws={}, rngs={})
    rehearsal = PlantState(robot=state.robot, plant=state.plant, dt_ns=state.dt_ns, end_tick=WARM_UP_ROUNDS,
                           header=lambda topic: header(NODE), update_period_ticks=state.update_period_ticks,
                           x=state.x.copy(), started=True, health=NodeHealth(NODE, NodeState.RUNNING), game=game)
    outputs = [*state_outputs(rehearsal), status(rehearsal)]  # what the clock's start sends
    for tick in range(WARM_UP_ROUNDS):
        for _, message in outputs:
            message.encode()
        command = msg.Command.fast(header("firmware"), tick=tick, torque=np.zeros(3), gain_schedule_id=0)
        _, outputs = step(rehearsal, transport.rehearse("command", command))


def ball_game(sc, plant: Plant) -> BallGame:
    """The world of a ball-game scenario: the default ball world with the scenario's camera, on ``plant``."""
    from tloc_core.ball import default_ball_world
    from tloc_core.game import make_game

    game = make_game(sc.params, default_ball_world(), perfect_camera=sc.camera == "perfect", plant=plant)
    return BallGame(world=game.world, ball_world=game.ball_world, seed=sc.seed)


LOCKSTEP_COMMAND_TIMEOUT_MS = 15_000.0
"""In lockstep a command may be late for good reasons: the firmware waits for the optimiser, and on a
loaded machine (three stacks on two CPUs in the test suite) an update can take hundreds of ms; a zero
torque tick then would make the run differ from the reference, as it once did with 500 ms here. A dead
firmware is seen at once through its liveliness token, so this only catches a hung one: longer than
the firmware's own wait for the optimiser (10 s)."""
REALTIME_COMMAND_TIMEOUT_MS = 100.0
"""How long a realtime plant waits for a late command before it declares the firmware lost: longer
than the host's stalls of the plant-firmware chain (up to ~60 ms seen on this VM), short enough that
a stopped firmware costs the clock one tenth of a second once."""

SPIN_S = 100e-6
"""sleep_until sleeps to this close to the time and polls the clock for the rest: a sleep on this VM
wakes 50-100 µs late (timer slack and the wake-up), a poll of 100 µs costs 10 % of a CPU."""


def sleep_until(t: float) -> None:
    """Return at perf_counter time t [s], within a few µs (or at once if it has passed)."""
    while (remaining := t - time.perf_counter()) > SPIN_S:
        time.sleep(remaining - SPIN_S)
    while time.perf_counter() < t:
        pass


def main(argv: list[str] | None = None) -> int:
    from nodes.run.scenarios import plant_for

    parser = node_parser("python -m nodes.plant", __doc__.split("\n\n")[0], run_config=True)
    add_spin_argument(parser)
    parser.add_argument("--end-tick", type=int, help="last tick (default: the scenario's end)")
    parser.add_argument("--command-timeout-ms", type=POSITIVE,
                        help="no command for this long [wall ms] while the firmware is alive: zero torque (default: "
                             f"{LOCKSTEP_COMMAND_TIMEOUT_MS:.0f} in lockstep, {REALTIME_COMMAND_TIMEOUT_MS:.0f} in realtime)")
    args = parser.parse_args(argv)
    setup_logging(NODE, args.log_level)
    from nodes.bus.transport import ZenohTransport

    config, bus = configured(parser, args)
    sc, params, mode = config.scenario, config.params, config.mode
    robot, plant = plant_for(sc, config.plant_params())
    state_end = args.end_tick if args.end_tick is not None else sc.end_tick
    install_stop_handler()
    health = NodeHealth(NODE, NodeState.WAITING)
    transport = ZenohTransport(bus, NODE, subscribe=("command", "disturbance", "clock", "status", "throw"), watch=True,
                               defer=DEFERRED if mode == "realtime" else (),
                               spin_s=spin_seconds(args, mode), realtime=mode == "realtime",
                               gates={"status": unheard_peers_gate(health)},
                               publish=("state", "update_state", "status", *(("camera", "impact") if sc.ball_game else ())))
    state = PlantState(robot=robot, plant=plant, dt_ns=params.timing.firmware_period_ns, end_tick=state_end,
                       header=transport.header, update_period_ticks=params.timing.ticks_per_update,
                       game=ball_game(sc, plant) if sc.ball_game else None, health=health)
    try:
        plant_step(plant, state.x, np.zeros(3), None, 1e-3)  # compile before announcing 'ready'
        if state.game is not None:
            warm_up_world(state.game.world)
        warm_up(state, transport)
        settle_after_warm_up()
        try:
            transport.announce()
        except DuplicateRole as error:
            log.error("refusing to start: %s", error)
            return EXIT_DUPLICATE
        transport.publish("status", status_message(state.health, state.header("status"), 0))
        timeout = (args.command_timeout_ms if args.command_timeout_ms is not None else
                   LOCKSTEP_COMMAND_TIMEOUT_MS if mode == "lockstep" else REALTIME_COMMAND_TIMEOUT_MS) * 1e-3
        if mode == "lockstep":
            run_lockstep(state, transport, command_timeout_s=timeout, stop=lambda: False)
        else:
            stats = run_realtime(state, transport, command_timeout_s=timeout, stop=lambda: False)
            state.health.counters.update({f"lateness_{k}_us": int(round(v)) for k, v in stats.items() if k != "missed_ticks"})
            state.health.counters["missed_ticks"] = stats["missed_ticks"]
            log.info("tick lateness p50 %.0f µs, p99 %.0f µs, max %.0f µs, missed %d",
                     stats["p50"], stats["p99"], stats["max"], stats["missed_ticks"])
        if state.health.state != NodeState.FAILED:
            state.health.state = NodeState.STOPPED
        transport.publish("status", status_message(state.health, state.header("status"), state.sim_time_ns))
        log.info("done at tick %d", state.tick)
        time.sleep(0.2)  # let the last messages leave before the session closes
    except StopRequested:
        log.info("stopped at tick %d", state.tick)
    finally:
        transport.close()
    return 1 if state.health.state == NodeState.FAILED else 0


if __name__ == "__main__":
    raise SystemExit(main())
