"""The ball game in one process: a thrown ball, the 50 ms camera and tracker that refine the goal, the hit,
and the return to rest (paper Sections 1.2, 7, 8.5; reference-ball.md).

One throw is one run over integer firmware ticks k (t = k Δt, Δt = 1 ms), the robot starting upright at
rest at t = 0 — the paper's robot "waits for thrown balls in its initial position". The ball leaves the
hand at the throw's release time; the world (``world.world_step``: robot, ball, contact and landing
found inside the step) holds it from the first tick at or after the release, flown there.

At an update tick (k mod 50 = 0) the order is fixed, and a distributed run reproduces it:

1. camera frame: the ball centre measured at t = k Δt (``camera.camera_frame``, the game's seeded rng),
   while the ball flies unhit and the hit is still ahead (no frame before the release);
2. tracker: ``tracker.tracker_step`` (the function the tracker node shares): the filter takes the frame,
   and on an initialised track the inverse rebound (``rebound.inverse_rebound``, warm-started from the
   track's last intercept) gives the Intercept (T, p, v, n, m_eff) to the target. m_eff is taken at
   q(T) of the optimiser's latest hit schedule's forecast (``rebound.forecast_configuration`` at the
   previous intercept's T, the configuration the plan reaches there); before the first schedule, at
   the least-motion inverse kinematics of p from upright. As the iterations converge the forecast, m_eff
   converges with it (the result keeps the estimate of every revision; the impact has the true one);
3. goal revision (``refinement_declined``): if the intercept is playable and T lies after tick k, the
   hit goal is sent: the first as a new goal id, then the same id with the next revision (new p, v, T)
   at every frame while the robot already moves. Nothing is sent for an unplayable intercept (before
   the first goal the robot stays at rest, afterwards it keeps the last goal), nor for a refinement
   whose T is less than ``min_refinement_lead_s`` ahead; once a throw is taken on, a refinement whose
   only fault is a bat speed above the players' limit is still sent, up to
   ``refinement_max_bat_speed_mps``;
4. optimiser update: after an impact since the last update, ``forget_disturbance`` first (an impact is
   no constant torque); then one Algorithm 1 iteration from the measured state x_k, latency 0. When the
   hit goal's T comes before the next update (its last update), the rest goal follows as a hand-over,
   as in the optimiser node: the rest goal (upright, zero velocity, due ``rest_after_hit_s`` after the
   hit's T, the next goal id) is planned from the state the hit schedule forecasts at T and applies
   from T, so the firmware never falls back to zero torque at the hit. A T on the update grid needs
   no hand-over: at that tick the rest goal is planned from the measured state. Frames stop once the
   hit is handed over or due.

At every tick the firmware applies the latest-beginning schedule that has begun (u = K̄_k (x_k, 1),
zero torque where none covers the tick), and the world steps. An impact ends the hit goal: its
schedule no longer applies, and until the rest schedule begins (at T) the firmware commands zero
torque. The hit schedule's last gains are the steepest (they null the error at T); applied to the
state just after the impact, whose link velocities jumped by M⁻¹J_pᵀ n j, they asked for 7840 N m in
one throw of 100 (seed 1, default camera) where coasting the 1–2 ms to T needs none.

Goal time on the tick grid. The intercept's T is continuous; the goal's tick is T_k = round(T / Δt) and
its position p + v (T_k Δt − T), so that the bat, moving at v through p, passes p at T itself (to
½ |a| (Δt/2)², ~10 µm at the bat's 100 m/s²).

Warm start. ``GameSettings.warm_start`` False sends every revision to the optimiser as a new goal id,
so each refinement restarts from the initial guess (the comparison the issue asks for).

The run ends at the rest goal's T (or, with no goal sent, when the ball has landed or its flight horizon
passed). Per throw (``ThrowResult``): whether and where the ball was hit, the last revision, the landing
error — the smallest distance between the ball's path after contact and the target, until the ground
(``closest_approach_m`` on the post-impact flight sampled every 1 ms, the closest point of each
segment) — the peak torque, and the rest error ‖f_kin(q(T_rest)) − p_rest‖.

Throws of a sequence are independent: each starts at rest, its rng seeded from (seed, index), so a
sequence may be played in any order or in parallel with identical results; the rest error says how
close to that start the robot really returns.

Pure numerics: no I/O, no printing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .ball import BallWorld, flight_path, flight_step
from .camera import camera_frame
from .dynamics import Model
from .firmware import firmware_step
from .impact import Impact
from .initial_guess import straight_line_forecast
from .kinematics import f_kin
from .optimiser import Goal, InitialGuess, Optimiser, OptimiserSettings
from .params import Parameters, Weights
from .plant import Plant
from .rebound import Intercept, ReboundSettings
from .schedule import GainSchedule
from .throws import Throw, check_throw, random_throw
from .tracker import TrackerSettings, TrackerState, tracker_step
from .world import BallPhase, World, WorldState, throw_ball, world_step

__all__ = ["Game", "GameSettings", "Revision", "ThrowResult", "make_game", "goal_from_intercept", "refinement_declined",
           "landing_error_m",
           "closest_approach_m", "play_throw", "generated_throw", "throw_rngs", "catch_summary"]

_LANDING_SAMPLE_S = 1e-3
_LANDING_HORIZON_S = 5.0


@dataclass(frozen=True)
class GameSettings:
    """How the game is played.

    Attributes:
        warm_start: a refinement warm-starts the optimiser (same goal id, next revision); False: every
            revision is a new goal id to the optimiser, which restarts from the initial guess.
        rest_after_hit_s: the rest goal is due this long after the hit's T (the paper's batting: 0.5 s) [s].
        optimiser: Algorithm 1 settings (one iteration per update, as the paper).
        tracker: the ball filter's tuning.
        rebound: the intercept's search ranges and tolerances.
        min_refinement_lead_s: a refinement whose T is less than this ahead is not sent: the robot keeps the
            previous revision. A goal moved shortly before T is chased by the steepest final gains: on 100
            default-camera throws (seed 1), with 0 / 20 / 30 / 45 ms the largest peak torque was
            915 / 308 / 308 / 79 N m and the landing error median 43 / 42 / 44 / 53 mm
            (docs/model-and-verification.md, "The ball game") [s].
        refinement_max_bat_speed_mps: once a throw is taken on (bat speed <= the players' limit), a
            refinement needing up to this bat speed is still sent [m/s].
    """

    warm_start: bool = True
    rest_after_hit_s: float = 0.5
    optimiser: OptimiserSettings = field(default_factory=OptimiserSettings)
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    rebound: ReboundSettings = field(default_factory=ReboundSettings)
    refinement_max_bat_speed_mps: float = 8.0
    min_refinement_lead_s: float = 0.045

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rest_after_hit_s) and self.rest_after_hit_s > 0.0):
            raise ValueError(f"GameSettings.rest_after_hit_s: expected a positive time, got {self.rest_after_hit_s!r}")
        if not (math.isfinite(self.min_refinement_lead_s) and self.min_refinement_lead_s >= 0.0):
            raise ValueError(f"GameSettings.min_refinement_lead_s: expected a time >= 0, "
                             f"got {self.min_refinement_lead_s!r}")
        if not self.refinement_max_bat_speed_mps > 0.0:
            raise ValueError(f"GameSettings.refinement_max_bat_speed_mps: expected a positive speed, "
                             f"got {self.refinement_max_bat_speed_mps!r}")


@dataclass(frozen=True)
class Game:
    """What a game is made of (constant over a sequence).

    Attributes:
        params: the controller's robot, the loop timing and the cost weights.
        world: the simulated world (plant robot, ball, contact).
        ball_world: the ball game's values (camera, players); its camera is the one that measures.
        model: the controller's dynamics model (the inverse rebound's m_eff).
        initial_guess: the optimiser's first forecast for a new goal id.
    """

    params: Parameters
    world: World
    ball_world: BallWorld
    model: Model
    initial_guess: InitialGuess = straight_line_forecast

    @property
    def rest_position_m(self) -> np.ndarray:
        """The upright rest: the bat straight above the pivot, (3,) [m]."""
        robot = self.params.robot
        return robot.pivot_m + np.array([0.0, 0.0, robot.arm_length_m])


def make_game(params: Parameters, ball_world: BallWorld, *, perfect_camera: bool = False,
              plant: Plant | None = None, initial_guess: InitialGuess = straight_line_forecast) -> Game:
    """The game on the nominal plant (or ``plant``), with the ball world's camera or its perfect twin."""
    robot = params.robot
    if perfect_camera:
        ball_world = BallWorld(ball_world.ball, ball_world.contact, ball_world.camera.perfect(), ball_world.players)
    world = World(robot=robot, plant=plant or Plant.from_robot(robot), ball=ball_world.ball,
                  contact=ball_world.contact)
    return Game(params=params, world=world, ball_world=ball_world, model=Model.from_robot(robot),
                initial_guess=initial_guess)


