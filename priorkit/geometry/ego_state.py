"""The ego state planners train on, from a log's full-rate poses: future waypoints, velocity,
acceleration, yaw rate and the driving command. Pure NumPy, no I/O.

Conventions (``docs/schema.md``, ``docs/ego_state.md``):

- **Time of a frame**: the time of the frame's own pose, i.e. the full-rate pose nearest to the frame's
  ``timestamp_ns`` (the pose the frame took by the design's frame rule; for Argoverse 2 a few ms from
  the nominal frame time, for nuScenes key frames the key frame's own time).
- **Future**: waypoint k (1..K) is the ego position at ``t + k / future_rate_hz``, linearly interpolated
  in time between the two full-rate poses around it (in the log's metric CRS), then expressed in the
  frame's ego frame (x forward, y left, origin at the frame's (ego_x, ego_y), rotated by -yaw). It is
  valid iff that time is not after the log's last pose; an invalid waypoint holds the last pose's
  position (what linear interpolation clamped at the end gives) and is never to be read as truth.
- **Velocity, acceleration, yaw rate**: finite differences of the interpolated track with a step
  ``h = max(difference_step_s, median pose spacing)`` (interpolating at a step finer than the poses would
  only see their linear pieces): central differences ``v = (p(t+h) - p(t-h)) / 2h``,
  ``a = (p(t+h) - 2 p(t) + p(t-h)) / h^2`` where both t - h and t + h lie within the log; at the log's
  start the first-order forward differences ``v = (p(t+h) - p(t)) / h``,
  ``a = (p(t+2h) - 2 p(t+h) + p(t)) / h^2`` (backward at its end, mirrored). Velocity and acceleration
  are computed in the metric CRS and rotated into the ego frame (so on a curve the acceleration has its
  centripetal part along +y for a left turn, as an IMU measures it). Yaw is unwrapped along the full-rate
  poses (``numpy.unwrap``: consecutive poses closer than pi rad in yaw) before it is interpolated or
  differenced. A log shorter than the step uses half its span as the step; a log of one pose has zero
  motion.
- **Command** (VAD's rule, ``tools/data_converter/vad_nuscenes_converter.py`` of hustvl/VAD): the lateral
  offset of the last valid future waypoint; ``y >= threshold`` is ``turn_left``, ``y <= -threshold``
  ``turn_right``, else ``go_straight`` (VAD works in the nuScenes LiDAR frame, x right: its
  ``x >= 2 -> Turn Right`` is our ``y <= -2``). No valid waypoint (the log's last pose) gives
  ``go_straight``, as VAD's zero offsets do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "PoseTrack",
    "EgoState",
    "COMMANDS",
    "future_offsets_s",
    "pose_times_ns",
    "interpolate_track",
    "ego_future",
    "ego_motion",
    "driving_command",
    "ego_state",
    "EgoFrame",
    "ego_frames",
]

#: Driving commands, in VAD's one-hot order (right, left, straight).
COMMANDS: tuple[str, ...] = ("turn_right", "turn_left", "go_straight")


@dataclass(frozen=True)
class PoseTrack:
    """A log's full-rate ego poses in its metric CRS.

    ``timestamp_ns`` [T] int64, strictly increasing; ``x_m``, ``y_m`` [T] float64 metres;
    ``yaw_rad`` [T] float64, counter-clockwise from the CRS's +x axis (any branch: unwrapped here).
    """

    timestamp_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.timestamp_ns)
        n = t.shape[0]
        if n == 0:
            raise ValueError("a PoseTrack needs at least one pose")
        for name in ("x_m", "y_m", "yaw_rad"):
            if np.asarray(getattr(self, name)).shape != (n,):
                raise ValueError(f"PoseTrack.{name} must be [{n}] like timestamp_ns")
        if n > 1 and not np.all(np.diff(t) > 0):
            raise ValueError("PoseTrack.timestamp_ns must be strictly increasing")

    def __len__(self) -> int:
        return int(np.asarray(self.timestamp_ns).shape[0])


@dataclass(frozen=True)
class EgoState:
    """The ego state of F frames.

    ``future_m`` [F, K, 2] float64 (ego frame, metres); ``future_valid`` [F, K] bool;
    ``velocity_mps`` [F, 2] and ``acceleration_mps2`` [F, 2] (ego frame); ``yaw_rate_radps`` [F];
    ``command`` [F] object array of :data:`COMMANDS` names.
    """

    future_m: np.ndarray
    future_valid: np.ndarray
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray
    yaw_rate_radps: np.ndarray
    command: np.ndarray


def future_offsets_s(horizon_s: float, rate_hz: float) -> np.ndarray:
    """The K waypoint offsets ``k / rate_hz`` (k = 1..K), K = round(horizon_s * rate_hz) (6 for 3 s at 2 Hz)."""
    if not (horizon_s > 0 and rate_hz > 0):
        raise ValueError(f"future horizon and rate must be > 0, got {horizon_s} s, {rate_hz} Hz")
    k = int(round(horizon_s * rate_hz))
    if k < 1 or abs(k - horizon_s * rate_hz) > 1e-6:
        raise ValueError(f"a {horizon_s} s horizon at {rate_hz} Hz is not a whole number (>= 1) of waypoints")
    return np.arange(1, k + 1, dtype=np.float64) / rate_hz


def _seconds(track: PoseTrack) -> tuple[int, np.ndarray]:
    t = np.asarray(track.timestamp_ns, np.int64)
    return int(t[0]), (t - t[0]).astype(np.float64) * 1e-9


def pose_times_ns(track: PoseTrack, frame_t_ns: np.ndarray) -> np.ndarray:
    """[F] int64: the time of the full-rate pose nearest to each frame time (ties: the earlier)."""
    t = np.asarray(track.timestamp_ns, np.int64)
    q = np.asarray(frame_t_ns, np.int64)
    right = np.clip(np.searchsorted(t, q), 0, t.size - 1)
    left = np.clip(right - 1, 0, t.size - 1)
    pick = np.where(np.abs(t[right] - q) < np.abs(q - t[left]), right, left)
    return t[pick]


def interpolate_track(track: PoseTrack, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, unwrapped yaw) at times ``t_ns`` (any shape), linear in time; clamped outside the track."""
    t0, ts = _seconds(track)
    q = (np.asarray(t_ns, np.int64) - t0).astype(np.float64) * 1e-9
    yaw = np.unwrap(np.asarray(track.yaw_rad, np.float64))
    x = np.interp(q, ts, np.asarray(track.x_m, np.float64))
    y = np.interp(q, ts, np.asarray(track.y_m, np.float64))
    return x, y, np.interp(q, ts, yaw)


