"""The firmware node: every tick, u = K̄ₖ·(xₖ, 1) from the latest gain schedule. Nothing else.

    python -m nodes.firmware --config FILE | --connect ENDPOINT

(launch starts it with --config <run dir>/run-config.json; on another host ``--connect ENDPOINT``
suffices: the run configuration — mode, latency, settings, robot — comes from the bus.)

It imports nothing from the optimiser: it knows gain schedules, not how they
are made. Without a schedule covering the tick (none yet, or past its last
step) it commands tloc_core.firmware.SAFE_COMMAND (zero torque).

Lockstep: at the ticks where an optimiser update is due (k − D a multiple of
the 50-tick update period) the firmware waits for the optimiser's answer for
that tick — a schedule with first_tick = k, or an empty acknowledgement —
unless the optimiser's liveliness token is gone (then it goes on with the
last schedule, and says so on Status). Realtime: it never waits; it takes a
schedule in right after its next Command has gone out, in the slack before
the following State (decoding 100-200 kB took 250-330 µs of the tick CPU
on a loaded 2-core VM: a State that came meanwhile had its Command after the
tick's deadline), and the schedule applies from the next tick it covers.
That intake and its Status run in the background (nodes.run.placement.background,
one SCHED_FIFO priority lower): at the tick's priority they would hold up the Command just sent.

A hit's schedule (``ends_at_impact``, a tracker's goal) is dropped at the
first State whose impact count has risen: the goal is over, and the
schedule's last, steepest gains applied to the state just after the impact
(the link velocities jumped) would ask for huge torques. Until the next
schedule begins the firmware commands zero torque, as the in-process game's.
"""

from __future__ import annotations

import logging
import time
from bisect import insort
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nodes.bus.node import (
    POSITIVE,
    STATUS_PERIOD_TICKS,
    Heartbeat,
    IdleTimer,
    NodeHealth,
    Output,
    add_spin_argument,
    configured,
    housekeeping,
    install_stop_handler,
    node_parser,
    serve,
    setup_logging,
    spin_seconds,
    status_message,
    unheard_peers_gate,
)
from nodes.bus.transport import Event, PeerAlive, PeerLost, Received, Transport
from nodes.run.placement import background
from protocol import messages as msg
from protocol.messages import Header, NodeState
from tloc_core.checks import all_finite
from tloc_core.firmware import SAFE_COMMAND, firmware_step
from tloc_core.schedule import GainSchedule

log = logging.getLogger("tloc.firmware")

NODE = "firmware"


@dataclass
class FirmwareState:
    """What the firmware holds.

    Attributes:
        lockstep: wait for the optimiser's answer at update ticks.
        latency_ticks: D, the optimiser's latency (schedules from update k start at k + D).
        update_period_ticks: ticks between optimiser updates (50).
        header: next header for a topic.
        active: the schedule in use.
        pending: received schedules not yet due, by first tick.
        answered: update ticks the optimiser has answered (schedule or acknowledgement).
        waiting: the State held while waiting for the optimiser.
        optimiser_alive: whether the optimiser's liveliness token is present.
        scheduled: a schedule has covered a tick already (safe commands from then on are counted apart).
        status_due: the Status of every STATUS_PERIOD_TICKS-th tick (not tick 0) is to go out after the tick's Command
            (``publish``): built on the Command's way, it took ~60 µs of it.
        tick_ns: the firmware's period [ns].
        state_received_ns: when the latest State reached this node (its callback, CLOCK_MONOTONIC) [ns]; 0: none yet.
    """

    lockstep: bool
    latency_ticks: int
    update_period_ticks: int
    header: Callable[[str], Header]
    active: GainSchedule | None = None
    pending: list[tuple[int, int, GainSchedule]] = field(default_factory=list)
    answered: set[int] = field(default_factory=set)
    waiting: msg.State | None = None
    optimiser_alive: bool = False
    hits: set[int] = field(default_factory=set)  # ids of the schedules that end at an impact
    impacts: int = 0  # the impact count of the latest State
    scheduled: bool = False
    status_due: bool = False
    sim_time_ns: int = 0
    health: NodeHealth = field(default_factory=lambda: NodeHealth(NODE, NodeState.RUNNING))
    tick_ns: int = 1_000_000
    state_received_ns: int = 0


INTAKE_NS = 450_000
"""What a realtime firmware leaves for taking a gain schedule in (decoding and checking 100-200 kB: ~110 µs warm,
389 µs traced with cold caches) before the next State is due."""


def intake_fits(state: FirmwareState, now_ns: int) -> bool:
    """Whether a realtime firmware may take in a waiting gain schedule now: the next State, due one tick after the
    latest came, is INTAKE_NS or more away — or overdue by a tick (the plant is not ticking; waiting gains nothing).

    Else the schedule waits for the next Command. Begun late, an intake held the next State in the inbox: traced,
    a schedule taken in from 159 µs after State(k+1)'s put (the background priority had kept the thread off the
    CPU through the slack) held that State until 652 µs, and tick k+1 was missed. A tick's schedule is due
    D = latency_ticks after its update and arrives a few ticks before: a tick's wait costs nothing."""
    elapsed = now_ns - state.state_received_ns
    return not state.state_received_ns or elapsed <= state.tick_ns - INTAKE_NS or elapsed >= 2 * state.tick_ns