@dataclass(frozen=True)
class Revision:
    """One goal sent for the hit (one camera frame's intercept).

    Attributes:
        tick: the update tick it was sent at.
        revision: its revision (0: the first goal).
        T_s: the intercept's hit time [s]; T_tick the goal's tick.
        p_m, v_mps: the intercept's bat position and velocity at T_s, (3,) [m, m/s].
        effective_mass_kg: the m_eff estimate the bat's normal speed was computed with [kg].
    """

    tick: int
    revision: int
    T_s: float
    T_tick: int
    p_m: np.ndarray
    v_mps: np.ndarray
    effective_mass_kg: float


@dataclass(frozen=True)
class ThrowResult:
    """The outcome of one throw (SI units; ``as_dict`` gives the JSON).

    Attributes:
        throw: the throw played.
        playable: whether any frame gave a playable intercept (a goal was sent).
        reason: why not, when no goal was sent (the last frame's reason), else "".
        revisions: the goals sent for the hit, in order.
        impact: the world's impact record, or None if the ball was not hit.
        contact_time_s: when the impact happened [s], or None.
        landing_error_m: smallest distance of the post-contact path to the target until the ground [m], or None.
        peak_torque_nm: max |u| per axis over the run, (3,) [N m].
        rest_error_m: ‖f_kin(q) − p_rest‖ at the run's end (the rest goal's T) [m].
        end_tick: the run's last tick.
        frames: camera frames taken; frames_seen: of those, the ones that measured the ball.
        declined: (tick, reason) of each frame whose intercept was not sent (unplayable or too late).
        x: robot state at ticks 0 … end_tick, (end_tick + 1, 12); u: the command at ticks 0 … end_tick − 1,
            (end_tick, 3) [N m].
        ball: the ball state at ticks 0 … end_tick, (end_tick + 1, 6), NaN before the release.
    """

    throw: Throw
    playable: bool
    reason: str
    revisions: tuple[Revision, ...]
    impact: Impact | None
    contact_time_s: float | None
    landing_error_m: float | None
    peak_torque_nm: np.ndarray
    rest_error_m: float
    end_tick: int
    frames: int
    frames_seen: int
    declined: tuple[tuple[int, str], ...]
    x: np.ndarray = field(repr=False)
    u: np.ndarray = field(repr=False)
    ball: np.ndarray = field(repr=False)

    @property
    def hit(self) -> bool:
        return self.impact is not None

    def bat_errors(self) -> tuple[float, float] | None:
        """The controller's errors at contact against the last revision, or None without a hit:
        (‖p_bat − (p + v (t_c − T))‖ [m], ‖v_bat − v‖ [m/s]), the planned bat moved on to the contact time."""
        if self.impact is None or not self.revisions:
            return None
        last = self.revisions[-1]
        planned = last.p_m + last.v_mps * (self.contact_time_s - last.T_s)
        return (float(np.linalg.norm(self.impact.bat_position_m - planned)),
                float(np.linalg.norm(self.impact.bat_velocity_before_mps - last.v_mps)))

    def as_dict(self) -> dict[str, Any]:
        """The issue's JSON keys (SI), plus the throw, the reason and the m_eff estimates per revision."""
        imp, last, errors = self.impact, (self.revisions[-1] if self.revisions else None), self.bat_errors()

        def vec(a):
            return None if a is None else np.asarray(a, dtype=float).tolist()

        return {
            "hit": self.hit,
            "contact_time_s": self.contact_time_s,
            "planned_T_s": None if last is None else last.T_s,
            "goal_revisions": len(self.revisions),
            "contact_ball_position_m": vec(imp and imp.ball_position_m),
            "ball_velocity_before_mps": vec(imp and imp.ball_velocity_before_mps),
            "ball_velocity_after_mps": vec(imp and imp.ball_velocity_after_mps),
            "bat_position_at_contact_m": vec(imp and imp.bat_position_m),
            "bat_velocity_at_contact_mps": vec(imp and imp.bat_velocity_before_mps),
            "contact_normal": vec(imp and imp.normal),
            "effective_mass_kg": None if imp is None else float(imp.effective_mass_kg),
            "impulse_ns": None if imp is None else float(imp.impulse_ns),
            "target_m": vec(self.throw.target_m),
            "landing_error_m": self.landing_error_m,
            "peak_torque_nm": vec(self.peak_torque_nm),
            "rest_error_m": self.rest_error_m,
            "planned_p_m": None if last is None else vec(last.p_m),
            "planned_v_mps": None if last is None else vec(last.v_mps),
            "bat_position_error_m": None if errors is None else errors[0],
            "bat_velocity_error_mps": None if errors is None else errors[1],
            "playable": self.playable,
            "reason": self.reason,
            "effective_mass_estimates_kg": [r.effective_mass_kg for r in self.revisions],
            "declined_frames": [{"time_s": tick * 1e-3, "reason": why} for tick, why in self.declined],
            "release_m": vec(self.throw.release_m),
            "release_velocity_mps": vec(self.throw.velocity_mps),
            "release_time_s": self.throw.release_time_s,
        }