def _to_ego(dx: np.ndarray, dy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotate CRS vectors (dx, dy) [F, ...] into the ego frames of yaw [F]: [..., 2]."""
    c, s = np.cos(yaw), np.sin(yaw)
    while c.ndim < np.ndim(dx):
        c, s = c[..., None], s[..., None]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def ego_future(
    track: PoseTrack,
    t_ns: np.ndarray,
    origin_x_m: np.ndarray,
    origin_y_m: np.ndarray,
    origin_yaw_rad: np.ndarray,
    offsets_s: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Future waypoints of frames at pose times ``t_ns`` [F], in each frame's ego frame.

    Returns ``future_m`` [F, K, 2] float64 and ``valid`` [F, K] bool (the time is not after the last pose).
    """
    t_ns = np.asarray(t_ns, np.int64)
    offsets_ns = np.round(np.asarray(offsets_s, np.float64) * 1e9).astype(np.int64)
    query = t_ns[:, None] + offsets_ns[None, :]
    x, y, _ = interpolate_track(track, query)
    dx = x - np.asarray(origin_x_m, np.float64)[:, None]
    dy = y - np.asarray(origin_y_m, np.float64)[:, None]
    future = _to_ego(dx, dy, np.asarray(origin_yaw_rad, np.float64))
    valid = query <= int(np.asarray(track.timestamp_ns)[-1])
    return future, valid


def _difference_step_s(track: PoseTrack, step_s: float) -> float:
    _, ts = _seconds(track)
    spacing = float(np.median(np.diff(ts))) if ts.size > 1 else 0.0
    return max(float(step_s), spacing)


def ego_motion(
    track: PoseTrack, t_ns: np.ndarray, origin_yaw_rad: np.ndarray, step_s: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity [F, 2] (m/s), acceleration [F, 2] (m/s^2), both in the ego frame of yaw [F], and yaw rate
    [F] (rad/s) at pose times ``t_ns`` [F], by the finite differences of the module doc."""
    t_ns = np.asarray(t_ns, np.int64)
    f = t_ns.shape[0]
    t_first, t_last = int(np.asarray(track.timestamp_ns)[0]), int(np.asarray(track.timestamp_ns)[-1])
    span_s = (t_last - t_first) * 1e-9
    if len(track) < 2 or span_s <= 0:
        return np.zeros((f, 2)), np.zeros((f, 2)), np.zeros(f)
    h = min(_difference_step_s(track, step_s), span_s / 2.0)
    h_ns = int(h * 1e9)
    h = h_ns * 1e-9
    central = (t_ns - h_ns >= t_first) & (t_ns + h_ns <= t_last)
    forward = ~central & (t_ns - h_ns < t_first)
    # the three sample times per frame, and the weights of the first and second differences
    base = np.where(central, t_ns - h_ns, np.where(forward, t_ns, t_ns - 2 * h_ns))
    base = np.clip(base, t_first, t_last - 2 * h_ns)
    times = base[:, None] + h_ns * np.arange(3)[None, :]
    x, y, yaw = interpolate_track(track, times)
    # first difference at t: central (p2 - p0) / 2h; forward (p1 - p0) / h; backward (p2 - p1) / h
    w1 = np.where(
        central[:, None], np.array([-0.5, 0.0, 0.5]),
        np.where(forward[:, None], np.array([-1.0, 1.0, 0.0]), np.array([0.0, -1.0, 1.0])),
    ) / h
    w2 = np.array([1.0, -2.0, 1.0]) / (h * h)
    vx, vy = (w1 * x).sum(1), (w1 * y).sum(1)
    ax, ay = (x * w2).sum(1), (y * w2).sum(1)
    yaw_rate = (w1 * yaw).sum(1)
    yaw0 = np.asarray(origin_yaw_rad, np.float64)
    return _to_ego(vx, vy, yaw0), _to_ego(ax, ay, yaw0), yaw_rate


def driving_command(future_m: np.ndarray, valid: np.ndarray, threshold_m: float = 2.0) -> np.ndarray:
    """[F] command names from the lateral offset (y) of each frame's last valid waypoint (VAD's rule)."""
    future_m = np.asarray(future_m, np.float64)
    valid = np.asarray(valid, bool)
    f, k = valid.shape
    has = valid.any(1)
    last = np.where(has, k - 1 - np.argmax(valid[:, ::-1], axis=1), 0)
    lateral = np.where(has, future_m[np.arange(f), last, 1], 0.0)
    out = np.full(f, "go_straight", dtype=object)
    out[lateral >= threshold_m] = "turn_left"
    out[lateral <= -threshold_m] = "turn_right"
    return out


def ego_state(
    track: PoseTrack,
    frame_t_ns: np.ndarray,
    origin_x_m: np.ndarray,
    origin_y_m: np.ndarray,
    origin_yaw_rad: np.ndarray,
    *,
    horizon_s: float = 3.0,
    rate_hz: float = 2.0,
    command_threshold_m: float = 2.0,
    difference_step_s: float = 0.1,
) -> EgoState:
    """The ego state of frames at ``frame_t_ns`` [F] whose poses are (origin_x_m, origin_y_m,
    origin_yaw_rad) [F] (see the module doc for every definition)."""
    t = pose_times_ns(track, frame_t_ns)
    future, valid = ego_future(track, t, origin_x_m, origin_y_m, origin_yaw_rad, future_offsets_s(horizon_s, rate_hz))
    vel, acc, yaw_rate = ego_motion(track, t, origin_yaw_rad, difference_step_s)
    return EgoState(
        future_m=future,
        future_valid=valid,
        velocity_mps=vel,
        acceleration_mps2=acc,
        yaw_rate_radps=yaw_rate,
        command=driving_command(future, valid, command_threshold_m),
    )


@dataclass(frozen=True)
class EgoFrame:
    """One frame's ego state (the schema's columns): ``future_m`` [K, 2] (ego frame, m), ``future_valid``
    [K] bool, ``velocity_mps`` / ``acceleration_mps2`` (x forward, y left), ``yaw_rate_radps``, ``command``."""

    future_m: np.ndarray
    future_valid: np.ndarray
    velocity_mps: tuple[float, float]
    acceleration_mps2: tuple[float, float]
    yaw_rate_radps: float
    command: str


def ego_frames(state: EgoState) -> list[EgoFrame]:
    """Split an :class:`EgoState` of F frames into F :class:`EgoFrame` s."""
    return [
        EgoFrame(
            future_m=state.future_m[i],
            future_valid=state.future_valid[i],
            velocity_mps=(float(state.velocity_mps[i, 0]), float(state.velocity_mps[i, 1])),
            acceleration_mps2=(float(state.acceleration_mps2[i, 0]), float(state.acceleration_mps2[i, 1])),
            yaw_rate_radps=float(state.yaw_rate_radps[i]),
            command=str(state.command[i]),
        )
        for i in range(state.future_m.shape[0])
    ]