def _due(state: FirmwareState, tick: int) -> bool:
    k = tick - state.latency_ticks
    return k >= 0 and k % state.update_period_ticks == 0


def _schedule(m: msg.GainSchedule) -> GainSchedule:
    return GainSchedule(schedule_id=m.id, first_tick=m.first_tick, gains=m.gains, forecast=m.forecast, goal_id=m.goal_id)


def command(state: FirmwareState, s: msg.State) -> list[Output]:
    """Command(k) for State(k): drop a hit's schedule if the ball was hit, promote the schedules due by k,
    then u = K̄ₖ·(xₖ, 1)."""
    if s.impacts > state.impacts:
        state.impacts = s.impacts
        if state.active is not None and state.active.schedule_id in state.hits:
            state.active = None
            state.health.counters["schedules_ended_at_impact"] += 1
    while state.pending and state.pending[0][0] <= s.tick:
        _, _, state.active = state.pending.pop(0)
    u, covered = firmware_step(state.active, s.tick, s.x)
    c = state.health.counters
    if not all_finite(u):
        # K̄ₖ·(xₖ, 1) overflowed (a state of ~1e308, diverged or forged): no torque to command but the safe one.
        if not c["nonfinite_commands"]:
            state.health.error(log, f"tick {s.tick}: u = K·(x, 1) = {u.tolist()} is not finite (|x| up to "
                                    f"{float(np.max(np.abs(s.x))):.3g}): commanding zero torque", "nonfinite_commands")
        else:
            c["nonfinite_commands"] += 1
        u, covered = SAFE_COMMAND.copy(), False
    c["commands"] += 1
    if not covered:
        c["safe_commands"] += 1
        if state.scheduled:
            # Expected only before the first schedule applies (and on the end tick, past the last goal):
            # any other is a tick on which the robot was left without control.
            c["safe_commands_after_schedule"] += 1
    state.scheduled |= covered
    state.answered.discard(s.tick)
    state.sim_time_ns = s.sim_time_ns
    state.status_due |= s.tick % STATUS_PERIOD_TICKS == 0 and s.tick > 0  # not at tick 0, where every path is still cold
    return [(
        "command",
        msg.Command.fast(state.header("command"), tick=s.tick, torque=u,
                         gain_schedule_id=state.active.schedule_id if covered else 0),
    )]


def due_status(state: FirmwareState) -> list[Output]:
    """The Status due after a Command (``status_due``), once."""
    if not state.status_due:
        return []
    state.status_due = False
    return [status(state)]


def status(state: FirmwareState) -> Output:
    return ("status", status_message(state.health, state.header("status"), state.sim_time_ns))


def step(state: FirmwareState, event: Event) -> tuple[FirmwareState, list[Output]]:
    """The firmware's reaction to one event (updates ``state`` in place and returns it)."""
    c = state.health.counters
    if (done := housekeeping(state.health, event, lambda: status(state), log)) is not None:
        return state, done
    if isinstance(event, PeerAlive) and event.node == "optimiser":
        state.optimiser_alive = True
        c["optimiser_alive"] = 1  # the goal node starts a lockstep run only once the firmware sees it
        return state, [status(state)]
    if isinstance(event, PeerLost) and event.node == "optimiser":
        state.optimiser_alive = False
        c["optimiser_alive"] = 0
        state.health.error(log, "optimiser lost: going on with the last gain schedule", "optimiser_lost")
        held, state.waiting = state.waiting, None
        return state, ([status(state)] + (command(state, held) if held is not None else []))
    if not isinstance(event, Received):
        return state, []
    m = event.message
    if event.topic == "gains":
        c["schedules"] += 1
        state.answered.add(m.first_tick)
        if m.ends_at_impact:
            state.hits.add(m.id)
        if m.horizon > 0:
            insort(state.pending, (m.first_tick, m.id, _schedule(m)), key=lambda item: (item[0], item[1]))
        else:
            c["acknowledgements"] += 1
        if state.waiting is not None and state.waiting.tick in state.answered:
            held, state.waiting = state.waiting, None
            return state, command(state, held)
        return state, []
    if event.topic == "state":
        state.state_received_ns = event.receive_ns
        if state.health.cpu_since_ns is None:
            state.health.start_cpu_clock()  # the run's first tick
        if state.lockstep and state.optimiser_alive and _due(state, m.tick) and m.tick not in state.answered:
            state.waiting = m  # the optimiser's answer for this tick is on its way
            c["waits"] += 1
            return state, []
        return state, command(state, m)
    return state, []