# ------------------------------------------------------------------ pieces

def goal_from_intercept(intercept: Intercept, *, tick: int, dt: float, goal_id: int, revision: int,
                        weights: Weights) -> Goal:
    """The optimiser's goal for an intercept sent at ``tick``: T_k = round(T / dt), p shifted by v (T_k dt − T).

    Whether the intercept is worth playing is the caller's decision (the game's: ``_declined``).

    Raises:
        ValueError: the intercept has no bat position and velocity (no hit was found), or its T is not
            after ``tick`` (a refinement whose T is past cannot be planned for).
    """
    if not (np.isfinite(intercept.p_m).all() and np.isfinite(intercept.v_mps).all()):
        raise ValueError(f"intercept: no bat position and velocity ({intercept.reason}); no goal")
    T_tick = round(intercept.T_s / dt)
    if T_tick <= tick:
        raise ValueError(f"intercept.T_s: expected a hit after the current tick {tick} ({tick * dt:.3f} s), "
                         f"got T = {intercept.T_s:.4f} s (tick {T_tick}): the refinement's T is past")
    p = intercept.p_m + intercept.v_mps * (T_tick * dt - intercept.T_s)
    return Goal(p_m=p, v_mps=intercept.v_mps, T_tick=T_tick, weights=weights, goal_id=goal_id, revision=revision)


