"""The ball tracker: an extended Kalman filter on the drag-ballistic flight of tloc_core.ball.

The estimate is the ball state s = (b, ḃ) ∈ R⁶ (centre [m], velocity [m/s]) at
the time of the latest frame, with its covariance P (6, 6).

Predict over Δt (one frame, or several after misses), with φ_Δt the RK4 flight
and Φ = ∂φ_Δt/∂s its transition matrix (``ball.flight_transition``, the
variational equation integrated alongside, substeps of at most ``substep_s``)::

    s⁻ = φ_Δt(s),    P⁻ = Φ P Φᵀ + Q(Δt),
    Q(Δt) = q [[Δt³/3 I, Δt²/2 I], [Δt²/2 I, Δt I]]

(white acceleration noise of spectral density q [m²/s³] for what the model
leaves out: spin, a drag coefficient that is not quite 0.47, wind).

Update with a measured centre z (``camera.py``), H = [I 0]::

    y = z − b⁻,   R = R_cam(b⁻) + σ_floor² I,   S = P⁻_bb + R,   d² = yᵀ S⁻¹ y,
    K = P⁻ Hᵀ S⁻¹,   s = s⁻ + K y,   P = (I − KH) P⁻ (I − KH)ᵀ + K R Kᵀ   (Joseph form).

R is taken at the prediction b⁻ rather than at z, so the measurement's own
noise does not enter its weight. σ_floor keeps S invertible for a perfect
camera (R_cam = 0); at 0.1 mm it is negligible beside the real camera's 3 mm.

Initialisation (two-point, on the drag model): the first measurement z₁ (t₁)
opens a track without a state; the second, z₂ (t₂), gives the state at t₂ as
the solution of  b(t₁; s₂) = z₁  with  s₂ = (z₂, v₂), i.e. the velocity v₂ whose
flight backwards over t₁ − t₂ ends at z₁ (Newton on v₂ with the Jacobian Φ_bv,
from the drag-free v₂ = (z₂ − z₁)/Δt + ½ g Δt). Linearising that map,
δv₂ = Φ_bv⁻¹ (δz₁ − Φ_bb δz₂), so with G = [[I, 0], [−Φ_bv⁻¹ Φ_bb, Φ_bv⁻¹]]
acting on (δz₂, δz₁):  P₂ = G diag(R₂, R₁) Gᵀ. (Process noise over that one
interval is left out; it is a fraction q Δt ~ 5e-5 (m/s)² of the velocity
variance that the measurements give.)

Track management, for a frame with ball id i at time t:
  * i older than the track's id, or t not after the track's time: rejected, the track unchanged;
  * i newer: a new track (a new ball);
  * no measurement for longer than ``max_gap_s``: a new track from this frame (the old one is lost);
  * a measurement the prediction rejects (d² > ``gate_mahalanobis2``; on a track
    without a state: an implied speed above ``max_speed_mps``): a new track from it
    — this is also what happens after the hit, when the ball leaves on a new flight;
  * a missed frame: predict only.

``tracker_step`` is the whole per-frame work of the task layer, shared by the
in-process game and the tracker node: the filter, then, while the track has a
state, ``rebound.inverse_rebound`` from it — warm-started from the previous
frame's intercept of the same track, with m_eff at the optimiser's forecast
q at that intercept's T when a GainSchedule is given.

Pure numerics; frozen dataclasses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .ball import BallWorld, flight_transition
from .camera import CameraFrame, measurement_covariance
from .dynamics import Model
from .params import Robot
from .rebound import Intercept, ReboundSettings, forecast_configuration, inverse_rebound
from .schedule import GainSchedule

__all__ = ["TrackerSettings", "Track", "TrackOutcome", "EVENTS", "tracker_update", "track_prediction",
           "TrackerState", "tracker_step"]

#: What ``tracker_update`` did with a frame (``TrackOutcome.event``).
EVENTS = (
    "started",      # the frame's measurement opened a new track (reason: first frame, new ball, gap, inconsistent)
    "initialised",  # the second measurement gave the track its first state
    "updated",      # a Kalman update
    "predicted",    # a missed frame: prediction only
    "waiting",      # a missed frame and no state to predict yet (or no track at all)
    "lost",         # a missed frame after a gap longer than max_gap_s: the track is dropped
    "rejected",     # the frame is not used (from the past, an older ball id); the track is unchanged
)


@dataclass(frozen=True)
class TrackerSettings:
    """Tuning of the filter and of the track management.

    Attributes:
        process_noise_m2ps3: q, spectral density of the white acceleration noise [m²/s³].
        measurement_floor_m: σ_floor added to the camera's noise on the diagonal [m].
        gate_mahalanobis2: d² above which a measurement starts a new track; 25.9 is the χ²(3)
            quantile at 1 − 1e-5, so a consistent track is cut about once in 10⁵ frames.
        max_gap_s: a track with no measurement for longer than this is dropped [s].
        max_speed_mps: a second measurement implying a faster ball starts a new track [m/s].
        substep_s: longest RK4 step of the predictions [s].
    """

    process_noise_m2ps3: float = 1e-3
    measurement_floor_m: float = 1e-4
    gate_mahalanobis2: float = 25.9
    max_gap_s: float = 0.5
    max_speed_mps: float = 40.0
    substep_s: float = 0.01

    def __post_init__(self) -> None:
        for name in ("process_noise_m2ps3", "measurement_floor_m", "gate_mahalanobis2", "max_gap_s",
                     "max_speed_mps", "substep_s"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"TrackerSettings.{name}: expected a positive finite number, "
                                 f"got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Track:
    """One ball's track.

    Attributes:
        ball_id: the ball it follows.
        time_s: time of the latest frame taken in; the estimate is at this time [s].
        last_seen: the latest frame that measured the ball.
        measurements: how many measurements the track has taken in.
        state: the estimate s = (b, ḃ), (6,) [m, m/s]; None until the second measurement.
        covariance: its covariance P, (6, 6) [m², m²/s, m²/s²]; None with the state.
    """

    ball_id: int
    time_s: float
    last_seen: CameraFrame
    measurements: int
    state: np.ndarray | None = None
    covariance: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not self.last_seen.seen or self.last_seen.ball_id != self.ball_id:
            raise ValueError(f"Track.last_seen: expected a frame that measured ball {self.ball_id}, "
                             f"got {self.last_seen}")
        if (self.state is None) != (self.covariance is None):
            raise ValueError("Track: expected both state and covariance, or neither")
        if self.state is not None:
            state, covariance = _frozen(self.state), _frozen(self.covariance)
            if state.shape != (6,) or covariance.shape != (6, 6):
                raise ValueError(f"Track: expected state (6,) and covariance (6, 6), "
                                 f"got {state.shape}, {covariance.shape}")
            if not (np.isfinite(state).all() and np.isfinite(covariance).all()):
                raise ValueError("Track: expected a finite state and covariance")
            object.__setattr__(self, "state", state)
            object.__setattr__(self, "covariance", covariance)

    @property
    def initialised(self) -> bool:
        """Whether the track has a state estimate."""
        return self.state is not None


@dataclass(frozen=True)
class TrackOutcome:
    """What ``tracker_update`` did with a frame.

    Attributes:
        event: one of ``EVENTS``.
        reason: why, for "started", "lost" and "rejected" (empty otherwise).
        mahalanobis2: d² of the measurement against the prediction (updates and gate failures), else NaN.
    """

    event: str
    reason: str = ""
    mahalanobis2: float = math.nan

    def __post_init__(self) -> None:
        if self.event not in EVENTS:
            raise ValueError(f"TrackOutcome.event: expected one of {EVENTS}, got {self.event!r}")


def _substeps(dt: float, settings: TrackerSettings) -> int:
    return max(1, math.ceil(abs(dt) / settings.substep_s - 1e-9))


def _process_noise(q: float, dt: float) -> np.ndarray:
    """Q(Δt) (6, 6) of white acceleration noise of density q [m²/s³]."""
    I = np.eye(3)
    return q * np.block([[dt**3 / 3.0 * I, dt**2 / 2.0 * I], [dt**2 / 2.0 * I, dt * I]])


def _noise(world: BallWorld, b: np.ndarray, settings: TrackerSettings) -> np.ndarray:
    """R the filter uses at a ball centre b (3,): the camera's R(b) plus the floor, (3, 3) [m²]."""
    return measurement_covariance(world.camera, b) + settings.measurement_floor_m**2 * np.eye(3)


