"""The ball tracker: convergence on a noiseless throw, consistency (NEES) and shrinking error on noisy ones,
the two-point initialisation's covariance, misses, and the track management (new ball, gate, gap, rejections)."""

import dataclasses
import itertools

import numpy as np
import pytest
from scipy.stats import chi2

from tloc_core.ball import default_ball_world, flight_path
from tloc_core.camera import CameraFrame, camera_frame, measurement_covariance
from tloc_core.impact import effective_mass_kg
from tloc_core.rebound import inverse_rebound
from tloc_core.schedule import GainSchedule
from tloc_core.throws import random_throw
from tloc_core.tracker import TrackerSettings, TrackerState, track_prediction, tracker_step, tracker_update

WORLD = default_ball_world()
PERFECT = dataclasses.replace(WORLD, camera=WORLD.camera.perfect())
FRAME = WORLD.camera.frame_period_s
# A lob towards the robot, in front of the camera (x > 0.1 m) for its first 18 frames (0.85 s).
S0 = np.array([4.0, 0.3, 1.5, -4.5, -0.3, 4.5])
TRUTH = flight_path(WORLD.ball, S0, 1e-3, 900)  # 1 ms steps: finer than the tracker's own, an independent reference
FRAMES = 18


def _truth(k: int) -> np.ndarray:
    return TRUTH[round(k * FRAME / 1e-3)]


def _run(world, seed, frames=FRAMES, ball_id=0):
    """Feed one throw's frames; returns [(frame index, track, outcome)]."""
    rng = np.random.default_rng(seed)
    track, out = None, []
    for k in range(frames):
        frame = camera_frame(world.camera, _truth(k)[:3], time_s=k * FRAME, ball_id=ball_id, rng=rng)
        track, outcome = tracker_update(track, frame, world=world)
        out.append((k, track, outcome))
    return out


def test_noiseless_throw_is_known_from_the_second_frame():
    """With a perfect camera the two-point solve on the drag model gives the state; the filter keeps it."""
    run = _run(PERFECT, 0)
    assert [o.event for _, _, o in run[:3]] == ["started", "initialised", "updated"]
    for k, track, _ in run[1:]:
        error = track.state - _truth(k)
        assert np.linalg.norm(error[:3]) < 1e-11  # measured 1.5e-13 m (the brief asks < 1 mm)
        assert np.linalg.norm(error[3:]) < 1e-9  # measured 3.5e-10 m/s (RK4 at 10 ms against 1 ms)


def _errors_and_nees(seeds):
    """Per frame (from the second): mean position/velocity error and position/state NEES over the seeds."""
    pos, vel, nees3, nees6 = [], [], [], []
    for seed in seeds:
        run = _run(WORLD, seed)
        if any(o.event not in ("started", "initialised", "updated", "predicted") for _, _, o in run) or \
                run[1][2].event != "initialised":
            continue  # a miss in the first two frames delays the start; keep the per-frame tables aligned
        e = np.array([track.state - _truth(k) for k, track, _ in run[1:]])
        P = np.array([track.covariance for _, track, _ in run[1:]])
        pos.append(np.linalg.norm(e[:, :3], axis=1))
        vel.append(np.linalg.norm(e[:, 3:], axis=1))
        nees3.append(np.einsum("ki,ki->k", e[:, :3], np.linalg.solve(P[:, :3, :3], e[:, :3, None])[..., 0]))
        nees6.append(np.einsum("ki,ki->k", e, np.linalg.solve(P, e[..., None])[..., 0]))
    return (np.mean(pos, 0), np.mean(vel, 0), np.mean(nees3), np.mean(nees6), len(pos))


def test_noisy_throw_error_shrinks_and_matches_the_covariance():
    pos, vel, nees3, nees6, runs = _errors_and_nees(range(120))
    assert runs > 90
    # Measured (112 usable seeds): position 33 mm at the second frame, 2.1 mm at the 18th; velocity 1.0 -> 0.011 m/s.
    blocks_p = [pos[i:i + 4].mean() for i in (0, 4, 8, 12)]
    blocks_v = [vel[i:i + 4].mean() for i in (0, 4, 8, 12)]
    assert np.all(np.diff(blocks_p) < 0) and np.all(np.diff(blocks_v) < 0)
    assert pos[-3:].mean() < 0.2 * pos[:3].mean() and vel[-3:].mean() < 0.05 * vel[:3].mean()
    assert pos[-3:].mean() < 0.006 and vel[-3:].mean() < 0.04
    # Consistency: the position NEES is χ²(3) on average (measured 2.67: the process noise the true
    # flight does not have makes the filter a little cautious); the full state is not overconfident.
    assert 2.3 < nees3 < 3.3
    assert 3.0 < nees6 < 6.5  # measured 4.2