def closest_approach_m(path_m: np.ndarray, point_m: np.ndarray) -> float:
    """Smallest distance [m] between the polyline path_m (K, 3) and point_m (3,), over its segments."""
    if len(path_m) == 1:
        return float(np.linalg.norm(path_m[0] - point_m))
    a, b = path_m[:-1], path_m[1:]
    d = b - a
    dd = np.einsum("ij,ij->i", d, d)
    sigma = np.clip(np.einsum("ij,ij->i", point_m - a, d) / np.where(dd > 0.0, dd, 1.0), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + sigma[:, None] * d - point_m, axis=1)))


def landing_error_m(world: World, impact: Impact, target_m: np.ndarray) -> float:
    """The post-contact flight from the impact, sampled every 1 ms until the ground: its closest approach."""
    s = np.concatenate([impact.ball_position_m, impact.ball_velocity_after_mps])
    path = flight_path(world.ball, s, _LANDING_SAMPLE_S, round(_LANDING_HORIZON_S / _LANDING_SAMPLE_S))
    below = np.flatnonzero(path[:, 2] < world.ball.landing_height_m)
    if below.size:
        i = int(below[0])
        # The last segment ends on the ground, interpolated linearly between the samples around it.
        z0, z1, h = path[i - 1, 2], path[i, 2], world.ball.landing_height_m
        end = path[i - 1, :3] + (path[i, :3] - path[i - 1, :3]) * (z0 - h) / (z0 - z1)
        points = np.vstack([path[:i, :3], end])
    else:
        points = path[:, :3]
    return closest_approach_m(points, target_m)