def track_prediction(track: Track, time_s: float, *, world: BallWorld,
                     settings: TrackerSettings = TrackerSettings()) -> tuple[np.ndarray, np.ndarray]:
    """The track's estimate flown to ``time_s`` [s] (before or after track.time_s): (s (6,), P (6, 6))."""
    if not track.initialised:
        raise ValueError(f"track: ball {track.ball_id} has no state yet (one measurement)")
    dt = float(time_s) - track.time_s
    s, Phi = flight_transition(world.ball, track.state, dt, substeps=_substeps(dt, settings))
    P = Phi @ track.covariance @ Phi.T + _process_noise(settings.process_noise_m2ps3, abs(dt))
    return s, 0.5 * (P + P.T)


def _two_point_state(world: BallWorld, first: CameraFrame, second: CameraFrame,
                     settings: TrackerSettings) -> tuple[np.ndarray, np.ndarray]:
    """(s₂ (6,), P₂ (6, 6)) at the second frame's time from two measurements (module docstring)."""
    z1, z2 = first.position_m, second.position_m
    dt = second.time_s - first.time_s
    v = (z2 - z1) / dt - 0.5 * world.ball.gravity_mps2 * dt
    substeps = _substeps(dt, settings)
    # Newton on v: the backward flight is nearly linear in v, so three steps reach rounding (1e-15 m).
    for _ in range(4):
        s1, Phi = flight_transition(world.ball, np.concatenate([z2, v]), -dt, substeps=substeps)
        v = v - np.linalg.solve(Phi[:3, 3:], s1[:3] - z1)
    Phi_bv_inv = np.linalg.inv(Phi[:3, 3:])
    G = np.block([[np.eye(3), np.zeros((3, 3))], [-Phi_bv_inv @ Phi[:3, :3], Phi_bv_inv]])
    R = np.zeros((6, 6))
    R[:3, :3], R[3:, 3:] = _noise(world, z2, settings), _noise(world, z1, settings)
    P = G @ R @ G.T
    return np.concatenate([z2, v]), 0.5 * (P + P.T)


