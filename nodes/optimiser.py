"""The optimiser node: one Algorithm 1 iteration every 50 ms from the measured state.

    python -m nodes.optimiser --config FILE | --connect ENDPOINT

(launch starts it with --config <run dir>/run-config.json; on another host ``--connect ENDPOINT``
suffices: the run configuration — mode, latency, settings, robot — comes from the bus.)

It keeps the goals it has received by id: a higher revision of a known id
replaces that goal (a refined prediction of the same ball), new ids queue up
by their time T. A revision not above the one held (queued, or the
optimiser's goal, even once its T has passed) is stale: rejected, logged and
counted (``goals_stale``), unless it is an identical re-send. At
every update tick k it plans for the earliest goal still ahead (T > k + D)
and publishes a GainSchedule from tick k + D; with nothing to plan it
publishes an empty schedule (N = 0) as the update's acknowledgement. A
refinement of the goal being planned for warm-starts the next update from
the optimiser's current plan (tloc_core.optimiser); a new id starts from the
initial guess.
It hears the plant's States on ``update_state``, which carries those of the
update ticks only, not on the 1 kHz ``state``.

A goal's last update plans the following goal too, when the next update's
schedule would only start after T (realtime, or a lockstep latency D that
puts T between two updates' first ticks): the *hand-over*, planned from the
state the current schedule forecasts at T and applying from T. Without it the
firmware would hold its safe (zero-torque) command from T until the next
update's schedule arrives: at least D ticks, with the robot at speed right
after a hit. In lockstep it is published before the update's own schedule,
so the firmware, waiting for that answer, has it before it goes on
(deterministic); in realtime after it, so it does not delay it.

In a ball game (a scenario with throws) the goals come from the tracker, refined at
every camera frame. In lockstep the optimiser then plans an update tick only
once it has the tracker's answer to that tick's frame (``BallEstimate``) and
every goal revision that answer names (they travel on another key, and
Zenoh keeps the order per key only), so a run is deterministic; in realtime
it plans at once with the goals it has. When a BallEstimate's impact count
rises it forgets the disturbance estimate before its next update: an impact
is no constant torque.

Bad goals (T not after the current time, or more than --max-horizon-s
after it: the plan's arrays grow with T; NaN or T beyond the protocol's
longest run never get past decoding) are reported on Status and ignored; an unreachable p is not an
error: the distance is minimised, as the paper says. Updates that take
longer than the 50 ms budget are counted as overruns.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nodes.bus.node import (
    STATUS_PERIOD_TICKS,
    NodeHealth,
    Output,
    configured,
    housekeeping,
    install_stop_handler,
    node_parser,
    serve,
    setup_logging,
    status_message,
    step_loop,
)
from nodes.bus.transport import Event, Received, Transport
from protocol import messages as msg
from protocol.messages import Header, NodeState
from tloc_core.optimiser import Goal, Optimiser, warm_up
from tloc_core.params import Timing, Weights

log = logging.getLogger("tloc.optimiser")

NODE = "optimiser"

MAX_HORIZON_S = 10.0
"""Default longest horizon T - now a goal may ask for [s]: the plan holds about 4 kB per tick of
horizon (states, linearisation, gains, value function), so 10 s is ~40 MB; the paper's goals are
under 1 s ahead, batting's last one 3.6 s after the start."""


@dataclass(frozen=True)
class HandOver:
    """A plan still to make for the goal after the current one: from the state the current
    schedule forecasts at first_tick (the current goal's T), x (12,)."""

    goal: msg.Goal
    first_tick: int
    x: np.ndarray