class _Firmware:
    """The firmware's schedule book: the latest-beginning schedule that has begun applies."""

    def __init__(self) -> None:
        self.pending: list[GainSchedule] = []
        self.active: GainSchedule | None = None

    def hand(self, schedule: GainSchedule) -> None:
        # Newer wins a tie of first ticks, as in the firmware node.
        self.pending = sorted([s for s in self.pending if s.first_tick != schedule.first_tick] + [schedule],
                              key=lambda s: s.first_tick)

    def end_goal(self, goal_id: int) -> None:
        """The goal is over (its ball was hit): its schedule no longer applies."""
        if self.active is not None and self.active.goal_id == goal_id:
            self.active = None

    def command(self, tick: int, x: np.ndarray) -> np.ndarray:
        while self.pending and self.pending[0].first_tick <= tick:
            self.active = self.pending.pop(0)
        return firmware_step(self.active, tick, x)[0]


def refinement_declined(found: Intercept, *, tick: int, dt: float, committed: bool, settings: GameSettings) -> str:
    """Why the frame's intercept sends no goal ("" if it does).

    A throw is taken on when its intercept is playable. Once taken on, a refinement whose only fault is
    a bat speed above the playability limit is still sent, up to ``refinement_max_bat_speed_mps``: a
    noisy estimate of a throw near the limit must not freeze the robot on a stale goal.
    """
    over_speed = (not found.playable and bool(np.isfinite(found.v_mps).all())
                  and found.bat_speed_mps <= settings.refinement_max_bat_speed_mps)
    if not (found.playable or (committed and over_speed)):
        return found.reason
    if round(found.T_s / dt) <= tick:
        return f"too late: the hit at {found.T_s:.3f} s is not after this frame"
    if committed and found.T_s - tick * dt < settings.min_refinement_lead_s:
        return (f"too late to refine: the hit at {found.T_s:.3f} s is less than "
                f"{settings.min_refinement_lead_s * 1e3:.0f} ms ahead")
    return ""


# ------------------------------------------------------------------ one throw