def run(state: FirmwareState, transport: Transport, *, optimiser_timeout_s: float) -> None:
    """Serve until stopped; a held State waits for the optimiser at most optimiser_timeout_s of waiting (IdleTimer)."""
    idle = IdleTimer()
    heartbeat = Heartbeat()
    while True:
        if transport.deferred_waiting():  # realtime: the schedules, once the last event's Command is out
            with background():  # the next tick's chain goes first (nodes.run.placement.background)
                # Asked once this thread runs again at its lower priority, which may be late in the tick.
                if intake_fits(state, time.monotonic_ns()):
                    for deferred in transport.deferred():
                        state, outputs = step(state, deferred)
                        publish(transport, outputs, state)
        was_waiting = state.waiting is not None
        event = idle.receive(transport, 0.05)
        if event is None:
            if heartbeat.due():
                transport.publish(*status(state))
            if was_waiting and idle.idle_s > optimiser_timeout_s:
                state.health.error(log, f"no answer from the optimiser for tick {state.waiting.tick} within "
                                   f"{optimiser_timeout_s:.1f} s: going on with the last schedule", "optimiser_late")
                held, state.waiting = state.waiting, None
                outputs = command(state, held)
            else:
                continue
        else:
            state, outputs = step(state, event)
        if not was_waiting:
            idle.reset()  # the wait for the answer starts now, if it does
        publish(transport, outputs, state)


def publish(transport: Transport, outputs: list[Output], state: FirmwareState) -> None:
    """The Commands among ``outputs`` first, at the tick's priority; the rest (Status), and a Status due, built
    only now, in the background."""
    for topic, message in outputs:
        if topic == "command":
            transport.publish(topic, message)
    rest = [(topic, message) for topic, message in outputs if topic != "command"]
    if rest or state.status_due:
        with background():
            for topic, message in rest + due_status(state):
                transport.publish(topic, message)


WARM_UP_ROUNDS = 10
"""How often the warm-up runs the tick's path: Python specialises a function's bytecode after a few calls."""


def warm_up(state: FirmwareState, transport: Transport, *, horizon: int = 300) -> None:
    """Run the tick's path on made-up messages before the node announces itself: a gain schedule of
    ``horizon`` steps decoded and taken in, a State decoded, its Command computed and encoded — on a
    rehearsal copy of ``state``, so that nothing of it (counters, sequence numbers) reaches the run.

    Run cold, the first State of a realtime run took ~430 µs of the firmware's CPU against ~60 warm
    (traced, ftrace on the tick CPU), and its Command came after the tick's deadline in 2 of 6 runs.
    """
    firmware_step(None, 0, np.zeros(12))  # the compiled kernels
    header = transport.rehearsal_header
    schedule = msg.GainSchedule(header=header("optimiser"), id=1, first_tick=0, gains=np.zeros((horizon, 3, 13)),
                                forecast=np.zeros((horizon + 1, 12)), goal_id=1, timing=msg.OptimiserTiming(
                                    forecast_ms=0.0, linearise_ms=0.0, discretise_ms=0.0, dp_ms=0.0, total_ms=0.0))
    for tick in range(WARM_UP_ROUNDS):
        rehearsal = FirmwareState(lockstep=False, latency_ticks=state.latency_ticks,
                                  update_period_ticks=state.update_period_ticks, header=lambda topic: header(NODE))
        s = msg.State.fast(header("plant"), tick=tick, sim_time_ns=tick * 1_000_000, x=np.zeros(12),
                           bat_position=np.zeros(3), bat_velocity=np.zeros(3), impacts=0)
        for topic, message in (("gains", schedule), ("state", s)):
            _, outputs = step(rehearsal, transport.rehearse(topic, message))
            for _, output in outputs:
                output.encode()


def main(argv: list[str] | None = None) -> int:
    parser = node_parser("python -m nodes.firmware", __doc__.split("\n\n")[0], run_config=True)
    add_spin_argument(parser)
    parser.add_argument("--optimiser-timeout-s", type=POSITIVE, default=10.0,
                        help="lockstep: longest wait for the optimiser's answer before going on (default: %(default)s)")
    args = parser.parse_args(argv)
    setup_logging(NODE, args.log_level)
    from nodes.bus.transport import ZenohTransport

    config, bus = configured(parser, args)
    install_stop_handler()
    health = NodeHealth(NODE, NodeState.RUNNING)
    realtime = config.mode == "realtime"
    transport = ZenohTransport(bus, NODE, subscribe=("state", "gains", "status"), watch=True,
                               spin_s=spin_seconds(args, config.mode), realtime=realtime,
                               gates={"status": unheard_peers_gate(health)}, defer=("gains",) if realtime else (),
                               publish=("command", "status"))
    state = FirmwareState(lockstep=config.mode == "lockstep", latency_ticks=config.latency_ms,
                          update_period_ticks=config.params.timing.ticks_per_update, header=transport.header, health=health,
                          tick_ns=config.params.timing.firmware_period_ns)
    return serve(transport, state.health, lambda: status(state),
                 lambda: run(state, transport, optimiser_timeout_s=args.optimiser_timeout_s), log,
                 warm_up=lambda: warm_up(state, transport))


if __name__ == "__main__":
    raise SystemExit(main())
