"""The tracker node: camera frames -> ball estimate -> intercept -> goal revisions (the computer's task layer).

    python -m nodes.tracker --config RUN.json

Every camera frame (``BallObservation``, from the plant at each update tick
of a ball game) goes through the functions the in-process game calls, in its
order: ``tloc_core.tracker.tracker_step`` (the EKF on the drag flight, then
the inverse rebound from the estimate to the throw's target), then
``tloc_core.game.refinement_declined`` and ``goal_from_intercept``. An
intercept worth playing becomes a goal: the first as a new goal id, then the
same id with the next revision (new p, v, T) at every frame; with each revision of
the hit the rest goal after it (upright, zero velocity, due 0.5 s after the
hit's T) is sent again at the same revision, so the optimiser can hand over to
it at the hit's last update as it does between any two goals. Goal ids:
1 000 000 · ball id + 1 for the hit and + 2 for the rest (the scenario's own
goals have the ids below). Once the hit's T has come the ball's frames change
nothing (the game takes none after the hand-over).

The filter assumes the plant's camera (the scenario's): its noise model is
the measurement covariance R. m_eff is taken at q(T) of the optimiser's latest schedule for the hit (its
forecast at the previous intercept's T), before the first one at the inverse
kinematics of p from upright.

Every frame gets exactly one answer on ``ball`` (``BallEstimate``): the
estimate, the intercept and the goals sent (ids and revision), or why none
were, and the frame's impact count. It is the acknowledgement the optimiser
waits for in lockstep before it plans the frame's tick, together with the
goals it names (Zenoh keeps the order per key, not across keys: a goal may
come after the estimate published after it), so that a lockstep run is
deterministic. The tracker itself, in lockstep, answers the frame of tick k
only once it has the optimiser's answer for the update at k − 50 (whose
forecast gives q(T)).

Bad input is answered, counted on Status and changes nothing: a throw that
is not physically possible (``throws_rejected``), a frame of an unknown or an
older ball, or from the past (``frames_rejected``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nodes.bus.node import (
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
from tloc_core.camera import CameraFrame
from tloc_core.game import Game, GameSettings, goal_from_intercept, refinement_declined
from tloc_core.optimiser import Goal
from tloc_core.schedule import GainSchedule
from tloc_core.throws import Throw, check_throw
from tloc_core.tracker import TrackerState, tracker_step

log = logging.getLogger("tloc.tracker")

NODE = "tracker"
GOAL_IDS_PER_BALL = 1_000_000
"""A ball's goals have ids GOAL_IDS_PER_BALL · ball id + 1 (the hit) and + 2 (the rest after it)."""
NO_BALL = "no ball in flight"
HIT_DUE = "the hit's time has come"
NO_ESTIMATE = "the track has no estimate for this frame yet"
NOT_DECLINED = (NO_BALL, HIT_DUE, NO_ESTIMATE)
"""BallEstimate reasons that are not an intercept declined (every other non-empty reason is the game's
``_declined`` reason, or the tracker's rejection of the frame, prefixed "rejected: ")."""


@dataclass
class TrackerNodeState:
    """What the tracker node holds.

    Attributes:
        game: the game's make-up (robot, ball world, model); only its pure task layer is used here.
        settings: the game's settings (tracker, rebound, rest time).
        lockstep: answer a frame only once the optimiser has answered the previous update (deterministic).
        latency_ticks: D: the optimiser's schedule for the update at k starts at k + D.
        header: next header for a topic.
        throws: the throws heard, by ball id (their targets).
        ball_id: the ball the per-ball fields below belong to (0: none yet).
        tracker: the filter's track and the last intercept of that ball.
        revisions: the number of hit revisions sent for it; hit_T_tick the last one's goal tick.
        hit_schedule: the optimiser's latest schedule for its hit (q(T) for m_eff), or None.
        frames: frames received, not yet answered, by tick.
        answered: update ticks the optimiser has answered.
        last_frame_tick: the latest frame answered.
    """

    game: Game
    settings: GameSettings
    lockstep: bool
    latency_ticks: int
    header: Callable[[str], Header]
    throws: dict[int, Throw] = field(default_factory=dict)
    ball_id: int = 0
    tracker: TrackerState = field(default_factory=TrackerState)
    revisions: int = 0
    hit_T_tick: int = 0
    hit_schedule: GainSchedule | None = None
    frames: dict[int, msg.BallObservation] = field(default_factory=dict)
    answered: set[int] = field(default_factory=set)
    last_frame_tick: int = -1
    sim_time_ns: int = 0
    health: NodeHealth = field(default_factory=lambda: NodeHealth(NODE, NodeState.RUNNING))

    @property
    def period(self) -> int:
        return self.game.params.timing.ticks_per_update

    @property
    def dt_ns(self) -> int:
        return self.game.params.timing.firmware_period_ns

    @property
    def hit_id(self) -> int:
        return GOAL_IDS_PER_BALL * self.ball_id + 1