def _started(frame: CameraFrame, reason: str, mahalanobis2: float = math.nan) -> tuple[Track, TrackOutcome]:
    return Track(frame.ball_id, frame.time_s, frame, 1), TrackOutcome("started", reason, mahalanobis2)


def _kalman(track: Track, frame: CameraFrame, world: BallWorld,
            settings: TrackerSettings) -> tuple[Track, TrackOutcome]:
    """Predict to the frame and update with its measurement, or start a new track if the gate rejects it."""
    s, P = track_prediction(track, frame.time_s, world=world, settings=settings)
    R = _noise(world, s[:3], settings)
    y = frame.position_m - s[:3]
    S = P[:3, :3] + R
    d2 = float(y @ np.linalg.solve(S, y))
    if d2 > settings.gate_mahalanobis2:
        return _started(frame, f"inconsistent with the track: d² = {d2:.1f} > {settings.gate_mahalanobis2}", d2)
    K = np.linalg.solve(S, P[:3, :]).T  # P Hᵀ S⁻¹, S symmetric
    I_KH = np.eye(6)
    I_KH[:, :3] -= K
    P = I_KH @ P @ I_KH.T + K @ R @ K.T
    updated = Track(track.ball_id, frame.time_s, frame, track.measurements + 1, s + K @ y, 0.5 * (P + P.T))
    return updated, TrackOutcome("updated", mahalanobis2=d2)


def _measured(track: Track, frame: CameraFrame, world: BallWorld,
              settings: TrackerSettings) -> tuple[Track, TrackOutcome]:
    if track.initialised:
        return _kalman(track, frame, world, settings)
    first = track.last_seen
    speed = float(np.linalg.norm(frame.position_m - first.position_m)) / (frame.time_s - first.time_s)
    if speed > settings.max_speed_mps:
        return _started(frame, f"inconsistent with the track: implied speed {speed:.1f} m/s > "
                               f"{settings.max_speed_mps} m/s")
    state, covariance = _two_point_state(world, first, frame, settings)
    return Track(track.ball_id, frame.time_s, frame, 2, state, covariance), TrackOutcome("initialised")


