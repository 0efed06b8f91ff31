"""Planning L2 (the paper's Tab. 3, VAD's protocol): the distance between planned and true ego waypoints.

Pure NumPy. Waypoint k (0-based) of a trajectory lies at time ``(k + 1) / rate_hz`` after the frame
(nuScenes planners: 6 waypoints at 2 Hz, 0.5 s to 3 s). Two conventions are in use:

- ``"average"`` (ST-P3 / VAD, the paper's table): L2 at t is the mean over the waypoints up to t of
  ``|pred - gt|``, then the mean over frames;
- ``"at"`` (UniAD): the error of the waypoint at t alone, then the mean over frames.

``avg`` is the mean of the horizons' values (the table's "Avg." column). Waypoints marked invalid (a log
that ends before the horizon) are left out of both means; VAD multiplies them by zero instead, which
lowers its figure where futures are cut short.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Horizons (s) of the paper's planning table.
HORIZONS_S: tuple[float, ...] = (1.0, 2.0, 3.0)


def planning_l2(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray | None = None,
    rate_hz: float = 2.0,
    horizons_s: Sequence[float] = HORIZONS_S,
    mode: str = "average",
) -> dict[str, float | None]:
    """L2 error (m) of planned trajectories at each horizon.

    Args:
        pred: planned waypoints [N, T, 2], metres in the ego frame of each frame.
        gt: the ego's true future [N, T, 2], same frame.
        valid: [N, T] bool, false where the true future is unknown (default: all valid).
        rate_hz: waypoints per second (waypoint k at (k + 1) / rate_hz s).
        horizons_s: horizons (s); each must fall on a waypoint and within T.
        mode: "average" (ST-P3 / VAD) or "at" (UniAD), see the module doc.

    Returns:
        ``{"1s": l2, "2s": l2, "3s": l2, "avg": mean}`` (keys from the horizons); a horizon no frame has a
        valid waypoint for is None (and is left out of ``avg``).
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.ndim != 3 or pred.shape[-1] != 2 or pred.shape != gt.shape:
        raise ValueError(f"pred and gt must both be [N, T, 2], got {pred.shape} and {gt.shape}")
    n, t, _ = pred.shape
    valid = np.ones((n, t), bool) if valid is None else np.asarray(valid, bool)
    if valid.shape != (n, t):
        raise ValueError(f"valid must be [{n}, {t}], got {valid.shape}")
    if mode not in ("average", "at"):
        raise ValueError(f"mode must be 'average' or 'at', got {mode!r}")
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    err = np.linalg.norm(pred - gt, axis=-1)  # [N, T]
    out: dict[str, float | None] = {}
    for h in horizons_s:
        k = h * rate_hz
        if abs(k - round(k)) > 1e-9 or not 1 <= round(k) <= t:
            raise ValueError(f"horizon {h} s is not one of the {t} waypoints at {rate_hz} Hz")
        k = int(round(k))
        if mode == "at":
            e, v = err[:, k - 1:k], valid[:, k - 1:k]
        else:
            e, v = err[:, :k], valid[:, :k]
        counts = v.sum(1)
        frames = counts > 0
        per_frame = np.where(v, e, 0.0).sum(1)[frames] / counts[frames]
        out[f"{h:g}s"] = float(per_frame.mean()) if per_frame.size else None
    values = [v for v in out.values() if v is not None]
    out["avg"] = float(np.mean(values)) if values else None
    return out