def test_two_point_initialisation_covariance_is_the_spread_of_its_estimates():
    """NEES of the state after two frames over 3000 seeds: 6 on average if P₂ = G diag(R₂, R₁) Gᵀ is right."""
    nees, n = [], 3000
    R = [measurement_covariance(WORLD.camera, _truth(k)[:3]) for k in range(2)]
    for seed in range(n):
        rng = np.random.default_rng(seed + 10_000)
        track = None
        for k in range(2):
            frame = CameraFrame(k * FRAME, 0, rng.multivariate_normal(_truth(k)[:3], R[k]))
            track, _ = tracker_update(track, frame, world=WORLD)
        e = track.state - _truth(1)
        nees.append(e @ np.linalg.solve(track.covariance, e))
    assert abs(np.mean(nees) - 6.0) < 4 * np.sqrt(12.0 / n)  # Var χ²(6) = 12


def test_missed_frames_predict_only():
    rng = np.random.default_rng(0)
    track = None
    for k in range(4):
        track, _ = tracker_update(track, camera_frame(WORLD.camera.perfect(), _truth(k)[:3], time_s=k * FRAME,
                                                      ball_id=0, rng=rng), world=WORLD)
    predicted, outcome = tracker_update(track, CameraFrame(4 * FRAME, 0, None), world=WORLD)
    assert outcome.event == "predicted" and predicted.measurements == track.measurements
    s, P = track_prediction(track, 4 * FRAME, world=WORLD)
    np.testing.assert_array_equal(predicted.state, s)
    np.testing.assert_array_equal(predicted.covariance, P)
    assert np.trace(P[:3, :3]) > np.trace(track.covariance[:3, :3])
    np.testing.assert_allclose(predicted.state, _truth(4), atol=1e-6)
    after, outcome = tracker_update(predicted, CameraFrame(5 * FRAME, 0, _truth(5)[:3]), world=WORLD)
    assert outcome.event == "updated" and after.measurements == track.measurements + 1


def test_a_miss_before_the_second_measurement_waits_then_initialises_over_the_longer_interval():
    track, _ = tracker_update(None, CameraFrame(0.0, 0, _truth(0)[:3]), world=PERFECT)
    track, outcome = tracker_update(track, CameraFrame(FRAME, 0, None), world=PERFECT)
    assert outcome.event == "waiting" and not track.initialised and track.time_s == FRAME
    track, outcome = tracker_update(track, CameraFrame(2 * FRAME, 0, _truth(2)[:3]), world=PERFECT)
    assert outcome.event == "initialised"
    np.testing.assert_allclose(track.state, _truth(2), atol=1e-9)


def _tracked(frames=5, ball_id=0):
    return _run(PERFECT, 0, frames=frames, ball_id=ball_id)[-1][1]


def test_new_ball_id_starts_a_new_track():
    track, outcome = tracker_update(_tracked(), CameraFrame(5 * FRAME, 1, [3.0, 0.0, 1.5]), world=WORLD)
    assert outcome.event == "started" and "new ball id 1" in outcome.reason
    assert track.ball_id == 1 and track.measurements == 1 and not track.initialised
    none, outcome = tracker_update(_tracked(), CameraFrame(5 * FRAME, 1, None), world=WORLD)
    assert none is None and outcome.event == "waiting"


def test_inconsistent_measurement_starts_a_new_track():
    """The gate: 5 cm off a converged perfect-camera track is far outside; the hit's new flight is too."""
    track = _tracked()
    off = _truth(5)[:3] + [0.0, 0.0, 0.05]
    restarted, outcome = tracker_update(track, CameraFrame(5 * FRAME, 0, off), world=WORLD)
    assert outcome.event == "started" and "d²" in outcome.reason
    assert outcome.mahalanobis2 > TrackerSettings().gate_mahalanobis2
    np.testing.assert_array_equal(restarted.last_seen.position_m, off)
    kept, outcome = tracker_update(track, CameraFrame(5 * FRAME, 0, _truth(5)[:3]), world=WORLD)
    assert outcome.event == "updated" and outcome.mahalanobis2 < 1.0


def test_implausible_second_measurement_starts_a_new_track():
    track, _ = tracker_update(None, CameraFrame(0.0, 0, [4.0, 0.0, 1.5]), world=WORLD)
    track, outcome = tracker_update(track, CameraFrame(FRAME, 0, [1.0, 0.0, 1.5]), world=WORLD)  # 60 m/s
    assert outcome.event == "started" and "implied speed 60.0 m/s" in outcome.reason


def test_long_gap_drops_the_track():
    track = _tracked()
    late = 4 * FRAME + 0.6
    restarted, outcome = tracker_update(track, CameraFrame(late, 0, [2.0, 0.0, 2.0]), world=WORLD)
    assert outcome.event == "started" and "no measurement for 0.600 s" in outcome.reason
    lost, outcome = tracker_update(track, CameraFrame(late, 0, None), world=WORLD)
    assert lost is None and outcome.event == "lost"