class _Run:
    """The mutable state of one throw's run, one method per step of the update tick (module docstring)."""

    def __init__(self, game: Game, throw: Throw, rng: np.random.Generator, settings: GameSettings) -> None:
        self.game, self.throw, self.rng, self.settings = game, throw, rng, settings
        params = game.params
        self.dt, self.period = params.timing.firmware_period_s, params.timing.ticks_per_update
        self.optimiser = Optimiser(params.robot, params.timing, settings=settings.optimiser,
                                   initial_guess=game.initial_guess)
        self.firmware = _Firmware()
        self.state = WorldState(x=np.zeros(12))
        self.tracker = TrackerState()
        self.revisions: list[Revision] = []
        self.declined: list[tuple[int, str]] = []  # (tick, why) of the frames whose intercept sent no goal
        self.reason = "no camera frame measured the ball"
        self.hit_schedule: GainSchedule | None = None  # the latest schedule for the hit: q(T) for m_eff
        self.hit_goal: Goal | None = None
        self.hit_id: int | None = None
        self.rest_tick: int | None = None
        self.handed_over = False  # the rest goal is the optimiser's
        self.forget = False  # an impact since the last update
        self.optimiser_ids = iter(range(1, 1 << 30))  # goal ids as the optimiser sees them
        self.frames = self.frames_seen = 0

    def frame(self, k: int) -> None:
        """1. the camera frame, 2. tracker_step, 3. the goal revision, if the hit is still ahead."""
        state, hit = self.state, self.hit_goal
        if state.phase is not BallPhase.FLYING or self.handed_over or (hit is not None and hit.T_tick <= k):
            return
        game, settings, dt = self.game, self.settings, self.dt
        frame = camera_frame(game.ball_world.camera, state.ball_state[:3], time_s=k * dt, ball_id=state.ball_id,
                             rng=self.rng)
        self.frames, self.frames_seen = self.frames + 1, self.frames_seen + frame.seen
        self.tracker, _, found = tracker_step(self.tracker, frame, target_m=self.throw.target_m,
                                              world=game.ball_world, robot=game.params.robot, model=game.model,
                                              forecast=self.hit_schedule, tick_s=dt, settings=settings.tracker,
                                              rebound_settings=settings.rebound)
        if found is None:
            return
        why = refinement_declined(found, tick=k, dt=dt, committed=hit is not None, settings=settings)
        if why:
            self.reason = why
            self.declined.append((k, why))
            return
        revision = len(self.revisions)
        if self.hit_id is None or not settings.warm_start:
            self.hit_id = next(self.optimiser_ids)
        self.hit_goal = goal_from_intercept(found, tick=k, dt=dt, goal_id=self.hit_id,
                                            revision=revision if settings.warm_start else 0,
                                            weights=game.params.weights)
        self.optimiser.set_goal(self.hit_goal)
        self.revisions.append(Revision(k, revision, found.T_s, self.hit_goal.T_tick, found.p_m, found.v_mps,
                                       found.effective_mass_kg))

    def update(self, k: int) -> None:
        """4. the optimiser update, and the rest goal once the hit is due (hand-over at its last update)."""
        optimiser, hit = self.optimiser, self.hit_goal
        if hit is not None and not self.handed_over and hit.T_tick <= k:
            # T on this update tick: the rest goal is planned from the measured state, as any new goal.
            self._rest(hit)
        goal = optimiser.goal
        if goal is None or goal.T_tick <= k:
            return
        if self.forget:
            optimiser.forget_disturbance()
            self.forget = False
        schedule = optimiser.update(self.state.x, k)
        self.firmware.hand(schedule)
        if not self.handed_over:
            self.hit_schedule = schedule
            if goal.T_tick < k + self.period:
                # Its last update: the hand-over, from the state the schedule forecasts at T.
                self._rest(goal)
                self.firmware.hand(optimiser.update(schedule.forecast[-1], goal.T_tick, measured=False))

    def _rest(self, hit: Goal) -> None:
        """Make the rest goal (upright, zero velocity, due rest_after_hit_s after the hit) the optimiser's."""
        self.rest_tick = hit.T_tick + round(self.settings.rest_after_hit_s / self.dt)
        self.optimiser.set_goal(Goal(p_m=self.game.rest_position_m, v_mps=np.zeros(3), T_tick=self.rest_tick,
                                     weights=self.game.params.weights, goal_id=next(self.optimiser_ids)))
        self.handed_over = True

    def step(self, k: int) -> np.ndarray:
        """The firmware's command and the world step over [k, k + 1); returns u (3,) [N m]."""
        u = self.firmware.command(k, self.state.x)
        hit_before = self.state.impact is not None
        self.state = world_step(self.game.world, self.state, u, None, self.dt, t_s=k * self.dt)
        if self.state.impact is not None and not hit_before:
            self.forget = True
            if self.hit_goal is not None:
                self.firmware.end_goal(self.hit_goal.goal_id)
        return u