def status(state: TrackerNodeState) -> Output:
    return ("status", status_message(state.health, state.header("status"), state.sim_time_ns))


def goal_message(state: TrackerNodeState, goal: Goal, *, hit: bool) -> msg.Goal:
    """The Goal message of a goal; a ``hit`` ends at the impact (the firmware drops its schedule then)."""
    w = goal.weights
    return msg.Goal(header=state.header("goal"), id=goal.goal_id, revision=goal.revision, position=goal.p_m,
                    velocity=goal.v_mps, hit_time_ns=goal.T_tick * state.dt_ns, q_p=w.q_p, q_v=w.q_v, q_vib=w.q_vib,
                    r_tau=w.r_tau, ends_at_impact=hit)


def receive_throw(state: TrackerNodeState, m: msg.Throw) -> list[Output]:
    from nodes.plant import throw_from_message

    if m.ball_id in state.throws:
        return [status(state)]  # a re-send
    try:
        throw = check_throw(throw_from_message(m), world=state.game.ball_world, robot=state.game.params.robot)
    except ValueError as error:
        state.health.error(log, f"throw rejected: {error}", "throws_rejected")
        return [status(state)]
    state.throws[m.ball_id] = throw
    state.health.counters["throws_known"] = len(state.throws)
    return [status(state)]


def _answer(state: TrackerNodeState, frame: msg.BallObservation, *, reason: str, found=None,
            goals: tuple[Goal, ...] = ()) -> msg.BallEstimate:
    """The BallEstimate of one frame: the track's estimate, and the intercept ``found`` behind ``goals``
    (the hit and the rest after it) if they were sent."""
    track = state.tracker.track if frame.ball_id and frame.ball_id == state.ball_id else None
    tracked = track is not None and track.initialised
    sent = found if goals else None
    return msg.BallEstimate(
        header=state.header("ball"), tick=frame.tick, ball_id=frame.ball_id, impacts=frame.impacts,
        state=track.state if tracked else None, covariance=track.covariance if tracked else None,
        playable=sent is not None, hit_time_ns=round(sent.T_s * 1e9) if sent is not None else 0,
        hit_position=None if sent is None else sent.p_m, hit_velocity=None if sent is None else sent.v_mps,
        effective_mass=0.0 if sent is None else sent.effective_mass_kg, reason=reason,
        goal_id=goals[0].goal_id if goals else 0, revision=goals[0].revision if goals else 0,
        rest_goal_id=goals[1].goal_id if goals else 0)


def _reject(state: TrackerNodeState, frame: msg.BallObservation, why: str) -> list[Output]:
    state.health.error(log, f"camera frame of tick {frame.tick}: {why}; ignored", "frames_rejected")
    return [status(state)]


def answer_frame(state: TrackerNodeState, frame: msg.BallObservation) -> list[Output]:
    """One frame through the task layer (as the game's frame step): the goal revisions, if any, then the
    frame's BallEstimate."""
    k, game, settings = frame.tick, state.game, state.settings
    state.last_frame_tick = k
    state.sim_time_ns = frame.sim_time_ns
    state.health.counters["frames"] += 1
    if frame.ball_id == 0:
        return [("ball", _answer(state, frame, reason=NO_BALL))]
    if frame.ball_id != state.ball_id:  # a new ball (older ones were rejected on arrival): start afresh
        state.ball_id, state.tracker, state.revisions, state.hit_schedule = frame.ball_id, TrackerState(), 0, None
    if state.revisions and state.hit_T_tick <= k:
        return [("ball", _answer(state, frame, reason=HIT_DUE))]
    dt = game.params.timing.firmware_period_s
    camera = CameraFrame(k * dt, frame.ball_id, frame.position)
    state.tracker, outcome, found = tracker_step(
        state.tracker, camera, target_m=state.throws[frame.ball_id].target_m, world=game.ball_world,
        robot=game.params.robot, model=game.model, forecast=state.hit_schedule, tick_s=dt,
        settings=settings.tracker, rebound_settings=settings.rebound)
    if outcome.event == "rejected":
        state.health.error(log, f"camera frame of tick {k}: the tracker rejected it ({outcome.reason})",
                           "frames_rejected")
        return [("ball", _answer(state, frame, reason=f"rejected: {outcome.reason}"))]
    if found is None:
        return [("ball", _answer(state, frame, reason=NO_ESTIMATE))]
    why = refinement_declined(found, tick=k, dt=dt, committed=state.revisions > 0, settings=settings)
    if why:
        return [("ball", _answer(state, frame, reason=why))]
    hit = goal_from_intercept(found, tick=k, dt=dt, goal_id=state.hit_id, revision=state.revisions,
                              weights=game.params.weights)
    rest = Goal(p_m=game.rest_position_m, v_mps=np.zeros(3), T_tick=hit.T_tick + round(settings.rest_after_hit_s / dt),
                weights=game.params.weights, goal_id=state.hit_id + 1, revision=state.revisions)
    state.revisions, state.hit_T_tick = state.revisions + 1, hit.T_tick
    state.health.counters["revisions"] += 1
    return [("goal", goal_message(state, hit, hit=True)), ("goal", goal_message(state, rest, hit=False)),
            ("ball", _answer(state, frame, reason="", found=found, goals=(hit, rest)))]


