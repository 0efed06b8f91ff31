"""The ego state (schema v1.1) on hand-worked drives: straight, curved at a constant yaw rate (through the
+-pi yaw wrap), and stopping; the end of the log (validity, one-sided differences) and VAD's command rule.

Every expected value below is worked out by hand from the drive's closed form, not by priorkit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from priorkit.geometry.ego_state import (
    COMMANDS,
    PoseTrack,
    driving_command,
    ego_state,
    future_offsets_s,
)

T0 = 1_700_000_000_000_000_000  # ns
RATE_HZ = 100.0  # full-rate poses
TAU = np.arange(1, 7) * 0.5  # the 6 waypoints at 2 Hz


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def _track(t_s: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> PoseTrack:
    return PoseTrack(T0 + np.round(t_s * 1e9).astype(np.int64), x, y, _wrap(yaw))


def _state(track: PoseTrack, t_s: float, **kw):
    i = int(np.argmin(np.abs(track.timestamp_ns - (T0 + round(t_s * 1e9)))))
    return ego_state(
        track, track.timestamp_ns[[i]], track.x_m[[i]], track.y_m[[i]], track.yaw_rad[[i]], **kw
    )


def _straight(yaw0: float = 0.7, v: float = 10.0, duration_s: float = 10.0) -> PoseTrack:
    t = np.arange(0, duration_s * RATE_HZ + 1) / RATE_HZ
    return _track(t, 100.0 + v * t * math.cos(yaw0), -50.0 + v * t * math.sin(yaw0), np.full(t.shape, yaw0))


def test_offsets_are_six_waypoints_at_2hz_over_3s() -> None:
    np.testing.assert_allclose(future_offsets_s(3.0, 2.0), TAU)
    assert future_offsets_s(2.0, 5.0).shape == (10,)
    with pytest.raises(ValueError):
        future_offsets_s(3.0, 0.7)  # 2.1 waypoints


def test_straight_drive() -> None:
    s = _state(_straight(), 2.0)
    np.testing.assert_allclose(s.future_m[0], np.column_stack([10.0 * TAU, np.zeros(6)]), atol=1e-6)
    assert s.future_valid[0].all()
    np.testing.assert_allclose(s.velocity_mps[0], (10.0, 0.0), atol=1e-6)
    np.testing.assert_allclose(s.acceleration_mps2[0], (0.0, 0.0), atol=1e-4)
    assert s.yaw_rate_radps[0] == pytest.approx(0.0, abs=1e-9)
    assert s.command[0] == "go_straight"


@pytest.mark.parametrize("omega", [0.2, -0.2])
def test_curved_drive_at_constant_yaw_rate(omega: float) -> None:
    """A circle of radius R = v / omega, starting at yaw +-2.9 so the yaw crosses +-pi (a left turn: +omega)."""
    v, yaw0 = 8.0, math.copysign(2.9, omega)
    r = v / omega
    t = np.arange(0, 10 * RATE_HZ + 1) / RATE_HZ
    yaw = yaw0 + omega * t
    x = 5.0 + r * (np.sin(yaw) - math.sin(yaw0))
    y = 7.0 - r * (np.cos(yaw) - math.cos(yaw0))
    track = _track(t, x, y, yaw)
    assert np.ptp(track.yaw_rad) > math.pi  # it wraps
    s = _state(track, 4.0)  # yaw 2.9 + 0.8 omega: past pi for omega > 0
    # In the ego frame the circle is x = R sin(omega tau), y = R (1 - cos(omega tau)).
    expect = np.column_stack([r * np.sin(omega * TAU), r * (1 - np.cos(omega * TAU))])
    np.testing.assert_allclose(s.future_m[0], expect, atol=1e-6)
    h = 0.1  # difference_step_s (the poses are 0.01 s apart)
    # central differences of a circle: the chord over [t - h, t + h] is parallel to the tangent
    np.testing.assert_allclose(s.velocity_mps[0], (v * math.sin(omega * h) / (omega * h), 0.0), atol=1e-6)
    np.testing.assert_allclose(s.velocity_mps[0], (v, 0.0), rtol=1e-3, atol=1e-9)
    # and the second difference points at the centre (+y for a left turn): 2R(1 - cos(omega h)) / h^2 ~ v omega
    np.testing.assert_allclose(s.acceleration_mps2[0], (0.0, 2 * r * (1 - math.cos(omega * h)) / h**2), atol=1e-5)
    np.testing.assert_allclose(s.acceleration_mps2[0], (0.0, v * omega), rtol=1e-3, atol=1e-6)
    assert s.yaw_rate_radps[0] == pytest.approx(omega, abs=1e-9)
    # lateral offset at 3 s: R (1 - cos(0.6)) = 6.99 m to the left (or right)
    assert s.command[0] == ("turn_left" if omega > 0 else "turn_right")


def test_stopping_drive() -> None:
    """6 m/s, braking at 2 m/s^2 from t = 1 s: stopped at t = 4 s, at rest until the log ends at 8 s."""
    v0, a, tb = 6.0, 2.0, 1.0
    t = np.arange(0, 8 * RATE_HZ + 1) / RATE_HZ
    tau = np.clip(t - tb, 0.0, v0 / a)
    s_m = v0 * np.minimum(t, tb) + v0 * tau - 0.5 * a * tau**2
    track = _track(t, s_m, np.zeros_like(t), np.zeros_like(t))  # along +x, yaw 0
    at_brake = _state(track, tb)
    # x(tau) = 6 tau - tau^2 until tau = 3 s: 2.75, 5, 6.75, 8, 8.75, 9
    np.testing.assert_allclose(at_brake.future_m[0, :, 0], [2.75, 5.0, 6.75, 8.0, 8.75, 9.0], atol=1e-9)
    np.testing.assert_allclose(at_brake.future_m[0, :, 1], 0.0, atol=1e-12)
    mid = _state(track, tb + 1.0)  # v = 4 m/s, braking: central differences of a parabola are exact
    np.testing.assert_allclose(mid.velocity_mps[0], (4.0, 0.0), atol=1e-9)
    np.testing.assert_allclose(mid.acceleration_mps2[0], (-2.0, 0.0), atol=1e-6)
    np.testing.assert_allclose(mid.future_m[0, :, 0], [1.75, 3.0, 3.75, 4.0, 4.0, 4.0], atol=1e-9)
    stopped = _state(track, 6.0)
    np.testing.assert_allclose(stopped.velocity_mps[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(stopped.acceleration_mps2[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(stopped.future_m[0], 0.0, atol=1e-9)
    assert stopped.command[0] == "go_straight"
    # 6 s + 0.5 k is after the last pose (8 s) for k = 5, 6
    np.testing.assert_array_equal(stopped.future_valid[0], [True, True, True, True, False, False])


def test_end_of_log_validity_and_one_sided_differences() -> None:
    track = _straight(yaw0=-2.0, v=5.0, duration_s=10.0)
    near_end = _state(track, 8.2)
    # 8.2 + 0.5 k <= 10 for k <= 3; the invalid ones hold the last pose (1.8 s ahead: 9 m)
    np.testing.assert_array_equal(near_end.future_valid[0], [True, True, True, False, False, False])
    np.testing.assert_allclose(near_end.future_m[0, :3, 0], [2.5, 5.0, 7.5], atol=1e-6)
    np.testing.assert_allclose(near_end.future_m[0, 3:, 0], 9.0, atol=1e-6)
    last = _state(track, 10.0)  # backward differences
    assert not last.future_valid[0].any() and last.command[0] == "go_straight"
    np.testing.assert_allclose(last.velocity_mps[0], (5.0, 0.0), atol=1e-6)
    np.testing.assert_allclose(last.acceleration_mps2[0], 0.0, atol=1e-4)
    first = _state(track, 0.0)  # forward differences
    np.testing.assert_allclose(first.velocity_mps[0], (5.0, 0.0), atol=1e-6)
    # a waypoint exactly at the last pose is valid
    exact = _state(track, 7.0)
    assert exact.future_valid[0].all()


def test_interpolation_between_poses_and_frame_time_off_the_pose() -> None:
    """Poses at 7 Hz (no waypoint falls on one) on the straight drive: linear interpolation is exact there;
    a frame time 20 ms from its pose is anchored at the pose's own time."""
    t = np.arange(0, 71) / 7.0
    track = _track(t, 3.0 * t, 1.0 + 0 * t, 0 * t)
    i = 14  # t = 2 s
    s = ego_state(track, track.timestamp_ns[[i]] + 20_000_000, track.x_m[[i]], track.y_m[[i]], track.yaw_rad[[i]])
    np.testing.assert_allclose(s.future_m[0, :, 0], 3.0 * TAU, atol=1e-9)
    np.testing.assert_allclose(s.velocity_mps[0], (3.0, 0.0), atol=1e-9)  # step: the poses' 1/7 s spacing


def test_command_rule_uses_the_last_valid_waypoint_and_the_threshold() -> None:
    fut = np.zeros((4, 3, 2))
    fut[0, :, 1] = [0.5, 1.0, 2.0]  # exactly 2 m: left (VAD: >= 2)
    fut[1, :, 1] = [-0.5, -1.0, -2.0]  # right
    fut[2, :, 1] = [0.0, 2.5, 9.0]  # the last *valid* one is 2.5 -> left; 9 is past the log's end
    fut[3, :, 1] = [1.9, 1.9, 1.9]
    valid = np.array([[1, 1, 1], [1, 1, 1], [1, 1, 0], [0, 0, 0]], bool)
    assert list(driving_command(fut, valid)) == ["turn_left", "turn_right", "turn_left", "go_straight"]
    assert list(driving_command(fut, valid, threshold_m=3.0)) == ["go_straight"] * 4
    assert set(COMMANDS) == {"turn_left", "turn_right", "go_straight"}