@dataclass
class OptimiserNodeState:
    """What the optimiser node holds.

    Attributes:
        optimiser: Algorithm 1 (tloc_core).
        timing: periods.
        latency_ticks: D: a schedule built from State(k) applies from k + D.
        lockstep: update exactly at the update ticks (else: at the first state past each).
        header: next header for a topic.
        goals: received goals by id.
        planning: id of the goal the optimiser is planning for.
        planned: ids of every goal planned for so far.
        last_tick: latest state tick seen (on update_state: at most one update period behind).
        next_update_tick: realtime: the next update is due at the first state from here.
        handover: the hand-over still to plan after this update, if any.
        await_tracker: lockstep ball game: plan an update tick only once the tracker answered its frame.
        tracked: the tracker's answers by update tick (await_tracker).
        held: the State of an update tick waiting for the tracker's answer.
        impacts: the impact count last heard from the tracker.
        forget: an impact happened since the last update: forget the disturbance estimate first.
        refused: the highest revision of each goal id rejected (stale, or T not ahead): an answer naming
            it is complete all the same.
        max_horizon_ticks: goals more than this many ticks ahead of the current time are rejected.
    """

    optimiser: Optimiser
    timing: Timing
    latency_ticks: int
    lockstep: bool
    header: Callable[[str], Header]
    goals: dict[int, msg.Goal] = field(default_factory=dict)
    planning: tuple | None = None  # what the optimiser plans for: _goal_key of that goal
    planned: set[int] = field(default_factory=set)  # ids of the goals planned for at least once
    last_tick: int = -1
    next_update_tick: int = 0
    handover: HandOver | None = None
    max_horizon_ticks: int = round(MAX_HORIZON_S * 1e3)
    health: NodeHealth = field(default_factory=lambda: NodeHealth(NODE, NodeState.WAITING))
    await_tracker: bool = False
    tracked: dict[int, msg.BallEstimate] = field(default_factory=dict)
    held: msg.State | None = None
    impacts: int = 0
    forget: bool = False
    refused: dict[int, int] = field(default_factory=dict)  # id -> highest revision rejected

    @property
    def period(self) -> int:
        return self.timing.ticks_per_update


def goal_tick(state: OptimiserNodeState, goal: msg.Goal) -> int:
    return round(goal.hit_time_ns / state.timing.firmware_period_ns)


def status(state: OptimiserNodeState) -> Output:
    t = max(0, state.last_tick) * state.timing.firmware_period_ns
    return ("status", status_message(state.health, state.header("status"), t))


def _receive_goal(state: OptimiserNodeState, goal: msg.Goal) -> list[Output]:
    previous = state.goals.get(goal.id)
    held = _held_revision(state, goal.id)
    if held is not None and goal.revision <= held:
        if previous is not None and _goal_key(previous) == _goal_key(goal):
            log.debug("goal %d revision %d re-sent, unchanged", goal.id, goal.revision)
        else:
            state.health.error(
                log,
                f"goal {goal.id} revision {goal.revision}: stale, revision {held} was received "
                "(a refinement needs a higher revision); ignored",
                "goals_stale",
            )
        _refuse(state, goal)
        return [status(state)]
    now = max(state.last_tick, 0) if state.last_tick >= 0 else -1
    T = goal_tick(state, goal)
    if T <= now + state.latency_ticks:
        state.health.error(
            log,
            f"goal {goal.id}: expected T after the current time {max(now, 0) * 1e-3:.3f} s"
            f"{f' + latency {state.latency_ticks} ms' if state.latency_ticks else ''}, got T = {goal.hit_time_ns * 1e-9:.3f} s; ignored",
            "goals_rejected",
        )
        _refuse(state, goal)
        return [status(state)]
    if T - max(now, 0) > state.max_horizon_ticks:
        state.health.error(
            log, f"goal {goal.id}: expected T at most {state.max_horizon_ticks * 1e-3:.3f} s (--max-horizon-s) after the "
                 f"current time {max(now, 0) * 1e-3:.3f} s, got T = {goal.hit_time_ns * 1e-9:.3f} s; ignored", "goals_rejected")
        return [status(state)]
    state.goals[goal.id] = goal
    state.health.counters["goals_received"] += 1
    state.health.counters["goals_known"] = len(state.goals)
    log.info("goal %d revision %d %s: p %s m, v %s m/s, T %.3f s", goal.id, goal.revision,
             "queued" if previous is None else "refined", goal.position.tolist(), goal.velocity.tolist(),
             goal.hit_time_ns * 1e-9)
    return [status(state)]


