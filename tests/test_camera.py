"""The camera's measurement model: noise statistics against R(b), misses, the field of view, the seeded stream."""

import dataclasses

import numpy as np
import pytest

from tloc_core.ball import default_ball_world
from tloc_core.camera import CameraFrame, camera_frame, in_view, measurement_covariance

CAMERA = default_ball_world().camera


def test_covariance_along_and_across_the_line_of_sight():
    """R u = (3 mm · d²)² u along the line of sight u, (3 mm)² across it; at d = 2 m the depth σ is 12 mm."""
    b = CAMERA.position_m + 2.0 * np.array([0.8, 0.6, 0.0])
    R = measurement_covariance(CAMERA, b)
    u = np.array([0.8, 0.6, 0.0])
    np.testing.assert_allclose(R @ u, 0.012**2 * u, rtol=1e-12)
    for w in (np.array([-0.6, 0.8, 0.0]), np.array([0.0, 0.0, 1.0])):
        np.testing.assert_allclose(R @ w, 0.003**2 * w, rtol=1e-12, atol=1e-20)
    np.testing.assert_array_equal(measurement_covariance(CAMERA.perfect(), b), 0.0)


@pytest.mark.parametrize("b", [(2.0, 0.3, 1.4), (4.5, -1.0, 2.2)])
def test_sample_statistics_match_the_model(b):
    """20 000 frames: mean zero, sample covariance ≈ R(b) (each entry within 4 standard errors), 5 % misses."""
    b, n = np.asarray(b), 20_000
    rng = np.random.default_rng(11)
    frames = [camera_frame(CAMERA, b, time_s=0.05 * k, ball_id=0, rng=rng) for k in range(n)]
    seen = np.array([f.position_m for f in frames if f.seen])
    miss_rate = 1.0 - len(seen) / n
    assert abs(miss_rate - 0.05) < 4 * np.sqrt(0.05 * 0.95 / n)
    R = measurement_covariance(CAMERA, b)
    error = seen - b
    m = len(error)
    standard_error = np.sqrt(np.diag(R)) / np.sqrt(m)
    assert np.all(np.abs(error.mean(axis=0)) < 4 * standard_error)
    sample = error.T @ error / m
    # Var of a sample covariance entry (Gaussian): (R_ii R_jj + R_ij²) / m.
    entry_se = np.sqrt((np.outer(np.diag(R), np.diag(R)) + R**2) / m)
    assert np.all(np.abs(sample - R) < 4 * entry_se), (sample, R)


def test_nothing_is_seen_behind_the_camera():
    rng = np.random.default_rng(0)
    behind = CAMERA.position_m + np.array([-0.01, 0.2, 0.1])
    assert not in_view(CAMERA, behind) and in_view(CAMERA, CAMERA.position_m + [0.01, 0, 0])
    for camera in (CAMERA, CAMERA.perfect()):
        assert not any(camera_frame(camera, behind, time_s=0.0, ball_id=0, rng=rng).seen for _ in range(200))


def test_perfect_camera_measures_exactly_and_never_misses():
    rng = np.random.default_rng(0)
    b = np.array([3.0, -0.4, 1.7])
    frames = [camera_frame(CAMERA.perfect(), b, time_s=0.0, ball_id=2, rng=rng) for _ in range(500)]
    assert all(f.seen and np.array_equal(f.position_m, b) and f.ball_id == 2 for f in frames)


def test_a_miss_does_not_shift_the_seeded_stream():
    """Every frame takes the same four numbers, so the frames that both cameras see are equal."""
    often_missing = dataclasses.replace(CAMERA, miss_probability=0.5)
    b = np.array([3.0, 0.2, 1.5])
    a, c = np.random.default_rng(4), np.random.default_rng(4)
    pairs = [(camera_frame(CAMERA, b, time_s=0.0, ball_id=0, rng=a),
              camera_frame(often_missing, b, time_s=0.0, ball_id=0, rng=c)) for _ in range(200)]
    both = [(x, y) for x, y in pairs if x.seen and y.seen]
    assert 50 < len(both) < 150
    assert all(np.array_equal(x.position_m, y.position_m) for x, y in both)


def test_frame_checks_its_fields():
    with pytest.raises(ValueError, match="CameraFrame.time_s"):
        CameraFrame(float("nan"), 0, None)
    with pytest.raises(ValueError, match="CameraFrame.ball_id"):
        CameraFrame(0.0, -1, None)
    with pytest.raises(ValueError, match="CameraFrame.position_m"):
        CameraFrame(0.0, 0, np.array([1.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="b: expected 3 finite"):
        measurement_covariance(CAMERA, np.zeros(2))
    frame = CameraFrame(0.0, 0, [1.0, 2.0, 3.0])
    assert frame.seen and not frame.position_m.flags.writeable