def test_frames_from_the_past_or_an_older_ball_are_rejected():
    track = _tracked(ball_id=3)
    for frame, words in [(CameraFrame(4 * FRAME, 3, _truth(4)[:3]), "not after"),
                         (CameraFrame(2 * FRAME, 3, None), "not after"),
                         (CameraFrame(5 * FRAME, 2, _truth(5)[:3]), "older than the track's 3")]:
        same, outcome = tracker_update(track, frame, world=WORLD)
        assert same is track and outcome.event == "rejected" and words in outcome.reason


def test_gate_is_the_chi2_quantile_and_settings_are_checked():
    assert TrackerSettings().gate_mahalanobis2 == pytest.approx(chi2.ppf(1 - 1e-5, 3), abs=0.01)
    with pytest.raises(ValueError, match="TrackerSettings.max_gap_s"):
        TrackerSettings(max_gap_s=0.0)
    with pytest.raises(ValueError, match="no state yet"):
        track_prediction(tracker_update(None, CameraFrame(0.0, 0, [3.0, 0.0, 1.5]), world=WORLD)[0], 0.1,
                         world=WORLD)


@pytest.fixture(scope="module")
def generated(robot, model):
    return random_throw(np.random.default_rng(5), ball_id=4, release_time_s=0.0, world=WORLD, robot=robot,
                        model=model)


def _step_through(draw, robot, model, frames, **kw):
    state, out = TrackerState(), []
    truth = flight_path(WORLD.ball, draw.throw.state, FRAME, frames)
    rng = np.random.default_rng(8)
    for k in range(frames):
        frame = camera_frame(WORLD.camera, truth[k, :3], time_s=k * FRAME, ball_id=draw.throw.ball_id, rng=rng)
        state, outcome, hit = tracker_step(state, frame, target_m=draw.throw.target_m, world=WORLD, robot=robot,
                                           model=model, **kw)
        out.append((state, outcome, hit))
    return out


def test_tracker_step_is_the_filter_then_the_warm_started_inverse_rebound(generated, robot, model):
    frames = int(generated.intercept.T_s / FRAME)
    steps = _step_through(generated, robot, model, frames)
    assert steps[0][2] is None and steps[0][0].intercept is None  # one measurement: no state yet
    previous = None
    for state, _outcome, hit in steps[1:]:
        assert hit is state.intercept
        again = inverse_rebound(state.track.state, state.track.time_s, generated.throw.target_m, world=WORLD,
                                robot=robot, model=model, previous=previous)
        np.testing.assert_array_equal([hit.T_s, *hit.v_mps], [again.T_s, *again.v_mps])  # NaN where unplayable
        assert hit.reason == again.reason
        previous = hit
    last = steps[-1][2]
    assert last.playable and abs(last.T_s - generated.intercept.T_s) < 3e-3


def test_tracker_step_keeps_the_state_on_a_rejected_frame_and_forgets_on_a_new_ball(generated, robot, model):
    state = _step_through(generated, robot, model, 5)[-1][0]
    kept, outcome, hit = tracker_step(state, CameraFrame(0.0, 4, [3.0, 0.0, 1.5]), target_m=generated.throw.target_m,
                                      world=WORLD, robot=robot, model=model)
    assert kept is state and outcome.event == "rejected" and hit is None
    new, outcome, hit = tracker_step(state, CameraFrame(0.3, 5, [3.0, 0.0, 1.5]), target_m=generated.throw.target_m,
                                     world=WORLD, robot=robot, model=model)
    assert outcome.event == "started" and hit is None and new.intercept is None and new.track.ball_id == 5


def test_tracker_step_takes_the_effective_mass_at_the_forecast(generated, robot, model):
    """With a schedule, q(T) is its forecast at the previous intercept's T (here a made-up plan)."""
    forecast = np.zeros((1501, 12))
    forecast[:, :3] = np.linspace(0.0, 1.0, 1501)[:, None] * [0.3, 0.8, -0.2]
    schedule = GainSchedule(0, 0, np.zeros((1500, 3, 13)), forecast)
    steps = _step_through(generated, robot, model, 10, forecast=schedule, tick_s=1e-3)
    checked = 0
    for (before, _, _), (_, _, hit) in itertools.pairwise(steps[1:]):
        if not hit.playable or not before.intercept.playable:
            continue
        q = forecast[round(before.intercept.T_s / 1e-3), :3]
        np.testing.assert_array_equal(hit.q_rad, q)
        assert hit.effective_mass_kg == effective_mass_kg(robot, model, q, hit.n)
        checked += 1
    assert checked >= 5