def _refuse(state: OptimiserNodeState, goal: msg.Goal) -> None:
    state.refused[goal.id] = max(goal.revision, state.refused.get(goal.id, -1))


def _held_revision(state: OptimiserNodeState, goal_id: int) -> int | None:
    """The revision of ``goal_id`` held: queued, or else the optimiser's goal (its T may have passed); None if neither."""
    if goal_id in state.goals:
        return state.goals[goal_id].revision
    current = state.optimiser.goal
    return current.revision if current is not None and current.goal_id == goal_id else None


def _earliest_goal_after(state: OptimiserNodeState, tick: int) -> msg.Goal | None:
    """The goal due first after ``tick`` (ties by id), or None."""
    later = [g for g in state.goals.values() if goal_tick(state, g) > tick]
    return min(later, key=lambda g: (goal_tick(state, g), g.id)) if later else None


def _active_goal(state: OptimiserNodeState, tick: int) -> msg.Goal | None:
    """The earliest goal still ahead of the first planned tick."""
    ahead = _earliest_goal_after(state, tick + state.latency_ticks)
    for gid in [gid for gid, g in state.goals.items() if goal_tick(state, g) <= tick]:
        goal = state.goals.pop(gid)  # its time has come and gone
        if gid not in state.planned:
            # Accepted (its T was ahead of the last state this node had heard of) but never planned for.
            state.health.error(log, f"goal {gid}: its time T = {goal.hit_time_ns * 1e-9:.3f} s passed before it "
                                    "could be planned for; dropped", "goals_missed")
    state.health.counters["goals_known"] = len(state.goals)
    return ahead


def _goal_key(goal: msg.Goal) -> tuple:
    """A goal's identity and content: a re-sent identical goal changes nothing, a refined one replans."""
    return (goal.id, goal.revision, goal.position.tobytes(), goal.velocity.tobytes(), goal.hit_time_ns,
            goal.q_p, goal.q_v, goal.q_vib, goal.r_tau)


def _acknowledge(state: OptimiserNodeState, first_tick: int, x: np.ndarray) -> msg.GainSchedule:
    state.health.counters["acknowledgements"] += 1
    return msg.GainSchedule(
        header=state.header("gains"), id=_next_id(state), first_tick=first_tick,
        gains=np.zeros((0, 3, 13)), forecast=x[None, :], goal_id=0,
        timing=msg.OptimiserTiming(forecast_ms=0.0, linearise_ms=0.0, discretise_ms=0.0, dp_ms=0.0, total_ms=0.0),
    )


def _next_id(state: OptimiserNodeState) -> int:
    state.health.counters["schedules"] += 1
    return int(state.health.counters["schedules"])


def _plan_for(state: OptimiserNodeState, goal: msg.Goal, tick: int) -> None:
    """Make ``goal`` the optimiser's goal, unless it already is. The next update warm-starts from the
    optimiser's plan if the goal is the same or a refinement of the one planned for, else starts afresh."""
    key = _goal_key(goal)
    if state.planning == key:
        return
    weights = Weights(q_p=goal.q_p, q_v=goal.q_v, q_vib=goal.q_vib, r_tau=goal.r_tau)
    state.optimiser.set_goal(Goal(p_m=goal.position, v_mps=goal.velocity, T_tick=goal_tick(state, goal),
                                  weights=weights, goal_id=goal.id, revision=goal.revision))
    state.planning = key
    state.planned.add(goal.id)
    state.health.counters["goals_planned"] = len(state.planned)
    log.info("planning for goal %d revision %d from tick %d", goal.id, goal.revision, tick)