def _ready(state: TrackerNodeState, tick: int) -> bool:
    """Lockstep: the frame of ``tick`` is answered once the optimiser's answer for the update before it is
    in (realtime: at once)."""
    return not state.lockstep or tick < state.period or tick - state.period in state.answered


def _answer_ready(state: TrackerNodeState) -> list[Output]:
    outputs: list[Output] = []
    while state.frames:
        tick = min(state.frames)
        if not _ready(state, tick):
            break
        outputs += answer_frame(state, state.frames.pop(tick))
        state.answered = {t for t in state.answered if t >= tick - 2 * state.period}
    return outputs


def receive_frame(state: TrackerNodeState, frame: msg.BallObservation) -> list[Output]:
    if frame.tick <= state.last_frame_tick or frame.tick in state.frames:
        return _reject(state, frame, f"from the past (tick {state.last_frame_tick} is answered)"
                       if frame.tick <= state.last_frame_tick else "a second frame for this tick")
    if frame.ball_id and frame.ball_id < state.ball_id:
        return _reject(state, frame, f"ball {frame.ball_id} is older than the ball in play ({state.ball_id})")
    if frame.ball_id and frame.ball_id not in state.throws:
        return _reject(state, frame, f"ball {frame.ball_id} was never thrown")
    state.frames[frame.tick] = frame
    return _answer_ready(state)


def step(state: TrackerNodeState, event: Event) -> tuple[TrackerNodeState, list[Output]]:
    """The tracker's reaction to one event (updates ``state`` in place and returns it)."""
    if (done := housekeeping(state.health, event, lambda: status(state), log)) is not None:
        return state, done
    if not isinstance(event, Received):
        return state, []
    m = event.message
    if event.topic == "throw":
        return state, receive_throw(state, m)
    if event.topic == "camera":
        return state, receive_frame(state, m)
    if event.topic == "gains":
        update_tick = m.first_tick - state.latency_ticks
        if update_tick >= 0 and update_tick % state.period == 0:  # a hand-over never starts on this grid
            state.answered.add(update_tick)
        if m.horizon > 0 and state.revisions and m.goal_id == state.hit_id:
            state.hit_schedule = GainSchedule(schedule_id=m.id, first_tick=m.first_tick, gains=m.gains,
                                              forecast=m.forecast, goal_id=m.goal_id)
        return state, _answer_ready(state)
    return state, []


def run(state: TrackerNodeState, transport: Transport) -> None:
    step_loop(state, transport, step, status)


def make_state(*, lockstep: bool, latency_ticks: int, header: Callable[[str], Header], camera: str = "default",
               settings: GameSettings = GameSettings()) -> TrackerNodeState:
    """The tracker node's state on the default robot and ball world; ``camera`` ("default" or "perfect") is
    the camera whose noise model the filter assumes (the plant's)."""
    from tloc_core.ball import default_ball_world
    from tloc_core.game import make_game
    from tloc_core.params import default_parameters

    game = make_game(default_parameters(), default_ball_world(), perfect_camera=camera == "perfect")
    return TrackerNodeState(game=game, settings=settings,
                            lockstep=lockstep, latency_ticks=latency_ticks, header=header)


def warm_up(state: TrackerNodeState) -> None:
    """Compile the tracker's and the rebound's kernels on a throw before announcing 'ready'."""
    from tloc_core.ball import flight_step
    from tloc_core.game import generated_throw, throw_rngs

    game, settings = state.game, state.settings
    throw = generated_throw(game, throw_rngs(0, 0)[0], ball_id=1)
    tracker = TrackerState()
    for i in range(3):
        b = flight_step(game.ball_world.ball, throw.state, 0.05 * i)[:3]
        tracker, _, _ = tracker_step(tracker, CameraFrame(0.05 * i, 1, b), target_m=throw.target_m,
                                     world=game.ball_world, robot=game.params.robot, model=game.model,
                                     settings=settings.tracker, rebound_settings=settings.rebound)


def main(argv: list[str] | None = None) -> int:
    parser = node_parser("python -m nodes.tracker", __doc__.split("\n\n")[0], run_config=True)
    args = parser.parse_args(argv)
    setup_logging(NODE, args.log_level)
    from nodes.bus.transport import ZenohTransport

    config, bus = configured(parser, args)
    install_stop_handler()
    transport = ZenohTransport(bus, NODE, subscribe=("throw", "camera", "gains", "status"))
    # The filter assumes the plant's camera: the scenario's.
    state = make_state(lockstep=config.mode == "lockstep", latency_ticks=config.latency_ms, header=transport.header,
                       camera=config.scenario.camera)
    return serve(transport, state.health, lambda: status(state), lambda: run(state, transport), log,
                 warm_up=lambda: warm_up(state))


if __name__ == "__main__":
    raise SystemExit(main())
