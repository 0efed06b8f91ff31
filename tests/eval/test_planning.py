"""Planning L2 on arrays (priorkit.eval.planning): hand-worked cases for both conventions."""

from __future__ import annotations

import numpy as np
import pytest

from priorkit.eval import planning_l2


def _growing_error(n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """6 waypoints at 2 Hz; waypoint k is off by k + 1 metres along x."""
    gt = np.zeros((n, 6, 2))
    pred = gt.copy()
    pred[..., 0] = np.arange(1, 7)
    return pred, gt


def test_constant_offset_is_its_length_at_every_horizon() -> None:
    gt = np.random.default_rng(0).normal(size=(4, 6, 2))
    out = planning_l2(gt + np.array([3.0, 4.0]), gt)
    assert out == {"1s": pytest.approx(5.0), "2s": pytest.approx(5.0), "3s": pytest.approx(5.0), "avg": pytest.approx(5.0)}


def test_average_and_at_conventions_by_hand() -> None:
    pred, gt = _growing_error()
    # VAD / ST-P3: the mean over the waypoints up to t: 1 s -> (1 + 2) / 2, 2 s -> mean(1..4), 3 s -> mean(1..6)
    assert planning_l2(pred, gt) == {"1s": 1.5, "2s": 2.5, "3s": 3.5, "avg": 2.5}
    # UniAD: the waypoint at t alone
    assert planning_l2(pred, gt, mode="at") == {"1s": 2.0, "2s": 4.0, "3s": 6.0, "avg": 4.0}


def test_invalid_waypoints_are_left_out() -> None:
    pred, gt = _growing_error(2)
    valid = np.ones((2, 6), bool)
    valid[1, 2:] = False  # frame 1's future ends after 1 s
    out = planning_l2(pred, gt, valid)
    assert out["1s"] == 1.5
    assert out["2s"] == pytest.approx((2.5 + 1.5) / 2)  # frame 1 counts its 2 valid waypoints only
    at = planning_l2(pred, gt, valid, mode="at")
    assert at["2s"] == 4.0  # frame 1 has no waypoint at 2 s: only frame 0 counts
    none = planning_l2(pred, gt, np.zeros((2, 6), bool))
    assert none == {"1s": None, "2s": None, "3s": None, "avg": None}


def test_bad_shapes_and_horizons_raise() -> None:
    pred, gt = _growing_error()
    with pytest.raises(ValueError, match="horizon"):
        planning_l2(pred, gt, horizons_s=(1.25,))
    with pytest.raises(ValueError, match="horizon"):
        planning_l2(pred, gt, horizons_s=(4.0,))
    with pytest.raises(ValueError):
        planning_l2(pred[:, :, :1], gt[:, :, :1])
    with pytest.raises(ValueError, match="mode"):
        planning_l2(pred, gt, mode="final")
    assert planning_l2(pred[:, :2], gt[:, :2], rate_hz=1.0, horizons_s=(1.0, 2.0)) == {"1s": 1.0, "2s": 1.5, "avg": 1.25}