def _schedule_message(state: OptimiserNodeState, schedule, goal: msg.Goal) -> msg.GainSchedule:
    """The GainSchedule message of one optimiser update, counted (updates, overruns, time)."""
    t = schedule.timings
    c = state.health.counters
    c["updates"] += 1
    if t.total_ms > state.timing.optimiser_period_s * 1e3:
        c["overruns"] += 1
        log.warning("update from tick %d took %.1f ms, over the %.0f ms budget", schedule.first_tick, t.total_ms,
                    state.timing.optimiser_period_s * 1e3)
    c["update_us_total"] += int(t.total_ms * 1e3)
    c["update_us_max"] = max(c["update_us_max"], int(t.total_ms * 1e3))
    return msg.GainSchedule(
        header=state.header("gains"), id=_next_id(state), first_tick=schedule.first_tick,
        gains=schedule.gains, forecast=schedule.forecast, goal_id=goal.id, ends_at_impact=goal.ends_at_impact,
        timing=msg.OptimiserTiming(forecast_ms=t.forecast_ms, linearise_ms=t.linearise_ms,
                                   discretise_ms=t.discretise_ms, dp_ms=t.dp_ms, total_ms=t.total_ms),
    )


def update(state: OptimiserNodeState, s: msg.State) -> list[Output]:
    """One Algorithm 1 update from State(k), as a GainSchedule from k + D (and a hand-over to plan, if due)."""
    k = s.tick
    first_tick = k + state.latency_ticks
    goal = _active_goal(state, k)
    if goal is None:
        state.health.state = NodeState.WAITING
        return [("gains", _acknowledge(state, first_tick, s.x))]
    started = state.health.state != NodeState.RUNNING
    state.health.state = NodeState.RUNNING
    try:
        _plan_for(state, goal, k)
        if state.forget:
            state.optimiser.forget_disturbance()
            state.forget = False
        schedule = state.optimiser.update(s.x, k, latency_ticks=state.latency_ticks)
    except ValueError as error:
        state.health.error(log, f"update at tick {k} for goal {goal.id}: {error}", "update_errors")
        return [("gains", _acknowledge(state, first_tick, s.x)), status(state)]
    T = goal_tick(state, goal)
    if T < first_tick + state.period and (following := _earliest_goal_after(state, T)) is not None:
        # The next update's schedule starts after T: this is the goal's last one.
        state.handover = HandOver(following, T, schedule.forecast[-1])
    # Status on a state change and every STATUS_PERIOD_TICKS, not after every update: every node hears it, the
    # tick CPU's two on the heels of the schedule (traced realtime batting, four alternating pairs: the p90 of
    # the ticks a schedule arrived in 1.27-1.45x the others' without it, 1.58-1.59x with it).
    due = started or k % STATUS_PERIOD_TICKS == 0
    return [("gains", _schedule_message(state, schedule, goal)), *([status(state)] if due else [])]


def hand_over(state: OptimiserNodeState) -> list[Output]:
    """Plan the hand-over noted by the last update: the following goal from its forecast state at T."""
    h, state.handover = state.handover, None
    goal = None if h is None else state.goals.get(h.goal.id)  # its latest revision
    if goal is None:
        return []  # nothing noted, or the goal has been dropped since
    try:
        _plan_for(state, goal, h.first_tick)
        schedule = state.optimiser.update(h.x, h.first_tick, measured=False)
    except ValueError as error:
        state.health.error(log, f"hand-over at tick {h.first_tick} to goal {goal.id}: {error}", "update_errors")
        return [status(state)]
    state.health.counters["handovers"] += 1
    return [("gains", _schedule_message(state, schedule, goal))]