def _missed(track: Track, frame: CameraFrame, world: BallWorld,
            settings: TrackerSettings) -> tuple[Track, TrackOutcome]:
    if not track.initialised:
        return Track(track.ball_id, frame.time_s, track.last_seen, track.measurements), TrackOutcome("waiting")
    s, P = track_prediction(track, frame.time_s, world=world, settings=settings)
    return Track(track.ball_id, frame.time_s, track.last_seen, track.measurements, s, P), TrackOutcome("predicted")


def tracker_update(track: Track | None, frame: CameraFrame, *, world: BallWorld,
                   settings: TrackerSettings = TrackerSettings()) -> tuple[Track | None, TrackOutcome]:
    """Take one camera frame into the track (None: no track yet); returns (the new track or None, what happened).

    A rejected frame returns the track unchanged. ``world`` supplies the flight model (ball) and the
    measurement noise (camera); the filter is written out in the module docstring.
    """
    if track is not None:
        if frame.ball_id < track.ball_id:
            return track, TrackOutcome("rejected", f"ball id {frame.ball_id} is older than the track's {track.ball_id}")
        if frame.ball_id == track.ball_id and frame.time_s <= track.time_s:
            return track, TrackOutcome("rejected", f"frame time {frame.time_s} s is not after the track's "
                                                   f"{track.time_s} s")
    new_ball = track is None or frame.ball_id > track.ball_id
    if not frame.seen:
        if new_ball:
            return None, TrackOutcome("waiting")
        gap = frame.time_s - track.last_seen.time_s
        if gap > settings.max_gap_s:
            return None, TrackOutcome("lost", f"no measurement for {gap:.3f} s > {settings.max_gap_s} s")
        return _missed(track, frame, world, settings)
    if new_ball:
        return _started(frame, "first frame" if track is None else f"new ball id {frame.ball_id}")
    gap = frame.time_s - track.last_seen.time_s
    if gap > settings.max_gap_s:
        return _started(frame, f"no measurement for {gap:.3f} s > {settings.max_gap_s} s")
    return _measured(track, frame, world, settings)


@dataclass(frozen=True)
class TrackerState:
    """What the tracker keeps between frames.

    Attributes:
        track: the current track, or None.
        intercept: the last frame's intercept of that track (the next frame's warm start), or None.
    """

    track: Track | None = None
    intercept: Intercept | None = None


def tracker_step(state: TrackerState, frame: CameraFrame, *, target_m: np.ndarray, world: BallWorld, robot: Robot,
                 model: Model, forecast: GainSchedule | None = None, tick_s: float = 1e-3,
                 settings: TrackerSettings = TrackerSettings(),
                 rebound_settings: ReboundSettings = ReboundSettings()) -> tuple[TrackerState, TrackOutcome,
                                                                                  Intercept | None]:
    """One camera frame through the task layer: (new state, the filter's outcome, this frame's intercept or None).

    The intercept is None when the frame is rejected (the state is returned unchanged) or the track has
    no state yet; a new or lost track forgets the previous intercept. ``forecast`` (the optimiser's
    latest schedule, indexed by firmware ticks of ``tick_s`` [s], ``Timing.firmware_period_s``)
    supplies q(T) for m_eff at the previous intercept's T; without it, or before a first intercept,
    the inverse kinematics of p from upright does.
    """
    track, outcome = tracker_update(state.track, frame, world=world, settings=settings)
    if outcome.event == "rejected":
        return state, outcome, None
    if track is None or not track.initialised:
        return TrackerState(track, None), outcome, None
    previous = state.intercept if outcome.event in ("updated", "predicted") else None
    q_at_T = None
    if forecast is not None and previous is not None and math.isfinite(previous.T_s):
        q_at_T = forecast_configuration(forecast, previous.T_s, tick_s=tick_s)
    intercept = inverse_rebound(track.state, track.time_s, target_m, world=world, robot=robot, model=model,
                                q_at_T=q_at_T, previous=previous, settings=rebound_settings)
    return TrackerState(track, intercept), outcome, intercept