def play_throw(game: Game, throw: Throw, *, rng: np.random.Generator,
               settings: GameSettings = GameSettings()) -> ThrowResult:
    """Play one throw from the upright rest (module docstring); ``rng`` draws the camera's frames.

    Raises:
        ValueError: the throw is not physically possible (``throws.check_throw``: NaN, below the
            ground, a release or target inside the robot's reach) or has ball id 0.
    """
    world, robot, dt = game.world, game.params.robot, game.params.timing.firmware_period_s
    throw = check_throw(throw, world=game.ball_world, robot=robot)
    if throw.ball_id < 1:
        raise ValueError(f"Throw.ball_id: expected >= 1 in a game (0 means no ball), got {throw.ball_id}")
    run = _Run(game, throw, rng, settings)
    release_tick = math.ceil(throw.release_time_s / dt - 1e-9)
    end_tick = release_tick + round((game.ball_world.players.reach_time_s[1] + settings.rebound.horizon_s) / dt)
    xs, us, balls = [run.state.x], [], [np.full(6, np.nan)]
    k = 0
    while k < (end_tick if run.rest_tick is None else run.rest_tick):
        if run.hit_goal is None and run.state.phase is BallPhase.LANDED:
            break  # nothing was sent and the ball is down: the robot stayed at rest
        if k == release_tick:
            s = flight_step(world.ball, throw.state, k * dt - throw.release_time_s)
            run.state = throw_ball(world, run.state, ball_id=throw.ball_id, ball_state=s)
        if k % run.period == 0:
            run.frame(k)
            run.update(k)
        us.append(run.step(k))
        xs.append(run.state.x)
        balls.append(np.full(6, np.nan) if run.state.ball_state is None else run.state.ball_state)
        k += 1
    state, impact = run.state, run.state.impact
    u = np.array(us).reshape(-1, 3)
    return ThrowResult(
        throw=throw, playable=bool(run.revisions), reason="" if run.revisions else run.reason,
        revisions=tuple(run.revisions), impact=impact, contact_time_s=state.contact_time_s,
        landing_error_m=None if impact is None else landing_error_m(world, impact, throw.target_m),
        peak_torque_nm=np.max(np.abs(u), axis=0, initial=0.0),
        rest_error_m=float(np.linalg.norm(f_kin(robot, state.x[:3]) - game.rest_position_m)), end_tick=k,
        frames=run.frames, frames_seen=run.frames_seen, declined=tuple(run.declined), x=np.array(xs), u=u,
        ball=np.array(balls))


# ------------------------------------------------------------------ sequences

def throw_rngs(seed: int, index: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(the throw generator's rng, the camera's rng) of throw ``index`` of a sequence seeded ``seed``.

    Seeded from (seed, index, stream), so each throw's draws are the same however the sequence is run.
    """
    return np.random.default_rng([seed, index, 0]), np.random.default_rng([seed, index, 1])


def generated_throw(game: Game, rng: np.random.Generator, *, ball_id: int, settings: GameSettings = GameSettings()
                    ) -> Throw:
    """A random playable throw (``throws.random_throw``), released at a uniform phase of the camera period."""
    release_time_s = float(rng.uniform(0.0, game.params.timing.optimiser_period_s))
    return random_throw(rng, ball_id=ball_id, release_time_s=release_time_s, world=game.ball_world,
                        robot=game.params.robot, model=game.model, settings=settings.rebound).throw


def _distribution(values: Sequence[float]) -> dict[str, float | None]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(np.max(a))}


def catch_summary(results: Sequence[ThrowResult]) -> dict[str, Any]:
    """hit_rate, landing_error_m (over hits) and peak torque (max over axes, per throw) median/p95/max,
    rest_error_m, the bat's errors at contact against the last revision (``ThrowResult.bat_errors``),
    and how the m_eff estimate converges (relative error to the m_eff at contact of the first and of
    the last revision, median/p95/max over hits)."""
    hits = [r for r in results if r.hit]
    bat = [e for e in (r.bat_errors() for r in hits) if e is not None]
    first = [abs(r.revisions[0].effective_mass_kg / r.impact.effective_mass_kg - 1.0) for r in hits if r.revisions]
    last = [abs(r.revisions[-1].effective_mass_kg / r.impact.effective_mass_kg - 1.0) for r in hits if r.revisions]
    return {
        "throws": len(results),
        "hits": len(hits),
        "hit_rate": len(hits) / len(results) if results else None,
        "landing_error_m": _distribution([r.landing_error_m for r in hits]),
        "peak_torque_nm": _distribution([float(np.max(r.peak_torque_nm)) for r in results]),
        "peak_torque_per_axis_max_nm": np.max([r.peak_torque_nm for r in results], axis=0).tolist()
        if results else None,
        "rest_error_m": _distribution([r.rest_error_m for r in results]),
        "bat_position_error_m": _distribution([e[0] for e in bat]),
        "bat_velocity_error_mps": _distribution([e[1] for e in bat]),
        "goal_revisions": _distribution([len(r.revisions) for r in results]),
        "effective_mass_relative_error_first_revision": _distribution(first),
        "effective_mass_relative_error_last_revision": _distribution(last),
        "unplayable": sum(not r.playable for r in results),
    }