def step(state: OptimiserNodeState, event: Event) -> tuple[OptimiserNodeState, list[Output]]:
    """The optimiser node's reaction to one event (updates ``state`` in place and returns it)."""
    if (done := housekeeping(state.health, event, lambda: status(state), log)) is not None:
        return state, done
    if not isinstance(event, Received):
        return state, []
    m = event.message
    outputs: list[Output] = []
    if event.topic == "goal":
        outputs = _receive_goal(state, m)
    if event.topic == "ball":
        state.tracked[m.tick] = m
        if m.impacts > state.impacts:
            state.impacts, state.forget = m.impacts, True
            state.health.counters["impacts"] = m.impacts
    if event.topic == "update_state":
        state.last_tick = max(state.last_tick, m.tick)
        if not update_due(state, m.tick):
            return state, []
        if state.await_tracker and state.lockstep and not _tracker_answered(state, m.tick):
            state.held = m  # the tracker's answer to this tick's frame (or a goal it names) is on its way
            state.health.counters["tracker_waits"] += 1
            return state, []
        return state, _update_at(state, m)
    if event.topic in ("ball", "goal") and state.held is not None and _tracker_answered(state, state.held.tick):
        held, state.held = state.held, None
        return state, outputs + _update_at(state, held)
    return state, outputs


def _tracker_answered(state: OptimiserNodeState, tick: int) -> bool:
    """Whether the tracker's answer to the frame of ``tick`` and every goal revision it names are in."""
    answer = state.tracked.get(tick)
    if answer is None:
        return False
    def known(goal_id: int) -> int:
        held = _held_revision(state, goal_id)
        return max(-1 if held is None else held, state.refused.get(goal_id, -1))

    return all(known(goal_id) >= answer.revision for goal_id in answer.goals)


def _update_at(state: OptimiserNodeState, m: msg.State) -> list[Output]:
    """The update for State(k) (and, in lockstep, the hand-over it notes, published before its answer)."""
    state.tracked = {t: a for t, a in state.tracked.items() if t > m.tick}
    state.next_update_tick = (m.tick // state.period + 1) * state.period
    outputs = update(state, m)
    if state.lockstep and state.handover is not None:
        outputs = hand_over(state) + outputs  # before this update's answer: the firmware waits for that
    return outputs


def update_due(state: OptimiserNodeState, tick: int) -> bool:
    """Whether State(tick) starts an update: in lockstep exactly the update ticks, in realtime
    the first state from each update tick on (a late or missing state must not skip an update)."""
    return tick % state.period == 0 if state.lockstep else tick >= state.next_update_tick


def _realtime_hand_over(state: OptimiserNodeState) -> list[Output]:
    """Realtime: the hand-over goes out after this update's schedule, not before."""
    return hand_over(state) if state.handover is not None else []


def run(state: OptimiserNodeState, transport: Transport) -> None:
    step_loop(state, transport, step, status, after=_realtime_hand_over)


def main(argv: list[str] | None = None) -> int:
    parser = node_parser("python -m nodes.optimiser", __doc__.split("\n\n")[0], run_config=True)
    parser.add_argument("--max-horizon-s", type=float, default=MAX_HORIZON_S,
                        help="reject goals more than this far ahead of the current sim time [s] (default: %(default)s; "
                             "a ball game: at least its length, whose hold goals are all known before tick 0)")
    args = parser.parse_args(argv)
    if not 0 < args.max_horizon_s <= 3600:
        parser.error(f"--max-horizon-s: expected 0 < seconds <= 3600, got {args.max_horizon_s}")
    setup_logging(NODE, args.log_level)
    from nodes.bus.transport import ZenohTransport

    config, bus = configured(parser, args)
    params, settings, sc = config.params, config.settings, config.scenario
    install_stop_handler()
    transport = ZenohTransport(bus, NODE, subscribe=("update_state", "goal", "status", "ball"), publish=("gains", "status"))
    horizon_s = max(args.max_horizon_s, sc.end_tick * params.timing.firmware_period_s if sc.ball_game else 0.0)
    state = OptimiserNodeState(optimiser=Optimiser(params.robot, params.timing, settings=settings), timing=params.timing,
                               latency_ticks=config.latency_ms, lockstep=config.mode == "lockstep", header=transport.header,
                               max_horizon_ticks=round(horizon_s * 1e3), await_tracker=sc.ball_game)
    return serve(transport, state.health, lambda: status(state), lambda: run(state, transport), log,
                 warm_up=lambda: warm_up(params.robot, params.timing, settings))


if __name__ == "__main__":
    raise SystemExit(main())
